"""The lab's Editor tab in-process (issue 16): a real server, a headless client, the panel's
actions and scene events driven from Python, the scene and the worlds folder read back."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest
from lab_client import Browser, HeadlessClient, wait_for
from viser import UploadedFile
from viser._scene_handles import SceneNodePointerEvent

from mepfrnn.lab.editor_panel import BEACONS, DELETE, WALLS, EditorPanel, ambiguity_rgba
from mepfrnn.lab.server import Lab
from mepfrnn.lab.tab import Tab
from mepfrnn.symmetry import world_symmetries
from mepfrnn.world import get_world, load_world


@pytest.fixture
def tab(browser: Browser) -> Tab:
    return browser.tab


def editor(tab: Tab) -> EditorPanel:
    (panel,) = [p for p in tab.panels if isinstance(p, EditorPanel)]
    return panel


def handle(tab: Tab, suffix: str):  # type: ignore[no-untyped-def]
    return tab.client.scene.get_handle_by_name(f"/ext/editorpanel/draft/{suffix}")


def draw_ring(panel: EditorPanel, name: str) -> None:
    """A 6x6 D4 world drawn by clicks: one wall orbit and one beacon orbit."""
    panel.new_grid(6, 6)
    panel.draft_name.value = name
    panel.symmetry.value = "D4"
    panel.click_tool.value = WALLS
    panel.click(1.5, 1.2)
    panel.click_tool.value = BEACONS
    panel.click(0.5, 2.5)
    assert panel.wait_idle()


def test_the_editor_draws_and_analyses_a_symmetric_draft(tab: Tab) -> None:
    panel = editor(tab)
    assert panel.wait_idle()
    assert handle(tab, "floor") is not None and handle(tab, "input") is not None
    assert "0 beacons" in panel.problems.content and panel.save.disabled
    draw_ring(panel, "ring")
    assert panel.draft.blocked.sum() == 4 and len(panel.draft.beacons) == 8
    assert len(handle(tab, "beacons").batched_positions) == 8
    assert handle(tab, "walls") is not None
    assert "valid world" in panel.problems.content and not panel.save.disabled
    assert "Group: **D4**" in panel.group.content
    assert "local symmetr" in panel.group.content
    assert (
        handle(tab, "ambiguity") is not None
        and "of places have a look-alike" in panel.map_info.content
    )
    # The draft sits left of the Lab world, clear of it.
    root = tab.client.scene.get_handle_by_name("/ext/editorpanel/draft")
    assert root.position[0] + panel.draft.width < 0
    # Twins of a chosen pose: the D4 images of an off-axis pose.
    panel.click_tool.value = "Pose (twins)"
    panel.click(2.3, 0.6)
    assert panel.wait_idle()
    assert panel.analysis.twins is not None and len(panel.analysis.twins) == 7
    assert "**7** twins" in panel.twins.content
    assert len(handle(tab, "twins").batched_positions) == 7


def test_clicks_and_drags_arrive_through_the_input_plane(tab: Tab) -> None:
    panel = editor(tab)
    panel.new_grid(8, 5)
    panel.symmetry.value = "none"
    panel.click_tool.value = WALLS
    assert panel.wait_idle()
    plane = handle(tab, "input")
    ox = float(tab.client.scene.get_handle_by_name("/ext/editorpanel/draft").position[0])
    event = SceneNodePointerEvent(
        client=tab.client,
        client_id=tab.client.client_id,
        event="click",
        target=plane,
        ray_origin=(ox + 2.5, 3.5, 10.0),
        ray_direction=(0.0, 0.0, -1.0),
        screen_pos=(0.5, 0.5),
        instance_index=None,
        modifier=None,
    )
    plain = [e.callback for e in plane._impl.click_cb if e.modifier is None]
    asyncio.run(plain[0](event))
    assert panel.wait_idle() and bool(panel.draft.blocked[3, 2])
    # A drag paints a stroke, undone as one step.
    panel.drag("start", np.array([0.5, 0.5]), np.array([0.5, 0.5]))
    panel.drag("update", np.array([0.5, 0.5]), np.array([4.5, 0.5]))
    panel.drag("end", np.array([0.5, 0.5]), np.array([4.5, 1.5]))
    assert panel.draft.blocked[0, :5].all() and panel.draft.blocked[1, 4]
    assert panel.draft.blocked.sum() == 7
    panel.undo()
    assert panel.draft.blocked.sum() == 1
    # Beacons: place, drag to move, delete.
    panel.click_tool.value = BEACONS
    panel.snap.value = "cell centres"
    panel.click(6.2, 4.9)
    assert panel.draft.beacons.tolist() == [[6.5, 4.5]]
    panel.snap.value = "free-floating"
    panel.drag("start", np.array([6.5, 4.5]), np.array([6.5, 4.5]))
    panel.drag("end", np.array([6.5, 4.5]), np.array([1.23, 2.34]))
    assert panel.draft.beacons.tolist() == [[1.23, 2.34]]
    panel.click_tool.value = DELETE
    panel.click(1.3, 2.3)
    assert len(panel.draft.beacons) == 0
    panel.ctx.guarded(lambda: panel.click(1.3, 2.3))  # nothing left: a notification
    assert "no beacon there" in tab.notices[-1].body


def test_save_refuses_to_overwrite_and_the_world_reaches_the_lab(lab: Lab, tab: Tab) -> None:
    panel = editor(tab)
    draw_ring(panel, "ring-saved")
    other = HeadlessClient("127.0.0.1", lab.port)  # a second browser tab, open before saving
    assert wait_for(lambda: len(lab.tabs) >= 2)
    path = panel.save_draft()
    assert path == lab.worlds.directory / "ring-saved.json" and path.is_file()
    saved = load_world(path)
    assert {s.name for s in world_symmetries(saved) if s.kind == "exact"} >= {"rot90", "mirror-d"}
    assert "ring-saved" in lab.worlds.names()
    assert "ring-saved" in tab.controls.world.options
    assert "ring-saved" in panel.source.options
    # Every other tab gets it too (the monitor sees the folder change), Training tab included.
    try:
        for each in list(lab.tabs.values()):
            assert wait_for(lambda each=each: "ring-saved" in each.controls.world.options)
            assert wait_for(lambda each=each: "ring-saved" in each.training.world.options)
    finally:
        other.close()
    # A second save with the same name is refused; with Overwrite it replaces the file.
    panel.click_tool.value = BEACONS
    panel.click(2.5, 2.5)
    panel.save.disabled = False
    panel.ctx.guarded(panel.save_draft)
    assert "already exists; not overwritten" in tab.notices[-1].body
    assert len(load_world(path).beacons) == 8
    panel.save_draft(overwrite=True)
    assert len(load_world(path).beacons) == 12
    assert not list(path.parent.glob("*.tmp"))
    # The Lab tab selects it like any listed world.
    tab.controls.world.value = "ring-saved"
    assert tab.session.world is not None and tab.session.world.name == "ring-saved"
    # An invalid draft is refused before anything is written.
    panel.new_grid(5, 5)
    panel.draft_name.value = "empty-room"
    panel.ctx.guarded(panel.save_draft)
    assert "not a usable world" in tab.notices[-1].body
    assert not (path.parent / "empty-room.json").exists()


def test_try_it_runs_the_draft_in_the_lab_without_saving(lab: Lab, tab: Tab) -> None:
    panel = editor(tab)
    panel.copy_world("world10")
    panel.symmetry.value = "none"
    panel.click_tool.value = WALLS
    panel.click(0.5, 0.5)  # world10 with one corner changed
    world = panel.try_in_lab()
    assert (
        world.name == "world10.draft" and not (lab.worlds.directory / "world10.draft.json").exists()
    )
    session = tab.session
    assert session.world is world and session.trajectory is not None
    assert world.fingerprint() == panel.draft.to_world().fingerprint()
    assert world.fingerprint() != get_world("world10").fingerprint()
    assert any(f.slot == "pf" for f in session.frame().filters)
    # The world switch cleared /ext: the draft is drawn again.
    assert handle(tab, "input") is not None and handle(tab, "floor") is not None
    assert tab.controls.world.value == "world10.draft"


def test_import_and_export(tab: Tab, tmp_path: Path) -> None:
    panel = editor(tab)
    panel.import_file(UploadedFile("tiny map.csv", b"2,0,0,2\n0,1,0,0\n2,0,0,2\n0,0,2,0\n"))
    assert panel.draft.name == "tiny-map" and (panel.draft.width, panel.draft.height) == (4, 4)
    assert len(panel.draft.beacons) == 5 and "valid world" in panel.problems.content
    name, text, notes = panel.export_text("CSV")
    assert name == "tiny-map.csv" and text == "2,0,0,2\n0,1,0,0\n2,0,0,2\n0,0,2,0\n"
    assert notes == []
    name, text, _ = panel.export_text("JSON")
    assert name == "tiny-map.json" and json.loads(text)["name"] == "tiny-map"
    panel.ctx.guarded(lambda: panel.import_file(UploadedFile("notes.txt", b"hello")))
    assert "import a reference .csv grid or a world .json" in tab.notices[-1].body
    panel.undo()  # back before the import
    assert panel.draft.name == "tiny-map"  # the name is not part of the history
    assert (panel.draft.width, panel.draft.height) != (4, 4) or len(panel.draft.beacons) != 5


def test_a_100x100_draft_stays_responsive(tab: Tab) -> None:
    panel = editor(tab)
    panel.new_grid(100, 100)
    panel.symmetry.value = "none"
    panel.click_tool.value = BEACONS
    rng = np.random.default_rng(1)
    for x, y in rng.uniform(0.5, 99.5, (12, 2)):
        panel.click(x, y)
    panel.click_tool.value = WALLS
    started = time.perf_counter()
    for ix, iy in rng.integers(0, 100, (10, 2)):
        panel.click(ix + 0.5, iy + 0.5)  # each edit: model, scene, validation at once
    per_click = (time.perf_counter() - started) / 10
    assert per_click < 0.5, per_click
    assert panel.wait_idle(60)
    assert "not searched above" in panel.group.content
    assert "every 2 cells" in panel.map_info.content
    assert panel.analysis.amap is not None and panel.analysis.amap.samples <= 2500


def test_ambiguity_image_rows_start_at_the_bottom() -> None:
    cells = np.full((3, 4), 0.0)
    cells[0, 0] = 15.0  # bottom-left cell: very ambiguous
    cells[2, 3] = np.nan  # top-right: a wall
    image = ambiguity_rgba(cells, 2)
    assert image.shape == (6, 8, 4)
    assert image[0, 0, 3] > 0 and tuple(image[0, 0, :3]) == (189, 0, 38)  # red, opaque-ish
    assert image[5, 7, 3] == 0 and image[0, 4, 3] == 0  # a wall and a unique place: clear
