"""PNG plots for the documentation (matplotlib, imported lazily: an optional dependency).

Install it with ``pip install -e '.[docs]'``. Only the Agg canvas is used (no window, no
global pyplot state), so plotting works on a headless machine.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mepfrnn.errors import MepfrnnError

MISSING_MATPLOTLIB = (
    "matplotlib is needed for the plots: pip install -e '.[docs]' (or pass --no-plot)"
)


def require_matplotlib() -> None:
    """A one-line error when matplotlib is not installed (checked before any long run)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise MepfrnnError(MISSING_MATPLOTLIB) from None


@dataclass(frozen=True)
class Curve:
    """One line of a plot: values against the step 1..len(values)."""

    label: str
    values: Sequence[float]
    color: tuple[int, int, int]
    dashed: bool = False


@dataclass(frozen=True)
class Series:
    """One line of a plot with its own x values."""

    label: str
    x: Sequence[float]
    y: Sequence[float]
    color: tuple[int, int, int]
    dashed: bool = False


def plot_lines(
    series: Sequence[Series], path: Path, title: str, xlabel: str, ylabel: str, log_y: bool = True
) -> None:
    """Lines of ``series`` on one axes, written atomically to ``path`` (PNG)."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(8, 4.8), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots()
    for line in series:
        axes.plot(
            list(line.x),
            list(line.y),
            label=line.label,
            color=tuple(c / 255 for c in line.color),
            linestyle="--" if line.dashed else "-",
            linewidth=1.6,
            marker="." if len(line.x) < 40 else None,
        )
    if log_y:
        axes.set_yscale("log")
    axes.set_xlabel(xlabel)
    axes.set_ylabel(ylabel)
    axes.set_title(title)
    axes.grid(True, which="both", alpha=0.3)
    axes.legend(fontsize=8, ncol=2)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            figure.savefig(handle, format="png")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def plot_error_curves(curves: Sequence[Curve], path: Path, title: str) -> None:
    """Mean xy error against the time step, one line per curve, log y axis; written atomically
    to ``path`` (PNG)."""
    series = [
        Series(c.label, range(1, len(c.values) + 1), c.values, c.color, c.dashed) for c in curves
    ]
    plot_lines(series, path, title, "time step", "mean xy error (world units, log scale)")
