"""The world editor's model: a draft world, its edits, undo/redo, symmetric tools, live
validation and CSV/JSON import and export -- no GUI (the lab's Editor tab only draws it).

A :class:`WorldDraft` holds an immutable :class:`DraftState` (obstacle cells and free-floating
beacons) and replaces it on every edit, so undo/redo are stacks of states and a background
computation can keep a state while the user goes on editing (``version`` says which is newer).

**Symmetric tools.** With a tool other than ``none`` every edit is copied to its images under
the tool's group of rotations/mirrors about the draft's centre (the same motions as
:mod:`mepfrnn.symmetry`'s exact candidates): toggling a cell sets its whole orbit to the new
state, a beacon is placed, moved or deleted together with its images. ``symmetrize`` applies
the group to the whole draft once (walls: union of the images; beacons: every image, without
duplicates), ``transform`` mirrors or rotates the whole draft.

**Validation.** :meth:`WorldDraft.to_world` goes through the :class:`mepfrnn.world.World`
model, the very validation uploads use; :meth:`WorldDraft.problems` adds what makes a world
unusable in the lab (fewer beacons than the measurement needs) or surprising (free space in
several regions a trajectory cannot leave), as the user edits.
"""

from __future__ import annotations

import math
import re
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import ValidationError

from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.world import World, import_reference_csv, world_from_json

#: 2x2 matrices of the point group about the centre (as in :mod:`mepfrnn.symmetry`).
MOTIONS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    "identity": ((1, 0), (0, 1)),
    "rot90": ((0, -1), (1, 0)),
    "rot180": ((-1, 0), (0, -1)),
    "rot270": ((0, 1), (-1, 0)),
    "mirror-v": ((-1, 0), (0, 1)),
    "mirror-h": ((1, 0), (0, -1)),
    "mirror-d": ((0, 1), (1, 0)),
    "mirror-a": ((0, -1), (-1, 0)),
}
#: Symmetric tools: the non-identity motions each edit is copied along.
TOOLS: dict[str, tuple[str, ...]] = {
    "none": (),
    "mirror-v": ("mirror-v",),
    "mirror-h": ("mirror-h",),
    "mirror-v+h": ("mirror-v", "mirror-h", "rot180"),
    "rot180": ("rot180",),
    "rot90": ("rot90", "rot180", "rot270"),
    "D4": ("rot90", "rot180", "rot270", "mirror-v", "mirror-h", "mirror-d", "mirror-a"),
}
_SQUARE_ONLY = frozenset({"rot90", "rot270", "mirror-d", "mirror-a"})
MAX_SIZE = 200  # cells per side of a draft (the world format allows 1000)
MAX_UNDO = 200
POINT_TOL = 1e-6
DECIMALS = 4  # new beacon coordinates are rounded to this many decimals
DEFAULT_NAME = "draft"


@dataclass(frozen=True)
class DraftState:
    """One version of a draft: ``blocked[iy, ix]`` (iy from the bottom) and beacons (M, 2).

    Never mutated: every edit makes a new state (its arrays are read-only)."""

    blocked: np.ndarray
    beacons: np.ndarray

    def __post_init__(self) -> None:
        self.blocked.setflags(write=False)
        self.beacons.setflags(write=False)

    @property
    def height(self) -> int:
        return int(self.blocked.shape[0])

    @property
    def width(self) -> int:
        return int(self.blocked.shape[1])

    def same_as(self, other: DraftState) -> bool:
        return (
            self.blocked.shape == other.blocked.shape
            and bool((self.blocked == other.blocked).all())
            and self.beacons.shape == other.beacons.shape
            and bool(np.array_equal(self.beacons, other.beacons))
        )


@dataclass(frozen=True)
class Problem:
    """A validation message: ``error`` blocks Save and Try it, ``warning`` only informs."""

    level: Literal["error", "warning"]
    message: str


