"""The legend of the scene: what every glyph means, in the colours the scene draws them with.

It sits under the live numbers (always in view on a projector) and lists the enabled filters
in their colours; it is rebuilt only when the filters or the shown layers change.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass

from mepfrnn.lab.plots import css
from mepfrnn.lab.scene import BEACON_COLOR, MEASURE_COLOR, TRUTH_COLOR, WALL_COLOR

Rgb = tuple[int, int, int]
ARROW = "2,3 18,9 2,15 6,9"  # an arrow pointing right in an 20x18 box
TWIN_COLOR: Rgb = (25, 25, 25)  # the exact twins of the Symmetry tab


@dataclass(frozen=True)
class LegendFilter:
    """One enabled filter as the legend lists it."""

    name: str
    color: Rgb
    has_cloud: bool


def _svg(body: str, width: int = 20) -> str:
    return (
        f'<svg width="{width}" height="18" viewBox="0 0 {width} 18" '
        f'style="vertical-align:middle;margin-right:4px">{body}</svg>'
    )


def arrow_icon(color: Rgb, halo: bool = False, opacity: float = 1.0, scale: float = 1.0) -> str:
    stroke = ' stroke="white" stroke-width="2.2"' if halo else ""
    transform = f' transform="translate(10 9) scale({scale}) translate(-10 -9)"'
    return _svg(
        f'<polygon points="{ARROW}" fill="{css(color)}" fill-opacity="{opacity}"'
        f"{stroke}{transform}/>"
    )


def line_icon(color: Rgb, dashed: bool = False) -> str:
    dash = ' stroke-dasharray="3,2"' if dashed else ""
    return _svg(
        f'<line x1="1" y1="9" x2="19" y2="9" stroke="{css(color)}" stroke-width="3"{dash}/>'
    )


def cloud_icon(color: Rgb) -> str:
    """Three particle glyphs: heavy (large, opaque), uniform, light (small, faint)."""
    c = css(color)
    parts = []
    for x, scale, opacity in ((1, 1.0, 1.0), (13, 0.75, 0.6), (23, 0.5, 0.25)):
        parts.append(
            f'<polygon points="{ARROW}" fill="{c}" fill-opacity="{opacity}" '
            f'transform="translate({x} {9 - 9 * scale}) scale({scale * 0.6})"/>'
        )
    return _svg("".join(parts), width=32)


def _row(icons: str, text: str) -> str:
    return (
        f'<div style="display:flex;align-items:center;margin:1px 0">{icons}'
        f"<span>{text}</span></div>"
    )


def legend_html(
    filters: Sequence[LegendFilter], twins: bool = False, measurement: bool = False
) -> str:
    """The legend: truth, each enabled filter (estimate, path, cloud), beacons, obstacles, and
    the twins and the measurement lines when they are shown."""
    rows = [
        _row(arrow_icon(TRUTH_COLOR) + line_icon(TRUTH_COLOR), "<b>true pose</b> and path"),
    ]
    for f in filters:
        icons = arrow_icon(f.color, halo=True) + line_icon(f.color)
        what = "estimate (white halo) and estimated path"
        if f.has_cloud:
            icons += cloud_icon(f.color)
            what += ", particles"
        rows.append(_row(icons, f"<b>{html.escape(f.name)}</b>: {what}"))
    if any(f.has_cloud for f in filters):
        rows.append(
            '<div style="margin:2px 0 4px 6px;color:#555">particle <b>size</b> = its weight '
            "against uniform (larger: heavier than 1/K), <b>shade</b> = its weight against "
            "the heaviest particle (paler: lighter); a particle points along its heading</div>"
        )
    diamond = f'<polygon points="10,2 17,9 10,16 3,9" fill="{css(BEACON_COLOR)}"/>'
    rows.append(
        _row(_svg(diamond), "<b>beacon</b>: the object measures its distance to the 5 nearest")
    )
    block = f'<rect x="3" y="3" width="14" height="12" fill="{css(WALL_COLOR)}"/>'
    rows.append(_row(_svg(block), "<b>obstacle</b> (no particle or pose inside)"))
    if measurement:
        rows.append(
            _row(
                line_icon(MEASURE_COLOR),
                "<b>measurement</b>: the beacons measured now, labelled with the noisy range",
            )
        )
    if twins:
        rows.append(
            _row(
                arrow_icon(TWIN_COLOR, opacity=0.45),
                "<b>twin</b>: the true pose under a symmetry of the map (same measurements)",
            )
        )
    return '<div style="font-size:0.8em;line-height:1.25">' + "".join(rows) + "</div>"
