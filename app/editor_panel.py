"""The Editor tab: design a world in the browser and see at once where a filter will be fooled.

The draft is drawn beside the Lab tab's world (to its left, so both stay in view) under
``/ext/editorpanel/draft``. An invisible input plane over it takes every click and drag:

* **Walls**: click toggles a cell, drag paints (walls, or free cells when the drag starts on
  a wall); **Beacons**: click places one (free-floating, or snapped), drag moves one;
  **Delete**: click deletes a beacon (shift+click does in every tool); **Pose**: click sets the
  pose whose twins are shown, drag sets its heading.
* The symmetric tool copies each edit to its images (``mepfrnn.editing``); undo/redo.
* Live: validation messages (at once), then -- in a background thread, newest draft only --
  the symmetry group and local symmetries (``mepfrnn.symmetry``), the twins of the pose and
  the ambiguity map (``mepfrnn.ambiguity``), each replaced when the draft changes.
* **Try it** shows the draft in the Lab tab with its filters (not saved); **Save** writes it
  through the uploads' validation and writer (never overwriting unless asked).

All the maths is in the library; this module draws the draft and wires events to
:class:`mepfrnn.editing.WorldDraft`.
"""

from __future__ import annotations

import html
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import viser

from mepfrnn.ambiguity import AmbiguityMap, ambiguity_map, group_name
from mepfrnn.atomic import atomic_write_text
from mepfrnn.editing import TOOLS, WorldDraft
from mepfrnn.errors import MepfrnnError
from mepfrnn.lab.geometry import (
    ARROW_FACES,
    ARROW_VERTICES,
    floor_mesh,
    yaw_wxyz,
)
from mepfrnn.lab.panels import Panel, register_panel
from mepfrnn.lab.scene import (
    Style,
    add_arrows,
    add_beacons,
    add_border,
    add_floor,
    add_walls,
    top_down_pose,
)
from mepfrnn.lab.session import Frame
from mepfrnn.symmetry import Symmetry, twin_poses, world_symmetries
from mepfrnn.world import World, world_from_json

log = logging.getLogger(__name__)

WALLS, BEACONS, DELETE, POSE = "Walls", "Beacons", "Delete beacon", "Pose (twins)"
CLICK_TOOLS = (WALLS, BEACONS, DELETE, POSE)
SNAPS = {"free-floating": 0.0, "cell centres": 1.0, "half cells": 0.5}
TRANSFORMS = ("mirror-v", "mirror-h", "rot180", "rot90", "rot270", "mirror-d", "mirror-a")
UNDO, REDO = "↶ Undo", "Redo ↷"
GAP = 3.0  # world units between the draft's right edge and the Lab world
WALL_Z, BEACON_Z, MAP_Z, POSE_Z, INPUT_Z = 0.2, 0.34, 0.012, 0.45, 0.7
DEFAULT_SIZE = 12
#: The local-symmetry search grows fast with the motif count (3.6 s at 50x50 tiled): above this
#: many cells only the exact group is searched.
LOCAL_SEARCH_MAX_CELLS = 1600
#: Ambiguity colours: unique places stay clear, look-alike area 1 -> pale, >= 15 cells -> red.
MAP_LOW, MAP_HIGH = np.array([255, 237, 160]), np.array([189, 0, 38])
GHOST_COLOR = (25, 25, 25)
POSE_COLOR = (200, 30, 120)


@dataclass(frozen=True)
class Analysis:
    """What the background thread found for one draft version."""

    version: int
    key: tuple[Any, ...] | None = None  # (version, tolerance, map on, pose) analysed
    group: str = ""
    symmetries: tuple[Symmetry, ...] = ()
    local_searched: bool = True
    twins: np.ndarray | None = None  # (S, 3) valid twins of the pose
    twin_names: tuple[str, ...] = ()
    amap: AmbiguityMap | None = None
    done: bool = False


def ambiguity_rgba(cells: np.ndarray, scale: int) -> np.ndarray:
    """An RGBA image of a look-alike area map (H, W), rows from the bottom (viser puts an
    image's first row at the plane's -y edge), ``scale`` pixels a cell:
    clear where a place is unique or blocked, pale yellow to red as the area grows."""
    area = np.nan_to_num(cells, nan=0.0)
    t = np.clip(np.log2(1.0 + area) / 4.0, 0.0, 1.0)[..., None]
    rgb = (MAP_LOW + t * (MAP_HIGH - MAP_LOW)).astype(np.uint8)
    alpha = np.where(area > 0, 200, 0).astype(np.uint8)[..., None]
    image = np.concatenate([rgb, alpha], axis=-1)
    return np.repeat(np.repeat(image, scale, 0), scale, 1)


