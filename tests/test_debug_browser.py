"""The Failures and Symmetry tabs in headless Chromium (issue 12, researchers): a failure search
run through the page, a twin failure and a run lost elsewhere loaded with one click and drawn
(estimate -> truth in the failure colour, judged by the pixels of a screenshot), and colour by
mode in a palette no filter uses, with the labels of co-located modes merged.

The searches use the constructed failing filters of ``tests/constructed_filters.py`` on world10
with a dozen trajectories, so each takes a second or two.
"""

from __future__ import annotations

import io
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from browser_support import (
    OUTPUT,
    canvas_point,
    choose,
    close_notifications,
    open_page,
    type_text,
)
from constructed_filters import SHIFT_AFTER, registered
from lab_client import running_lab, wait_for
from PIL import Image

from mepfrnn.lab.failures_panel import FAILURE_COLOR, FailuresPanel, SearchState
from mepfrnn.lab.server import Lab
from mepfrnn.lab.symmetry_panel import MODE_PALETTE, SymmetryPanel
from mepfrnn.lab.tab import Tab

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """A lab on world10 whose tabs offer the constructed failing filters, prefetcher off."""
    root = tmp_path_factory.mktemp("debug-browser")
    with registered(), running_lab(root, prefetch=False) as lab:
        yield lab


def wait_text(page, text: str, timeout: float = 30) -> None:  # type: ignore[no-untyped-def]
    page.wait_for_function(
        "t => document.body.innerText.includes(t)", arg=text, timeout=timeout * 1000
    )


def pixels_near(image: np.ndarray, rgb: tuple[int, int, int], tolerance: int) -> np.ndarray:
    """Mask (H, W) of the pixels within ``tolerance`` (sum of |channel differences|)."""
    return np.abs(image.astype(int) - np.array(rgb)).sum(-1) < tolerance


