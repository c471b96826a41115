"""The world editor end to end in headless Chromium (issue 16): draw a small D4 world by
clicking on the map, see its group reported in the page, save it and select it in the Lab tab.
It also writes ``test-output/editor.png`` (with ``MEPFRNN_DOCS_SCREENSHOT=1`` also
``docs/editor.png``): the editor on world10 with one extra beacon, showing its ambiguity map.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from browser_support import (
    OUTPUT,
    REPO,
    canvas_point,
    choose,
    close_notifications,
    drawn_fraction,
    open_page,
    type_text,
)
from lab_client import wait_for

from mepfrnn.lab.editor_panel import EditorPanel
from mepfrnn.lab.server import Lab
from mepfrnn.lab.tab import Tab
from mepfrnn.symmetry import world_symmetries
from mepfrnn.world import load_world

pytestmark = pytest.mark.browser


def screen_point(
    tab: Tab, panel: EditorPanel, box: dict, x: float, y: float
) -> tuple[float, float]:
    """Where the draft's floor point (x, y) appears on the page, from the browser's camera
    (viser's camera frame: OpenCV convention, +z forward, +y down; ``fov`` vertical)."""
    point = np.array([x + panel._offset, y, 0.0])
    u, v = canvas_point(tab, (box["width"], box["height"]), point)
    return box["x"] + u, box["y"] + v


def test_draw_a_symmetric_world_save_it_and_use_it(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    OUTPUT.mkdir(exist_ok=True)
    with open_page(chromium, lab, tmp_path / "profile") as (page, tab, _):
        (panel,) = [p for p in tab.panels if isinstance(p, EditorPanel)]

        # A new 6x6 grid, the D4 tool.
        page.get_by_role("tab", name="Editor").click()
        for label, field in (("Width", panel.width), ("Height", panel.height)):
            box = page.get_by_label(label, exact=True).first
            type_text(page, label, "6", lambda field=field: field.value == 6, box)
        page.get_by_role("button", name="New empty grid").click()
        assert wait_for(lambda: (panel.draft.width, panel.draft.height) == (6, 6))
        choose(page, "Symmetric tool", "D4")
        assert wait_for(lambda: panel.draft.tool == "D4")
        time.sleep(1.0)  # the camera settles on the draft
        box = page.locator("canvas").first.bounding_box()
        assert box is not None

        # Click one wall and one beacon: the tool copies them to their 4 and 8 images.
        page.mouse.click(*screen_point(tab, panel, box, 1.5, 1.5))
        assert wait_for(lambda: panel.draft.blocked.sum() == 4, timeout=10)
        assert {tuple(c) for c in np.argwhere(panel.draft.blocked)} == {
            (1, 1), (1, 4), (4, 1), (4, 4)
        }  # fmt: skip
        choose(page, "Click does", "Beacons")
        page.mouse.click(*screen_point(tab, panel, box, 0.5, 2.5))
        assert wait_for(lambda: len(panel.draft.beacons) == 8, timeout=10)
        assert np.abs(panel.draft.beacons - [0.5, 2.5]).max(1).min() < 0.15

        # The page reports the group (and a valid world).
        page.wait_for_function(
            "() => document.body.innerText.includes('Group: D4')", timeout=30_000
        )
        assert "valid world" in page.inner_text("body")

        # Name it and save it.
        type_text(page, "World name", "browser-ring", lambda: panel.draft.name == "browser-ring")
        page.get_by_role("button", name="Save").click()
        saved = lab.worlds.directory / "browser-ring.json"
        assert wait_for(saved.is_file, timeout=10), tab.notices[-3:]
        world = load_world(saved)
        exact = [s for s in world_symmetries(world) if s.kind == "exact"]
        assert len(exact) == 8 and len(world.beacons) == 8

        # The Lab tab lists it; choosing it there shows it.
        page.get_by_role("tab", name="Lab").click()
        choose(page, "World", "browser-ring")
        assert wait_for(
            lambda: tab.session.world is not None and tab.session.world.name == "browser-ring",
            timeout=20,
        )
        page.wait_for_function(
            "() => document.body.innerText.includes('8 beacons')", timeout=10_000
        )

        # The docs picture: world10 with one extra beacon near a corner, its ambiguity map.
        page.get_by_role("tab", name="Editor").click()
        panel.copy_world("world10", tab.client)
        panel.symmetry.value = "none"
        panel.click_tool.value = "Beacons"
        panel.click(1.5, 1.5)
        panel.click_tool.value = "Pose (twins)"
        panel.click(7.3, 6.6)
        assert panel.wait_idle()
        assert panel.analysis.amap is not None and 0 < panel.analysis.amap.ambiguous_share < 1
        page.wait_for_function(
            "() => document.body.innerText.includes('of places have a look-alike')",
            timeout=10_000,
        )
        page.get_by_text("Draft", exact=True).first.click()  # fold: show the Live part
        page.get_by_text("Edit", exact=True).first.click()
        close_notifications(page)
        time.sleep(1.5)
        page.screenshot(path=str(OUTPUT / "editor.png"))
        assert drawn_fraction((OUTPUT / "editor.png").read_bytes())[0] > 0.05
        if os.environ.get("MEPFRNN_DOCS_SCREENSHOT"):
            shutil.copy(OUTPUT / "editor.png", REPO / "docs" / "editor.png")