def _floor_hit(origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """Where a ray meets the floor z = 0 (None when it runs parallel or away)."""
    if abs(direction[2]) < 1e-9:
        return None
    s = -origin[2] / direction[2]
    return None if s < 0 else (origin + s * direction)[:2]


@register_panel
class EditorPanel(Panel):
    """The world editor of one browser tab."""

    title = "Editor"
    icon = "PENCIL"

    def build(self) -> None:
        gui = self.ctx.gui
        self.lock = threading.RLock()
        self.draft = WorldDraft.empty(DEFAULT_SIZE, DEFAULT_SIZE)
        self.pose: np.ndarray | None = None
        self.analysis = Analysis(version=-1)
        self._closed = False
        self._catalog_version = -1
        self._drawn: dict[str, Any] = {}
        self._handles: dict[str, Any] = {}
        self._drag: dict[str, Any] | None = None
        self._inputs: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self._wake = threading.Condition(self.lock)
        self._syncing = False
        self._saved_version = -1
        self._last_key: tuple[Any, ...] | None = None
        self._amap_cache: dict[tuple[str, float], AmbiguityMap] = {}
        with gui.add_folder("Draft"):
            self.draft_name = gui.add_text("World name", self.draft.name)
            self.width = gui.add_number("Width", DEFAULT_SIZE, min=2, max=200, step=1)
            self.height = gui.add_number("Height", DEFAULT_SIZE, min=2, max=200, step=1)
            self.new = gui.add_button("New empty grid", icon=viser.Icon.SQUARE_PLUS)
            self.source = gui.add_dropdown("Start from", ("-",))
            self.load = gui.add_button("Copy this world", icon=viser.Icon.BOX_MULTIPLE)
            self.upload = gui.add_upload_button(
                "Import CSV / JSON",
                icon=viser.Icon.FILE_IMPORT,
                hint="A reference CSV grid (0 free, 1 wall, 2 beacon) or a world .json",
            )
            self.export = gui.add_button_group("Export", ("JSON", "CSV"))
            self.show = gui.add_button(
                "Show the draft", icon=viser.Icon.FOCUS_CENTERED, hint="Frame the draft"
            )
        with gui.add_folder("Edit"):
            self.click_tool = gui.add_dropdown("Click does", CLICK_TOOLS, initial_value=WALLS)
            self.symmetry = gui.add_dropdown(
                "Symmetric tool",
                tuple(TOOLS),
                initial_value="none",
                hint="Copy each edit to its images under this group (about the centre)",
            )
            self.snap = gui.add_dropdown("Beacons snap to", tuple(SNAPS))
            self.history = gui.add_button_group("History", (UNDO, REDO))
            self.symmetrize = gui.add_button(
                "Symmetrize whole draft",
                hint="Walls: union of the images; beacons: every image, under the tool's group",
            )
            self.transform = gui.add_dropdown("Transform", TRANSFORMS)
            self.apply = gui.add_button("Mirror/rotate whole draft", icon=viser.Icon.FLIP_VERTICAL)
            self.heading = gui.add_slider("Pose heading (deg)", -180, 180, 5, 0)
        with gui.add_folder("Live"):
            self.problems = gui.add_markdown("")
            self.group = gui.add_markdown("")
            self.twins = gui.add_markdown("")
            self.show_map = gui.add_checkbox("Ambiguity map", True)
            self.tolerance = gui.add_slider("Look-alike tolerance", 0.05, 1.0, 0.05, 0.2)
            self.map_info = gui.add_markdown("")
        with gui.add_folder("Use"):
            self.try_it = gui.add_button("Try it in the Lab tab", icon=viser.Icon.PLAYER_PLAY)
            self.overwrite = gui.add_checkbox(
                "Overwrite an existing world", False, hint="Off: Save never replaces a file"
            )
            self.save = gui.add_button("Save", icon=viser.Icon.DEVICE_FLOPPY)
            self.saved = gui.add_markdown("")
        self._wire()
        self._refresh_sources()
        self._threads = [
            threading.Thread(target=self._input_loop, name="editor-input", daemon=True),
            threading.Thread(target=self._analysis_loop, name="editor-analysis", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        with self.lock:
            self._changed()

    # --- wiring -----------------------------------------------------------------------------

    def _wire(self) -> None:
        def on(handle: Any, fn: Callable[[Any], object], event: str = "on_click") -> None:
            getattr(handle, event)(lambda e: None if self._syncing else self._act(lambda: fn(e)))

        on(self.new, lambda e: self.new_grid(self.width.value, self.height.value, e.client))
        on(self.load, lambda e: self.copy_world(self.source.value, e.client))
        on(self.upload, lambda e: self.import_file(self.upload.value, e.client), "on_upload")
        on(self.export, lambda e: self._export(self.export.value, e.client))
        on(self.show, lambda e: self.frame(e.client))
        on(self.history, lambda e: self.undo() if self.history.value == UNDO else self.redo())
        on(self.symmetrize, lambda e: self._edit(lambda: self.draft.symmetrize()))
        on(self.apply, lambda e: self._edit(lambda: self.draft.transform(self.transform.value)))
        on(self.symmetry, lambda e: self.set_tool(self.symmetry.value), "on_update")
        on(self.draft_name, lambda e: self.rename(self.draft_name.value), "on_update")
        on(self.heading, lambda e: self._set_heading(), "on_update")
        on(self.tolerance, lambda e: self._changed(draw=False), "on_update")
        on(self.show_map, lambda e: self._changed(draw=False), "on_update")
        on(self.try_it, lambda e: self.try_in_lab())
        on(self.save, lambda e: self.save_draft(self.overwrite.value))

    @contextmanager
    def _quiet(self) -> Iterator[None]:
        """Set widgets from here without their callbacks acting on it."""
        syncing, self._syncing = self._syncing, True
        try:
            yield
        finally:
            self._syncing = syncing

    def _act(self, fn: Callable[[], object]) -> None:
        """A GUI action: user errors become notifications (never holding the lock while the
        session is called)."""
        self.ctx.guarded(fn)

    # --- events from the tab ----------------------------------------------------------------

    def on_world(self, world: World) -> None:
        """The Lab world changed and ``/ext`` was cleared: draw the draft again."""
        with self.lock:
            self._drawn.clear()
            self._handles.clear()
            self._sync_scene()
            self._draw_analysis()
        self._refresh_sources()
        if world.name in self.source.options:  # "Start from" offers the shown world
            with self._quiet():
                self.source.value = world.name

    def on_frame(self, frame: Frame) -> None:
        if self.ctx.catalogs.worlds.version != self._catalog_version:
            self._refresh_sources()

    def close(self) -> None:
        self._closed = True
        self._inputs.put(None)
        with self._wake:
            self._wake.notify_all()

    # --- actions (public: tests drive them directly) ----------------------------------------

    def new_grid(self, width: object, height: object, client: Any = None) -> None:
        """Replace the draft by an empty grid (one undo step)."""
        with self.lock:
            fresh = WorldDraft.empty(width, height, name=self.draft.name)  # type: ignore[arg-type]
            self._replace(fresh)
        self.frame(client)

    def copy_world(self, name: str, client: Any = None) -> None:
        """Replace the draft by a copy of a listed world."""
        world = self.ctx.catalogs.worlds.get(name)
        with self.lock:
            self._replace(WorldDraft.from_world(world))
        self.frame(client)

    def import_file(self, upload: Any, client: Any = None) -> None:
        """Import an uploaded reference CSV grid or world JSON as the draft."""
        name, content = upload.name, upload.content
        suffix = Path(name).suffix.lower()
        if suffix == ".csv":
            draft = WorldDraft.from_csv(content, name)
        elif suffix == ".json":
            try:
                text = content.decode("utf-8")
            except UnicodeDecodeError:
                raise MepfrnnError(f"'{name}' is not UTF-8 text") from None
            draft = WorldDraft.from_json(text, name)
        else:
            raise MepfrnnError(f"'{name}': import a reference .csv grid or a world .json")
        with self.lock:
            self._replace(draft)
        self.frame(client)
        self.ctx.notify("Imported", f"{name}: {draft.width}x{draft.height}", error=False)

    def export_text(self, kind: str) -> tuple[str, str, list[str]]:
        """(file name, text, notes) of the draft as a world JSON or a reference CSV."""
        with self.lock:
            if kind == "JSON":
                return f"{self.draft.name}.json", self.draft.to_json(), []
            text, notes = self.draft.to_csv()
            return f"{self.draft.name}.csv", text, notes

    def _export(self, kind: str, client: Any) -> None:
        filename, text, notes = self.export_text(kind)
        client.send_file_download(filename, text.encode())
        if notes:
            self.ctx.notify("CSV export", "; ".join(notes), error=False)

    def set_tool(self, tool: str) -> None:
        with self.lock:
            try:
                self.draft.tool = tool
            finally:
                with self._quiet():
                    self.symmetry.value = self.draft.tool

    def rename(self, name: str) -> None:
        with self.lock:
            self.draft.name = name.strip()
            self._changed(draw=False)

    def undo(self) -> None:
        with self.lock:
            if not self.draft.undo():
                raise MepfrnnError("nothing to undo")
            self._after_replace()

    def redo(self) -> None:
        with self.lock:
            if not self.draft.redo():
                raise MepfrnnError("nothing to redo")
            self._after_replace()

    def click(self, x: float, y: float, delete: bool = False) -> None:
        """A click on the draft at (x, y) in draft coordinates, as the current tool does it."""
        with self.lock:
            tool = DELETE if delete else self.click_tool.value
            draft = self.draft
            if tool == WALLS:
                cell = draft.cell_of(x, y)
                if cell is None:
                    raise MepfrnnError("that click is outside the draft")
                draft.toggle_cell(*cell)
            elif tool == BEACONS:
                if draft.beacon_at(x, y, self._pick_radius) is not None:
                    return  # a click on a beacon: drag it to move it
                draft.add_beacon(*self._snapped(x, y))
            elif tool == DELETE:
                index = draft.beacon_at(x, y, self._pick_radius)
                if index is None:
                    raise MepfrnnError("no beacon there to delete")
                draft.remove_beacon(index)
            else:
                if draft.cell_of(x, y) is None:
                    raise MepfrnnError("that click is outside the draft")
                self.pose = np.array([x, y, math.radians(float(self.heading.value))])
                self._changed(draw=True)
                return
            self._changed()

    def drag(self, phase: str, start: np.ndarray, point: np.ndarray) -> None:
        """One drag event in draft coordinates: ``start`` is where the drag began."""
        with self.lock:
            draft = self.draft
            if phase == "start" or self._drag is None:
                if phase == "end" and self._drag is None:
                    return
                self._begin_drag(start)
            drag = self._drag
            assert drag is not None
            if drag["kind"] == "paint":
                p = np.clip(point, 0.0, [draft.width - 1e-6, draft.height - 1e-6])
                draft.paint_segment(tuple(drag["last"]), tuple(p), drag["value"])
                drag["last"] = p
            elif drag["kind"] == "beacon" and np.all(np.isfinite(point)):
                p = np.clip(point, 0.0, [draft.width, draft.height])
                drag["index"] = draft.move_beacon(drag["index"], *self._snapped(*p))
            elif drag["kind"] == "pose" and self.pose is not None:
                d = point - self.pose[:2]
                if np.linalg.norm(d) > 0.05:
                    self.pose = np.array([*self.pose[:2], math.atan2(d[1], d[0])])
                    with self._quiet():
                        self.heading.value = round(math.degrees(self.pose[2]) / 5) * 5
            if phase == "end":
                draft.end_gesture()
                self._drag = None
            self._changed()

    def _begin_drag(self, start: np.ndarray) -> None:
        draft, tool = self.draft, self.click_tool.value
        draft.begin_gesture()
        kind = "none"
        drag: dict[str, Any] = {"last": start}
        if tool == WALLS and draft.cell_of(*start) is not None:
            ix, iy = draft.cell_of(*start)  # type: ignore[misc]
            kind, drag["value"] = "paint", not bool(draft.blocked[iy, ix])
        elif tool == BEACONS:
            index = draft.beacon_at(*start, self._pick_radius)
            if index is not None:
                kind, drag["index"] = "beacon", index
        elif tool == POSE and draft.cell_of(*start) is not None:
            kind = "pose"
            self.pose = np.array([*start, math.radians(float(self.heading.value))])
        drag["kind"] = kind
        self._drag = drag

    def try_in_lab(self) -> World:
        """Show the draft in the Lab tab with its filters, without saving."""
        with self.lock:
            self._require_valid()
            world = self.draft.to_world(name=f"{self.draft.name[:94]}.draft")
        self.ctx.player.pause()
        self.ctx.session.set_world(world)  # the session calls on_world back
        self.ctx.resync()
        self.ctx.notify(
            "Trying the draft",
            f"The Lab tab shows '{world.name}' (not saved): {world.width}x{world.height}, "
            f"{len(world.beacons)} beacons.",
            error=False,
        )
        return world

    def save_draft(self, overwrite: bool = False) -> Path:
        """Write the draft into the worlds folder through the uploads' validation (never over
        an existing world unless ``overwrite``); it then appears in every tab's menus."""
        catalog = self.ctx.catalogs.worlds
        with self.lock:
            self._require_valid()
            world = self.draft.to_world()
        text = world.to_json() + "\n"
        target = catalog.directory / f"{world.name}.json"
        if overwrite:
            world_from_json(text, target.name)  # the uploads' validation, then their writer
            atomic_write_text(target, text)
            catalog.rescan()
        else:
            catalog.add_file(target.name, text.encode())
        self._refresh_sources()
        self.ctx.resync()
        self.saved.content = f"Saved **{html.escape(target.name)}** in the worlds folder."
        self._saved_version = self.draft.version
        self.ctx.notify(
            "World saved",
            f"{target.name}: in every tab's World menu and in the Training tab.",
            error=False,
        )
        return target

    def frame(self, client: Any) -> None:
        """Point a client's camera straight down on the draft."""
        if client is None:
            return
        with self.lock:
            w, h, ox = self.draft.width, self.draft.height, self._offset
        box = World(name="frame", width=w, height=h, beacons=[(0.0, 0.0)])
        fov = client.camera.fov if client.camera.fov > 0 else math.radians(75.0)
        try:
            aspect = client.camera.aspect or 16 / 9
        except ZeroDivisionError:
            aspect = 16 / 9
        position, look_at = top_down_pose(box, fov, aspect)
        shift = np.array([ox, 0.0, 0.0])
        client.camera.position = position + shift
        client.camera.look_at = look_at + shift

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until every queued input is applied and the analysis of the current draft
        is complete (tests)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                idle = (
                    self._inputs.unfinished_tasks == 0
                    and self.analysis.done
                    and self.analysis.key == self._analysis_key()
                )
            if idle:
                return True
            time.sleep(0.02)
        return False

    # --- internals: edits -------------------------------------------------------------------

    @property
    def _offset(self) -> float:
        return -(self.draft.width + GAP)

    @property
    def _pick_radius(self) -> float:
        """How near a click must be to a beacon to pick it (beacons grow with the map)."""
        return 0.35 * self._unit

    def _snapped(self, x: float, y: float) -> tuple[float, float]:
        step = SNAPS.get(self.snap.value, 0.0)
        if step == 0.0:
            return float(x), float(y)
        if step == 1.0:  # cell centres
            x, y = math.floor(x) + 0.5, math.floor(y) + 0.5
            return min(x, self.draft.width - 0.5), min(y, self.draft.height - 0.5)
        return round(x / step) * step, round(y / step) * step

    def _edit(self, fn: Callable[[], object]) -> None:
        with self.lock:
            fn()
            self._changed()

    def _replace(self, fresh: WorldDraft) -> None:
        self.draft.replace(fresh)
        with self._quiet():
            self.draft_name.value = self.draft.name
            self.width.value, self.height.value = self.draft.width, self.draft.height
            self.symmetry.value = self.draft.tool
        self._after_replace()

    def _after_replace(self) -> None:
        if self.pose is not None and self.draft.cell_of(*self.pose[:2]) is None:
            self.pose = None
        self._changed()

    def _set_heading(self) -> None:
        with self.lock:
            if self.pose is not None:
                self.pose = np.array([*self.pose[:2], math.radians(float(self.heading.value))])
                self._changed()

    def _require_valid(self) -> None:
        errors = [p.message for p in self.draft.problems() if p.level == "error"]
        if errors:
            raise MepfrnnError(f"the draft is not a usable world yet: {errors[0]}")

    def _refresh_sources(self) -> None:
        catalog = self.ctx.catalogs.worlds
        self._catalog_version = catalog.version
        names = tuple(catalog.names()) or ("-",)
        if tuple(self.source.options) != names:
            value = self.source.value
            with self._quiet():
                self.source.options = names
                if value in names:
                    self.source.value = value

    def _analysis_key(self) -> tuple[int, float, bool, tuple[float, ...] | None]:
        pose = None if self.pose is None else tuple(float(v) for v in self.pose)
        return (
            self.draft.version,
            float(self.tolerance.value),
            bool(self.show_map.value),
            pose,
        )

    def _changed(self, draw: bool = True) -> None:
        """After any change: redraw, validate now, analyse in the background."""
        with self._wake:  # the panel's lock
            if draw:
                self._sync_scene()
            self._show_problems()
            self._wake.notify_all()

    def _show_problems(self) -> None:
        draft = self.draft
        problems = draft.problems()
        lines = [("✖ " if p.level == "error" else "⚠ ") + html.escape(p.message) for p in problems]
        if not any(p.level == "error" for p in problems):
            free = int((~draft.blocked).sum())
            lines.insert(
                0,
                f"✔ a valid world: {draft.width}×{draft.height}, {len(draft.beacons)} beacons, "
                f"{free} free cells",
            )
        self.problems.content = "<br/>".join(lines)
        if draft.version != self._saved_version:
            self.saved.content = ""
        self.save.disabled = self.try_it.disabled = any(p.level == "error" for p in problems)

    # --- internals: drawing -----------------------------------------------------------------

    def _sync_scene(self) -> None:
        """Bring the drawn draft up to date (under the lock): only what changed is redrawn,
        and a dragged beacon batch is moved, not replaced."""
        scene, d, drawn = self.ctx.scene, self.draft, self._drawn
        size = (d.width, d.height)
        if drawn.get("size") != size:
            drawn.clear()
            self._draw_base()
            drawn["size"] = size
        if "blocked" not in drawn or not np.array_equal(drawn["blocked"], d.blocked):
            if not add_walls(scene, self.node("draft/walls"), d.blocked, WALL_Z):
                scene.remove_by_name(self.node("draft/walls"))
            drawn["blocked"] = d.blocked
        if "beacons" not in drawn or not np.array_equal(drawn["beacons"], d.beacons):
            self._draw_beacons()
            drawn["beacons"] = d.beacons
        pose = None if self.pose is None else tuple(self.pose)
        if drawn.get("pose", ()) != pose:
            if pose is None:
                scene.remove_by_name(self.node("draft/pose"))
            else:
                scene.add_mesh_simple(
                    self.node("draft/pose"),
                    ARROW_VERTICES * (0.7 * self._unit),
                    ARROW_FACES,
                    color=POSE_COLOR,
                    side="double",
                    flat_shading=True,
                    cast_shadow=False,
                    receive_shadow=False,
                    position=(pose[0], pose[1], POSE_Z),
                    wxyz=yaw_wxyz(pose[2]),
                )
            drawn["pose"] = pose

    @property
    def _style(self) -> Style:
        return Style.for_size(self.draft.width, self.draft.height)

    @property
    def _unit(self) -> float:
        return self._style.unit

    def _draw_base(self) -> None:
        """The draft's root, floor, grid, border, caption and input plane."""
        scene, d = self.ctx.scene, self.draft
        w, h = d.width, d.height
        scene.remove_by_name(self.node("draft"))
        self._handles.clear()
        scene.add_frame(self.node("draft"), show_axes=False, position=(self._offset, 0.0, 0.0))
        add_floor(scene, self.node("draft"), w, h)
        add_border(scene, self.node("draft"), w, h, WALL_Z + 0.01, 0.07 * self._unit)
        scene.add_label(
            self.node("draft/caption"),
            "Editor draft",
            position=(0.0, h + 0.4 * self._unit, 0.0),
            anchor="bottom-left",
        )
        vertices, faces = floor_mesh(w, h, INPUT_Z)
        plane = scene.add_mesh_simple(
            self.node("draft/input"),
            vertices,
            faces,
            color=(255, 255, 255),
            opacity=0.0,
            side="double",
            cast_shadow=False,
            receive_shadow=False,
        )
        plane.on_click(self._on_click)
        plane.on_click(modifier="shift")(self._on_shift_click)
        plane.on_drag("left")(self._on_drag)
        self._handles["input"] = plane

    def _draw_beacons(self) -> None:
        scene, beacons = self.ctx.scene, self.draft.beacons
        name = self.node("draft/beacons")
        if not len(beacons):
            scene.remove_by_name(name)
            self._handles.pop("beacons", None)
            return
        handle = self._handles.get("beacons")
        if handle is not None and len(handle.batched_positions) == len(beacons):
            z = np.full((len(beacons), 1), BEACON_Z)
            handle.batched_positions = np.concatenate([beacons, z], axis=1).astype(np.float32)
            return
        self._handles["beacons"] = add_beacons(
            scene, self.node("draft"), beacons, self._style, BEACON_Z
        )

    def _draw_analysis(self) -> None:
        """Draw (under the lock) the latest analysis: ambiguity image and twin ghosts."""
        scene, a = self.ctx.scene, self.analysis
        current = a.version == self.draft.version
        if a.amap is not None and self.show_map.value and current:
            cells = a.amap.cells
            scale = max(1, min(32, 1024 // max(cells.shape)))
            scene.add_image(
                self.node("draft/ambiguity"),
                ambiguity_rgba(cells, scale),
                render_width=float(cells.shape[1]),
                render_height=float(cells.shape[0]),
                format="png",
                position=(cells.shape[1] / 2, cells.shape[0] / 2, MAP_Z),
                cast_shadow=False,
                receive_shadow=False,
            )
        elif not self.show_map.value:
            scene.remove_by_name(self.node("draft/ambiguity"))
        twins = a.twins if current else None
        if twins is None or not len(twins):
            scene.remove_by_name(self.node("draft/twins"))
        else:
            add_arrows(
                scene,
                self.node("draft/twins"),
                0.7 * self._unit,
                yaw_wxyz(twins[:, 2]),
                np.concatenate([twins[:, :2], np.full((len(twins), 1), POSE_Z)], axis=1),
                GHOST_COLOR,
                opacities=np.full(len(twins), 0.5),
            )

    # --- scene events (viser's threads): queued, applied in order by the input thread -------

    def _draft_point(self, origin: Any, direction: Any) -> np.ndarray | None:
        hit = _floor_hit(np.asarray(origin, dtype=np.float64), np.asarray(direction, float))
        return None if hit is None else hit - np.array([self._offset, 0.0])

    async def _on_click(self, event: viser.SceneNodePointerEvent) -> None:
        self._inputs.put(("click", (event.ray_origin, event.ray_direction, False)))

    async def _on_shift_click(self, event: viser.SceneNodePointerEvent) -> None:
        self._inputs.put(("click", (event.ray_origin, event.ray_direction, True)))

    async def _on_drag(self, event: viser.SceneNodeDragEvent) -> None:
        camera = np.asarray(event.client.camera.position, dtype=np.float64)
        start = np.asarray(event.start_position, dtype=np.float64) - camera
        end = np.asarray(event.end_position, dtype=np.float64) - camera
        self._inputs.put(("drag", (event.phase, camera, start, end)))

    def _input_loop(self) -> None:
        while not self._closed:
            item = self._inputs.get()
            try:
                if item is None:
                    break
                kind, args = item
                if kind == "click":
                    origin, direction, shift = args
                    point = self._draft_point(origin, direction)
                    if point is not None:
                        self._act(lambda p=point, s=shift: self.click(*p, delete=s))
                else:
                    phase, camera, start, end = args
                    a, b = self._draft_point(camera, start), self._draft_point(camera, end)
                    if a is not None and b is not None:
                        self._act(lambda a=a, b=b, ph=phase: self.drag(ph, a, b))
            except Exception:
                log.exception("editor input failed")
            finally:
                self._inputs.task_done()

    # --- the background analysis ------------------------------------------------------------

    def _analysis_loop(self) -> None:
        """Analyse the newest draft; a newer draft abandons the rest of an older analysis."""
        while True:
            with self._wake:
                while not self._closed and self._last_key == self._analysis_key():
                    self._wake.wait(0.5)
                if self._closed:
                    return
                key = self._last_key = self._analysis_key()
                try:
                    world: World | None = self.draft.to_world(name="draft")
                except MepfrnnError:
                    world = None
                self.analysis = Analysis(version=key[0], key=key)
                self._publish_text()
            try:
                self._analyse(world, key)
            except Exception:
                log.exception("editor analysis failed")
                self._update(key, done=True)

    def _stale(self, key: tuple[Any, ...]) -> bool:
        with self.lock:
            return self._closed or self._analysis_key() != key

    def _update(self, key: tuple[Any, ...], **fields: Any) -> bool:
        """Publish partial results of the analysis of ``key`` (False when outdated)."""
        with self.lock:
            if self._analysis_key() != key:
                return False
            self.analysis = replace(self.analysis, **fields)
            self._publish_text()
            self._draw_analysis()
            return True

    def _analyse(self, world: World | None, key: tuple[Any, ...]) -> None:
        _, tolerance, show_map, pose = key
        if world is None:
            self._update(key, done=True)
            return
        exact = world_symmetries(world, local=False)
        if not self._update(key, symmetries=tuple(exact), group=group_name(exact)):
            return
        cells = world.width * world.height
        if cells <= LOCAL_SEARCH_MAX_CELLS:
            if self._stale(key):
                return
            full = world_symmetries(world)
            if not self._update(key, symmetries=tuple(full)):
                return
        else:
            self._update(key, local_searched=False)
        symmetries = list(self.analysis.symmetries)
        if pose is not None and not self._stale(key):
            twins = twin_poses(
                world,
                torch.tensor([pose], dtype=torch.float32),
                symmetries,
                num_beacons=min(5, len(world.beacons)),
                unique=True,
            )
            valid = twins.valid[0].numpy()
            found = twins.poses[0].numpy()[valid]
            names = tuple(n for n, ok in zip(twins.names, valid, strict=True) if ok)
            if not self._update(key, twins=found, twin_names=names):
                return
        amap = None
        if show_map and len(world.beacons) >= 5 and not self._stale(key):
            cache_key = (world.fingerprint(), tolerance)
            amap = self._amap_cache.get(cache_key)
            if amap is None:
                amap = ambiguity_map(world, tolerance=tolerance)
                self._amap_cache = {cache_key: amap}  # the latest only
        self._update(key, amap=amap, done=True)

    def _publish_text(self) -> None:
        a = self.analysis
        if a.version != self.draft.version:
            return
        if not a.symmetries:
            self.group.content = (
                "Group: *analysing ...*" if not a.done else ("Group: fix the errors above first")
            )
        else:
            exact = [s.name for s in a.symmetries if s.kind == "exact" and not s.is_identity]
            local = [s.name for s in a.symmetries if s.kind == "local"]
            local_text = (
                f"{len(local)} local symmetr{'y' if len(local) == 1 else 'ies'}"
                + (f" ({', '.join(local[:4])}{', ...' if len(local) > 4 else ''})" if local else "")
                if a.local_searched
                else f"local symmetries not searched above {LOCAL_SEARCH_MAX_CELLS} cells"
            )
            self.group.content = (
                f"Group: **{html.escape(a.group)}**"
                + (f" ({html.escape(', '.join(exact))})" if exact else "")
                + f"<br/>{html.escape(local_text)}"
            )
        if self.pose is None:
            self.twins.content = f"Twins: pick a pose with the *{POSE}* tool"
        elif a.twins is None:
            self.twins.content = "Twins: ..." if not a.done else ""
        else:
            x, y, hd = self.pose
            self.twins.content = (
                f"Pose ({x:.2f}, {y:.2f}, {math.degrees(hd):.0f}°): **{len(a.twins)}** twin"
                f"{'' if len(a.twins) == 1 else 's'}"
                + (f" ({html.escape(', '.join(a.twin_names))})" if a.twin_names else "")
            )
        amap = a.amap
        if not self.show_map.value:
            self.map_info.content = ""
        elif amap is None:
            self.map_info.content = (
                "Ambiguity map: *computing ...*"
                if not a.done
                else ("Ambiguity map: needs a valid world with at least 5 beacons")
            )
        else:
            finite = amap.area[np.isfinite(amap.area)]
            worst = float(finite.max()) if finite.size else 0.0
            self.map_info.content = (
                f"Ambiguity map: **{100 * amap.ambiguous_share:.0f}%** of places have a "
                f"look-alike (5 ranges within {amap.tolerance:g}); the worst looks like "
                f"{worst:.0f} cells elsewhere. Clear: unique · yellow → red: 1 → 15+ cells "
                f"alike. ({amap.samples} places, every {amap.stride} cell"
                f"{'s' if amap.stride > 1 else ''}, {amap.seconds:.2f} s)"
            )