def magenta(image: np.ndarray) -> np.ndarray:
    """Mask of magenta pixels, opaque or blended (no filter, path or scene colour is)."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 200) & (b > 200) & (g < 120)


def canvas_image(page) -> np.ndarray:  # type: ignore[no-untyped-def]
    png = page.locator("canvas").first.screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def overlay_pixels_near(tab: Tab, image: np.ndarray, xy: np.ndarray, radius: float) -> int:
    """Failure-coloured pixels within ``radius`` pixels of where world point xy is drawn (at
    the overlay's height)."""
    from mepfrnn.lab.scene import WALL_HEIGHT

    u, v = canvas_point(tab, (image.shape[1], image.shape[0]), np.array([*xy, WALL_HEIGHT + 0.2]))
    mask = pixels_near(image, FAILURE_COLOR, 40)
    rows, cols = np.nonzero(mask)
    return int(((cols - u) ** 2 + (rows - v) ** 2 < radius**2).sum())


def run_search(page, tab: Tab, label: str, count: int, seed: int) -> FailuresPanel:  # type: ignore[no-untyped-def]
    """Run a failure search through the Failures tab as a user does; wait until it is shown."""
    (panel,) = [p for p in tab.panels if isinstance(p, FailuresPanel)]
    page.get_by_role("tab", name="Failures").click()
    choose(page, "Filter", label)
    assert wait_for(lambda: panel.filter.value == label, timeout=10)
    type_text(page, "Trajectories", str(count), lambda: panel.count.value == str(count))
    type_text(page, "Search seed", str(seed), lambda: panel.seed.value == str(seed))
    page.get_by_role("button", name="Run search").click()
    assert wait_for(lambda: panel.job is not None, timeout=10)
    job = panel.job
    assert job is not None
    assert wait_for(lambda: job.state is not SearchState.RUNNING, timeout=60)
    assert job.state is SearchState.DONE, job.error
    wait_text(page, f"done in {job.elapsed:.1f} s")
    return panel


def hide_measurement(page, tab: Tab) -> None:  # type: ignore[no-untyped-def]
    """Measurement lines off (their red is near the failure colour): the Show checkbox."""
    page.get_by_role("tab", name="Lab").click()
    page.get_by_text("Measurement", exact=True).first.click()
    assert wait_for(lambda: not tab.scene.measurement_shown, timeout=10)


def test_a_searched_twin_failure_loads_and_is_drawn_in_the_page(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    with open_page(chromium, lab, tmp_path / "profile") as (page, tab, _):
        hide_measurement(page, tab)
        panel = run_search(page, tab, "flippf (100)", 12, 3)
        search = panel.job.result
        assert search is not None
        rot180 = [f for f in search.failures if f.twin == "rot180"]
        assert rot180, search
        failure = rot180[0]
        text = page.inner_text("body")
        assert f"**{len(search.failures)}**" not in text  # markdown rendered, not shown raw
        assert f"{len(search.failures)} on a wrong twin" in text
        assert "lost elsewhere" in text
        close_notifications(page)
        time.sleep(1.0)
        before = pixels_near(canvas_image(page), FAILURE_COLOR, 40).sum()

        # Click the failure's button: the page shows the failure at its commit step.
        name = re.compile(rf"^#{failure.index} · rot180 · ")
        page.get_by_role("button", name=name).first.click()
        s = tab.session
        assert wait_for(lambda: s.time == failure.commit_step + 1, timeout=20), s.time
        wait_text(page, f"trajectory #{failure.index}: on the rot180 twin from step")
        page.wait_for_function(
            f"() => /step\\s*{s.time}\\s*\\/\\s*100/.test(document.body.innerText)",
            timeout=10_000,
        )
        assert tab.client.scene.get_handle_by_name("/ext/failurespanel/overlay/twin") is not None
        close_notifications(page)
        time.sleep(1.5)
        image = canvas_image(page)
        OUTPUT.mkdir(exist_ok=True)
        Image.fromarray(image).save(OUTPUT / "failure.png")
        # The failure colour appears (line and wrong-twin sphere), at the truth's end of the
        # line and at the twin's.
        after = pixels_near(image, FAILURE_COLOR, 40).sum()
        assert after > 60 and before < 10, (before, after)
        truth = s.trajectory.states[s.time - 1, :2]
        twin = np.array([s.world.width, s.world.height]) - truth  # rot180 about the centre
        assert overlay_pixels_near(tab, image, truth, 30) > 5
        assert overlay_pixels_near(tab, image, twin, 45) > 5


def test_a_run_lost_elsewhere_is_listed_and_loads_from_the_page(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    with open_page(chromium, lab, tmp_path / "profile") as (page, tab, _):
        hide_measurement(page, tab)
        panel = run_search(page, tab, "shiftpf (100)", 6, 1)
        search = panel.job.result
        assert search is not None and search.lost_runs, search
        wait_text(page, "near no twin: the filter lost the robot")
        run = max(search.lost_runs, key=lambda r: r.lost_step)
        assert run.lost_step == SHIFT_AFTER
        name = re.compile(rf"^#{run.index} · lost elsewhere · error [\d.]+ · lost from step 31$")
        button = page.get_by_role("button", name=name).first
        button.wait_for(timeout=10_000)
        close_notifications(page)
        time.sleep(1.0)
        before = pixels_near(canvas_image(page), FAILURE_COLOR, 40).sum()

        button.click()
        s = tab.session
        assert wait_for(lambda: s.time == SHIFT_AFTER + 1, timeout=20), s.time
        wait_text(page, f"trajectory #{run.index}: lost elsewhere")
        assert tab.client.scene.get_handle_by_name("/ext/failurespanel/overlay/lost") is not None
        close_notifications(page)
        time.sleep(1.5)
        image = canvas_image(page)
        after = pixels_near(image, FAILURE_COLOR, 40).sum()
        assert after > 60 and before < 10, (before, after)
        truth = s.trajectory.states[s.time - 1, :2]
        assert overlay_pixels_near(tab, image, truth, 30) > 5
        page.get_by_role("tab", name="Failures").click()
        OUTPUT.mkdir(exist_ok=True)
        page.screenshot(path=str(OUTPUT / "lost.png"))


def test_colour_by_mode_in_the_page_uses_its_own_palette_and_merges_labels(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    with open_page(chromium, lab, tmp_path / "profile") as (page, tab, _):
        (panel,) = [p for p in tab.panels if isinstance(p, SymmetryPanel)]
        with tab.session.lock:
            for kind in ("flippf", "shiftpf"):
                tab.controls.slots[kind].toggle.value = False
            tab.controls.time.value = 40  # PF and MKF have both converged on the truth
        close_notifications(page)
        time.sleep(1.0)
        assert magenta(np.array([[MODE_PALETTE[0]]])).all()  # the heaviest mode's colour
        before = magenta(canvas_image(page)).sum()
        page.get_by_role("tab", name="Symmetry").click()
        page.get_by_text("Colour by mode", exact=True).first.click()
        assert wait_for(lambda: panel.color_modes.value and panel.modes_now, timeout=10)
        # The legend's swatches in the page are the palette.
        fills = page.eval_on_selector_all(
            "span[title^='mode ']", "els => els.map(e => getComputedStyle(e).backgroundColor)"
        )
        assert fills[: len(MODE_PALETTE)] == [f"rgb({r}, {g}, {b})" for r, g, b in MODE_PALETTE]
        # One label for the place where both clouds sit, listing both filters' masses.
        texts = [label.text for label in panel._labels.values()]
        assert any("PF (200) 1: " in t and "MKF (50) 1: " in t for t in texts), texts
        close_notifications(page)
        time.sleep(1.5)
        image = canvas_image(page)
        OUTPUT.mkdir(exist_ok=True)
        Image.fromarray(image).save(OUTPUT / "modes.png")
        after = magenta(image).sum()  # the converged cloud, drawn small and blended
        assert after > 30 and before < 5, (before, after)
