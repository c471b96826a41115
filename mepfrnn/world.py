"""World files: a pydantic model for 2D grid worlds with obstacles and free-floating beacons.

A world file is JSON::

    {
      "name": "world10", "width": 10, "height": 10,
      "grid": ["..#.......", ...],          # optional: `height` rows, TOP row first, '#' blocked
      "rects": [{"x": 0, "y": 0, "w": 2, "h": 1}],   # optional blocked cell rectangles
      "beacons": [[2.5, 7.25], ...],        # free-floating (x, y), anywhere in the world
      "description": "..."
    }

Coordinates: x to the right, y upwards, one unit per cell; the world is [0, width] x [0, height].
Grid row 0 is the top of the world (as in the reference CSV files); rectangle cells are counted
from the bottom-left corner. Beacons may sit inside obstacles ("beacons in the walls").
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.geometry import WorldTensors
from mepfrnn.paths import shipped, work_path

FREE_CHARS = frozenset(".0 ")
BLOCKED_CHARS = frozenset("#1")
#: The shipped worlds (read-only; mepfrnn.paths): the clone's worlds/ or the wheel's copy.
WORLDS_DIR = shipped("worlds")
#: Bounds of the format: sides up to 1000 cells and up to 1000 beacons, so the filters' lookup
#: tables of any valid world build in seconds (about 5 s for 1000 x 1000 cells with 1000
#: beacons on one core) and fit in memory; the shipped worlds have at most 81 beacons.
MAX_SIDE = 1000
MAX_BEACONS = 1000


class Rect(BaseModel):
    """A rectangle of blocked unit cells: columns x..x+w-1, rows y..y+h-1 from the bottom."""

    model_config = ConfigDict(extra="forbid")

    x: int = Field(ge=0)
    y: int = Field(ge=0)
    w: int = Field(gt=0)
    h: int = Field(gt=0)


class World(BaseModel):
    """A 2D grid world: size, obstacles (grid and/or rectangles) and beacons."""

    model_config = ConfigDict(extra="forbid")

    # Starts with a letter or digit: no ".", "..", or hidden names that a path would misread.
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
    width: int = Field(gt=0, le=MAX_SIDE)
    height: int = Field(gt=0, le=MAX_SIDE)
    grid: list[str] | None = None
    rects: list[Rect] = Field(default_factory=list)
    beacons: list[tuple[float, float]] = Field(min_length=1, max_length=MAX_BEACONS)
    description: str = ""

    @model_validator(mode="after")
    def _check(self) -> World:
        # Messages start with the field they concern (the model-level error has no location).
        if self.grid is not None:
            if len(self.grid) != self.height:
                raise ValueError(f"field 'grid': {len(self.grid)} rows but height is {self.height}")
            for i, row in enumerate(self.grid):
                if len(row) != self.width:
                    raise ValueError(
                        f"field 'grid[{i}]': row has {len(row)} cells but width is "
                        f"{self.width} (ragged grid)"
                    )
                bad = set(row) - FREE_CHARS - BLOCKED_CHARS
                if bad:
                    raise ValueError(
                        f"field 'grid[{i}]': unknown cell characters {sorted(bad)} "
                        "(use '.' free, '#' blocked)"
                    )
        for i, rect in enumerate(self.rects):
            if rect.x + rect.w > self.width or rect.y + rect.h > self.height:
                raise ValueError(
                    f"field 'rects[{i}]': reaches outside the {self.width}x{self.height} world"
                )
        for i, (bx, by) in enumerate(self.beacons):
            if not (np.isfinite(bx) and np.isfinite(by)):
                raise ValueError(f"field 'beacons[{i}]': ({bx}, {by}) is not a finite point")
            if not (0.0 <= bx <= self.width and 0.0 <= by <= self.height):
                raise ValueError(
                    f"field 'beacons[{i}]': ({bx}, {by}) lies outside the "
                    f"{self.width}x{self.height} world"
                )
        if self.blocked.all():
            field = "grid" if self.grid is not None else "rects"
            raise ValueError(f"field '{field}': every cell is blocked (zero free cells)")
        return self

    # --- derived geometry -------------------------------------------------------------------

    @cached_property
    def blocked(self) -> np.ndarray:
        """Bool array (height, width), ``blocked[iy, ix]`` with ``iy`` counted from the bottom."""
        blocked = np.zeros((self.height, self.width), dtype=bool)
        if self.grid is not None:
            rows = np.array([[c in BLOCKED_CHARS for c in row] for row in self.grid], dtype=bool)
            blocked |= rows[::-1]
        for rect in self.rects:
            blocked[rect.y : rect.y + rect.h, rect.x : rect.x + rect.w] = True
        return blocked

    @property
    def free_area(self) -> int:
        """Number of free unit cells (the free area in square units)."""
        return int((~self.blocked).sum())

    @property
    def beacon_array(self) -> np.ndarray:
        return np.asarray(self.beacons, dtype=np.float32).reshape(-1, 2)

    def tensors(self, device: torch.device | str = "cpu") -> WorldTensors:
        """The world as tensors for vectorised simulation and filtering."""
        blocked = torch.from_numpy(self.blocked.copy()).to(device)
        iy, ix = np.nonzero(~self.blocked)
        free_cells = torch.from_numpy(np.stack([ix, iy], axis=1)).long().to(device)
        beacons = torch.from_numpy(self.beacon_array).to(device)
        return WorldTensors(blocked, beacons, free_cells, self.width, self.height)

    def as_image(self) -> np.ndarray:
        """Float32 (height, width) map for convolutional encoders, TOP row first: 1 obstacle,
        0 free, 2 where a beacon lies (as in the reference CSV files)."""
        image = self.blocked[::-1].astype(np.float32)
        for bx, by in self.beacon_array:
            ix = min(int(bx), self.width - 1)
            iy = min(int(by), self.height - 1)
            image[self.height - 1 - iy, ix] = 2.0
        return np.ascontiguousarray(image)

    def ascii(self) -> str:
        """ASCII picture, top row first: '#' obstacle, '.' free, 'B' an obstacle cell holding a
        beacon, 'b' a free cell holding a beacon (so beacons never hide the walls)."""
        chars = np.where(self.blocked[::-1], "#", ".").astype("<U1")
        for bx, by in self.beacon_array:
            ix = min(int(bx), self.width - 1)
            iy = min(int(by), self.height - 1)
            chars[self.height - 1 - iy, ix] = "B" if self.blocked[iy, ix] else "b"
        return "\n".join("".join(row) for row in chars)

    def fingerprint(self) -> str:
        """A short stable hash of the geometry (obstacles and beacons), for checkpoints."""
        import hashlib

        digest = hashlib.sha256()
        digest.update(f"{self.width}x{self.height}".encode())
        digest.update(np.packbits(self.blocked).tobytes())
        digest.update(np.round(self.beacon_array.astype(np.float64), 6).tobytes())
        return digest.hexdigest()[:16]

    # --- files ------------------------------------------------------------------------------

    def to_json(self) -> str:
        return self.model_dump_json(indent=2, exclude_defaults=True)

    def save(self, path: Path) -> None:
        path.write_text(self.to_json() + "\n")


def world_from_json(text: str, source: str = "world") -> World:
    """Parse and validate a world from JSON text; errors are one line naming the field."""
    try:
        return World.model_validate_json(text)
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, source)) from None


def load_world(path: str | Path) -> World:
    """Load a world file (JSON, or a reference CSV grid with the mePFRNN beacon convention)."""
    path = Path(path)
    if not path.is_file():
        raise MepfrnnError(f"world file not found: {path}")
    if path.suffix.lower() == ".csv":
        return import_reference_csv(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise MepfrnnError(f"cannot read world file {path}: {error}") from None
    return world_from_json(text, str(path))


def world_paths(directory: Path = WORLDS_DIR) -> dict[str, Path]:
    """World files in a directory by name (file stem), sorted."""
    if not directory.is_dir():
        return {}
    return {p.stem: p for p in sorted(directory.glob("*.json"))}


def get_world(name_or_path: str, directory: Path = WORLDS_DIR) -> World:
    """A shipped world by name (``world10``), one of yours in the work root's ``worlds/`` by
    name, or any world file by path."""
    paths = world_paths(directory)
    if name_or_path in paths:
        return load_world(paths[name_or_path])
    mine = world_paths(work_path("worlds"))
    if name_or_path in mine:
        return load_world(mine[name_or_path])
    candidate = Path(name_or_path)
    if candidate.suffix or candidate.exists():
        return load_world(candidate)
    known = ", ".join(paths) or "none"
    raise MepfrnnError(f"unknown world '{name_or_path}' (shipped worlds: {known})")


BeaconConvention = Literal["mepfrnn", "pfrnn"]


def import_reference_csv(
    path: str | Path, convention: BeaconConvention = "mepfrnn", name: str | None = None
) -> World:
    """Import a reference implementation's CSV grid (0 free, 1 obstacle, 2 beacon cell).

    ``convention`` picks where beacons go: ``mepfrnn`` one at each beacon cell's centre,
    ``pfrnn`` four at its corners (duplicates kept, as the PF-RNN reference does). Beacon cells
    are obstacles in both.
    """
    path = Path(path)
    if not path.is_file():
        raise MepfrnnError(f"CSV map not found: {path}")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        raise MepfrnnError(f"cannot read CSV map {path}: {error}") from None
    rows: list[list[int]] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            cells = [int(token) for token in line.split(",")]
        except ValueError:
            raise MepfrnnError(f"{path}: line {line_no} holds a non-integer cell") from None
        if any(c not in (0, 1, 2) for c in cells):
            raise MepfrnnError(f"{path}: line {line_no} holds a cell other than 0, 1 or 2")
        rows.append(cells)
    if not rows:
        raise MepfrnnError(f"{path}: empty CSV map")
    width, height = len(rows[0]), len(rows)
    for line_no, row in enumerate(rows, start=1):
        if len(row) != width:
            raise MepfrnnError(f"{path}: row {line_no} has {len(row)} cells, expected {width}")
    beacons: list[tuple[float, float]] = []
    for i, row in enumerate(rows):
        y0 = height - 1 - i
        for j, cell in enumerate(row):
            if cell != 2:
                continue
            if convention == "mepfrnn":
                beacons.append((j + 0.5, y0 + 0.5))
            else:
                beacons += [(j, y0), (j + 1, y0), (j, y0 + 1), (j + 1, y0 + 1)]
    grid = ["".join("." if c == 0 else "#" for c in row) for row in rows]
    data = {
        "name": name or path.stem,
        "width": width,
        "height": height,
        "grid": grid,
        "beacons": beacons,
        "description": f"imported from {path.name} ({convention} beacon convention)",
    }
    try:
        return World.model_validate(data)
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, str(path))) from None