def free_regions(blocked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected regions of free cells, 8-connected (a 0.2-unit step can cut a wall corner):
    labels (H, W) with -1 at blocked cells and 0..R-1 elsewhere, and the R region sizes
    (largest first). Vectorised min-label propagation with pointer jumping."""
    h, w = blocked.shape
    free = ~blocked
    big = h * w
    labels = np.where(free, np.arange(big).reshape(h, w), big)
    for _ in range(big + 1):
        padded = np.pad(labels, 1, constant_values=big)
        best = labels.copy()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                best = np.minimum(best, padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w])
        best = np.where(free, best, big)
        flat = best.ravel()
        inside = flat < big
        flat = np.where(inside, flat[np.minimum(flat, big - 1)], big)  # pointer jumping
        best = flat.reshape(h, w)
        if np.array_equal(best, labels):
            break
        labels = best
    roots, inverse, sizes = np.unique(labels[free], return_inverse=True, return_counts=True)
    order = np.argsort(-sizes, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    out = np.full((h, w), -1, dtype=np.int64)
    out[free] = rank[inverse]
    return out, sizes[order]


def safe_name(text: str) -> str:
    """A valid world name from a file name or free text (other characters become '-')."""
    name = re.sub(r"[^A-Za-z0-9_.\-]", "-", text.strip())
    name = name.lstrip("._-")[:100]
    return name or DEFAULT_NAME


@dataclass
class WorldDraft:
    """A world being edited: state, name, description, symmetric tool and undo history."""

    state: DraftState
    name: str = DEFAULT_NAME
    description: str = ""
    max_undo: int = MAX_UNDO
    version: int = 0
    _tool: str = "none"
    _undo: list[DraftState] = field(default_factory=list)
    _redo: list[DraftState] = field(default_factory=list)
    _gesture: DraftState | None = None

    # --- making one -------------------------------------------------------------------------

    @classmethod
    def empty(cls, width: int, height: int, name: str = DEFAULT_NAME) -> WorldDraft:
        """An open grid of ``width x height`` cells without beacons."""
        for label, value in (("width", width), ("height", height)):
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value != int(value)
            ):
                raise MepfrnnError(f"the {label} must be a whole number of cells, not {value}")
            if not 2 <= value <= MAX_SIZE:
                raise MepfrnnError(
                    f"the {label} must be between 2 and {MAX_SIZE} cells, not {value}"
                )
        blocked = np.zeros((int(height), int(width)), dtype=bool)
        return cls(DraftState(blocked, np.zeros((0, 2))), name=name)

    @classmethod
    def from_world(cls, world: World) -> WorldDraft:
        """A draft copy of a world (its rectangles become cells)."""
        if max(world.width, world.height) > MAX_SIZE:
            raise MepfrnnError(
                f"'{world.name}' is {world.width}x{world.height}: the editor takes maps of up "
                f"to {MAX_SIZE} cells a side"
            )
        beacons = np.asarray(world.beacons, dtype=np.float64).reshape(-1, 2)
        return cls(
            DraftState(world.blocked.copy(), beacons),
            name=world.name,
            description=world.description,
        )

    @classmethod
    def from_json(cls, text: str, source: str = "world") -> WorldDraft:
        """A draft of a world JSON file (validated as uploads are)."""
        return cls.from_world(world_from_json(text, source))

    @classmethod
    def from_csv(cls, content: bytes, filename: str = "map.csv") -> WorldDraft:
        """A draft of a reference CSV grid (0 free, 1 obstacle, 2 beacon cell), read by
        :func:`mepfrnn.world.import_reference_csv` (mePFRNN beacon convention)."""
        stem = safe_name(Path(filename).stem)
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / f"{stem}.csv"
            path.write_bytes(content)
            world = import_reference_csv(path, name=stem)
        draft = cls.from_world(world)
        draft.description = f"imported from {Path(filename).name}"
        return draft

    # --- reading ----------------------------------------------------------------------------

    @property
    def width(self) -> int:
        return self.state.width

    @property
    def height(self) -> int:
        return self.state.height

    @property
    def blocked(self) -> np.ndarray:
        return self.state.blocked

    @property
    def beacons(self) -> np.ndarray:
        return self.state.beacons

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def beacon_at(self, x: float, y: float, radius: float) -> int | None:
        """The index of the beacon nearest to (x, y) within ``radius``, or None."""
        if len(self.beacons) == 0:
            return None
        dist = np.linalg.norm(self.beacons - np.array([x, y]), axis=1)
        best = int(np.argmin(dist))
        return best if dist[best] <= radius else None

    # --- symmetric tool ---------------------------------------------------------------------

    @property
    def tool(self) -> str:
        return self._tool

    @tool.setter
    def tool(self, tool: str) -> None:
        self._check_motions(TOOLS.get(tool), tool)
        self._tool = tool

    def _check_motions(self, names: tuple[str, ...] | None, label: str) -> None:
        if names is None:
            raise MepfrnnError(f"unknown symmetric tool '{label}' (one of {', '.join(TOOLS)})")
        if self.width != self.height and set(names) & _SQUARE_ONLY:
            raise MepfrnnError(
                f"'{label}' needs a square map; this one is {self.width}x{self.height}"
            )

    def _motions(self, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Matrices (G, 2, 2) and translations (G, 2) of identity + ``names`` about the
        centre: p -> M p + t."""
        mats = np.array([MOTIONS[n] for n in ("identity", *names)], dtype=np.float64)
        centre = np.array([self.width / 2.0, self.height / 2.0])
        return mats, centre - mats @ centre

    def _image_points(self, points: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        """Images (G, N, 2) of points (N, 2)."""
        mats, ts = self._motions(names)
        return np.einsum("gij,nj->gni", mats, points) + ts[:, None]

    def _orbit_cells(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(iy, ix) of the images of cells (N, 2) as (ix, iy) under the current tool."""
        centres = np.asarray(cells, dtype=np.float64).reshape(-1, 2) + 0.5
        images = np.floor(self._image_points(centres, TOOLS[self._tool])).astype(int)
        flat = images.reshape(-1, 2)
        return flat[:, 1], flat[:, 0]

    # --- history ----------------------------------------------------------------------------

    def _commit(self, state: DraftState) -> bool:
        if state.same_as(self.state):
            return False
        if self._gesture is None:
            self._push_undo(self.state)
            self._redo.clear()
        self.state = state
        self.version += 1
        return True

    def _push_undo(self, state: DraftState) -> None:
        self._undo.append(state)
        del self._undo[: max(0, len(self._undo) - self.max_undo)]

    def begin_gesture(self) -> None:
        """Start a gesture (e.g. a drag): its edits undo as one step."""
        if self._gesture is None:
            self._gesture = self.state

    def end_gesture(self) -> None:
        """End the gesture started by :meth:`begin_gesture` (no-op without one)."""
        start, self._gesture = self._gesture, None
        if start is not None and not start.same_as(self.state):
            self._push_undo(start)
            self._redo.clear()

    @contextmanager
    def gesture(self) -> Iterator[None]:
        """``with draft.gesture(): ...`` -- the edits inside undo as one step."""
        self.begin_gesture()
        try:
            yield
        finally:
            self.end_gesture()

    def undo(self) -> bool:
        """Go back one step; False when there is nothing to undo."""
        self.end_gesture()
        if not self._undo:
            return False
        self._redo.append(self.state)
        self.state = self._undo.pop()
        self.version += 1
        return True

    def redo(self) -> bool:
        """Redo one undone step; False when there is nothing to redo."""
        self.end_gesture()
        if not self._redo:
            return False
        self._push_undo(self.state)
        self.state = self._redo.pop()
        self.version += 1
        return True

    def replace(self, other: WorldDraft) -> None:
        """Load another draft (New, Load, Import) as one undoable step; the tool stays
        unless it does not fit the new size."""
        self.end_gesture()
        self._commit(other.state)
        self.name, self.description = other.name, other.description
        if self.width != self.height and set(TOOLS[self._tool]) & _SQUARE_ONLY:
            self._tool = "none"

    # --- edits ------------------------------------------------------------------------------

    def set_cells(self, cells: np.ndarray, blocked: bool) -> int:
        """Set cells (N, 2) as (ix, iy), and their images under the tool, to blocked/free;
        returns how many cells changed. Cells outside the map are ignored."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        inside = (
            (cells[:, 0] >= 0)
            & (cells[:, 0] < self.width)
            & (cells[:, 1] >= 0)
            & (cells[:, 1] < self.height)
        )
        iy, ix = self._orbit_cells(cells[inside])
        new = self.blocked.copy()
        new[iy, ix] = bool(blocked)
        changed = int((new != self.blocked).sum())
        self._commit(DraftState(new, self.beacons.copy()))
        return changed

    def toggle_cell(self, ix: int, iy: int) -> bool:
        """Flip one cell (and its images to the same new state); returns the new state."""
        self._require_cell(ix, iy)
        value = not bool(self.blocked[iy, ix])
        self.set_cells(np.array([[ix, iy]]), value)
        return value

    def paint_segment(
        self, start: tuple[float, float], end: tuple[float, float], blocked: bool
    ) -> int:
        """Set every cell the segment start -> end passes over (sampled every 0.2 cells)."""
        a, b = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.2)) + 1)
        points = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        cells = np.unique(np.floor(points).astype(np.int64), axis=0)
        return self.set_cells(cells, blocked)

    def cell_of(self, x: float, y: float) -> tuple[int, int] | None:
        """The cell (ix, iy) holding the point, or None outside the map."""
        if not (0 <= x < self.width and 0 <= y < self.height):
            return None
        return int(x), int(y)

    def _require_cell(self, ix: int, iy: int) -> None:
        if not (0 <= ix < self.width and 0 <= iy < self.height):
            raise MepfrnnError(f"cell ({ix}, {iy}) lies outside the {self.width}x{self.height} map")

    def _require_point(self, x: float, y: float) -> np.ndarray:
        if not (np.isfinite(x) and np.isfinite(y)):
            raise MepfrnnError("a beacon needs a finite position")
        if not (0 <= x <= self.width and 0 <= y <= self.height):
            raise MepfrnnError(
                f"({x:.2f}, {y:.2f}) lies outside the {self.width}x{self.height} map"
            )
        return _snap(np.array([x, y], dtype=np.float64))

    def _new_points(self, point: np.ndarray, existing: np.ndarray) -> np.ndarray:
        """The images of ``point`` under the tool, without duplicates or beacons already in
        ``existing`` (the point itself first)."""
        images = _snap(self._image_points(point[None], TOOLS[self._tool])[:, 0])  # (G, 2)
        keep: list[np.ndarray] = []
        for p in images:  # G <= 8 images
            taken = [*keep, *existing]
            if not taken or np.linalg.norm(np.asarray(taken) - p, axis=1).min() > POINT_TOL:
                keep.append(p)
        return np.asarray(keep, dtype=np.float64).reshape(-1, 2)

    def _orbit_beacons(self, index: int) -> list[int]:
        """Indices of beacon ``index`` and of the beacons at its images under the tool."""
        images = self._image_points(self.beacons[index][None], TOOLS[self._tool])[:, 0]
        chosen = [index]
        for p in images[1:]:
            dist = np.linalg.norm(self.beacons - p, axis=1)
            dist[chosen] = np.inf
            best = int(np.argmin(dist))
            if dist[best] <= POINT_TOL:
                chosen.append(best)
        return chosen

    def add_beacon(self, x: float, y: float) -> int:
        """Place a beacon at (x, y) (anywhere in the map, walls included) and at its images;
        returns how many were added (images that coincide are placed once)."""
        point = self._require_point(x, y)
        new = self._new_points(point, self.beacons)
        self._commit(DraftState(self.blocked.copy(), np.concatenate([self.beacons, new])))
        return len(new)

    def _require_beacon(self, index: int) -> None:
        if not 0 <= index < len(self.beacons):
            raise MepfrnnError(f"there is no beacon #{index} (the draft has {len(self.beacons)})")

    def remove_beacon(self, index: int) -> int:
        """Delete a beacon and its images; returns how many were deleted."""
        self._require_beacon(index)
        gone = self._orbit_beacons(index)
        kept = np.delete(self.beacons, gone, axis=0)
        self._commit(DraftState(self.blocked.copy(), kept))
        return len(gone)

    def move_beacon(self, index: int, x: float, y: float) -> int:
        """Move a beacon (and its images) to (x, y); returns the moved beacon's new index."""
        self._require_beacon(index)
        point = self._require_point(x, y)
        kept = np.delete(self.beacons, self._orbit_beacons(index), axis=0)
        new = self._new_points(point, kept)
        self._commit(DraftState(self.blocked.copy(), np.concatenate([kept, new])))
        return len(kept)

    def clear_beacons(self) -> None:
        self._commit(DraftState(self.blocked.copy(), np.zeros((0, 2))))

    def clear_walls(self) -> None:
        self._commit(DraftState(np.zeros_like(self.blocked), self.beacons.copy()))

    def symmetrize(self) -> None:
        """Make the whole draft symmetric under the tool's group: a cell is a wall where any
        of its images is, and every beacon gets its images (without duplicates)."""
        names = TOOLS[self._tool]
        h, w = self.blocked.shape
        iy, ix = np.mgrid[0:h, 0:w]
        cells = np.stack([ix.ravel(), iy.ravel()], 1)
        images = np.floor(self._image_points(cells + 0.5, names)).astype(int)  # (G, N, 2)
        union = self.blocked[images[..., 1], images[..., 0]].any(0).reshape(h, w)
        points = self._image_points(self.beacons, names).transpose(1, 0, 2).reshape(-1, 2)
        self._commit(DraftState(union, _dedupe(points)))

    def transform(self, motion: str) -> None:
        """Mirror or rotate the whole draft (``mirror-v``, ``mirror-h``, ``rot180``,
        ``rot90``, ...; the 90-degree ones and the diagonals need a square map)."""
        if motion not in MOTIONS or motion == "identity":
            raise MepfrnnError(f"unknown transform '{motion}'")
        self._check_motions((motion,), motion)
        h, w = self.blocked.shape
        iy, ix = np.mgrid[0:h, 0:w]
        cells = np.stack([ix.ravel(), iy.ravel()], 1)
        images = np.floor(self._image_points(cells + 0.5, (motion,))[1]).astype(int)
        new = np.zeros_like(self.blocked)
        new[images[:, 1], images[:, 0]] = self.blocked[cells[:, 1], cells[:, 0]]
        beacons = self._image_points(self.beacons, (motion,))[1]
        self._commit(DraftState(new, _snap(beacons)))

    # --- checking and writing ---------------------------------------------------------------

    def world_data(self, name: str | None = None) -> dict[str, object]:
        """The draft as a world file's fields (grid rows top first)."""
        rows = np.where(self.blocked[::-1], "#", ".")
        return {
            "name": self.name if name is None else name,
            "width": self.width,
            "height": self.height,
            "grid": ["".join(row) for row in rows],
            "beacons": [(float(x), float(y)) for x, y in self.beacons],
            "description": self.description,
        }

    def to_world(self, name: str | None = None) -> World:
        """The draft as a validated :class:`World` (the upload validation); raises
        :class:`MepfrnnError` with its one-line message."""
        data = self.world_data(name)
        try:
            return World.model_validate(data)
        except ValidationError as error:
            raise MepfrnnError(describe_validation_error(error, str(data["name"]))) from None

    def to_json(self) -> str:
        """The world file text (validated)."""
        return self.to_world().to_json() + "\n"

    def problems(self, num_beacons: int = 5) -> list[Problem]:
        """Validation messages for the current draft, errors first."""
        errors: list[Problem] = []
        warnings: list[Problem] = []
        free = int((~self.blocked).sum())
        count = len(self.beacons)
        if free == 0:
            errors.append(Problem("error", "no free space: every cell is a wall"))
        if count < num_beacons:
            errors.append(
                Problem(
                    "error",
                    f"{count} beacon{'s' if count != 1 else ''}: the measurement needs the "
                    f"{num_beacons} nearest, place {num_beacons - count} more",
                )
            )
        if free and count:
            try:
                self.to_world()
            except MepfrnnError as error:
                errors.append(Problem("error", str(error)))
        if free:
            _, sizes = free_regions(self.blocked)
            if len(sizes) > 1:
                shown = ", ".join(str(int(s)) for s in sizes[:5])
                more = ", ..." if len(sizes) > 5 else ""
                warnings.append(
                    Problem(
                        "warning",
                        f"free space falls into {len(sizes)} separate regions ({shown}{more} "
                        "cells): a trajectory never leaves the region it starts in",
                    )
                )
        return errors + warnings

    def to_csv(self) -> tuple[str, list[str]]:
        """The reference CSV grid (top row first: 0 free, 1 obstacle, 2 beacon cell) and notes
        on what the format cannot hold (it puts beacons only at cell centres, in walls)."""
        grid = self.blocked[::-1].astype(np.int64)
        notes: list[str] = []
        if len(self.beacons):
            ix = np.minimum(self.beacons[:, 0].astype(int), self.width - 1)
            iy = np.minimum(self.beacons[:, 1].astype(int), self.height - 1)
            grid[self.height - 1 - iy, ix] = 2
            off = np.abs(self.beacons - (np.stack([ix, iy], 1) + 0.5)).max(1) > POINT_TOL
            walled = int((~self.blocked[iy, ix]).sum())
            shared = len(self.beacons) - len(np.unique(np.stack([ix, iy], 1), axis=0))
            if off.any():
                notes.append(f"{int(off.sum())} beacons move to their cell's centre")
            if walled:
                notes.append(f"{walled} free cells holding a beacon become walls")
            if shared:
                notes.append(f"{shared} beacons share a cell with another and are lost")
        text = "\n".join(",".join(str(v) for v in row) for row in grid) + "\n"
        return text, notes


def _dedupe(points: np.ndarray) -> np.ndarray:
    """Points (N, 2) rounded to ``DECIMALS`` and without repeats, in first-seen order."""
    if len(points) == 0:
        return np.zeros((0, 2))
    snapped = _snap(points)
    _, first = np.unique(snapped, axis=0, return_index=True)
    return snapped[np.sort(first)]


def _snap(points: np.ndarray) -> np.ndarray:
    """Coordinates rounded to ``DECIMALS`` (so they print short); -0.0 becomes 0.0."""
    return np.round(np.asarray(points, dtype=np.float64), DECIMALS) + 0.0


__all__ = [
    "DraftState",
    "MOTIONS",
    "Problem",
    "TOOLS",
    "WorldDraft",
    "free_regions",
    "safe_name",
]
