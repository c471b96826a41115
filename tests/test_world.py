"""World files: validation errors name the field, geometry conventions, reference CSV import."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.world import World, get_world, import_reference_csv, load_world, world_from_json


def world_json(**changes: object) -> str:
    data: dict[str, object] = {
        "name": "tiny",
        "width": 4,
        "height": 3,
        "grid": ["#...", "..#.", "...."],
        "beacons": [[0.5, 0.5], [3.9, 2.1]],
    }
    data.update(changes)
    return json.dumps(data)


def error_of(text: str) -> str:
    with pytest.raises(MepfrnnError) as info:
        world_from_json(text, "tiny.json")
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("tiny.json: ")
    return message


def test_valid_world_parses() -> None:
    world = world_from_json(world_json())
    assert (world.width, world.height, world.free_area) == (4, 3, 10)


@pytest.mark.parametrize(
    ("changes", "field", "words"),
    [
        ({"beacons": [[0.5, 0.5], [4.5, 1.0]]}, "beacons[1]", "outside"),
        ({"beacons": [[0.5, -0.1]]}, "beacons[0]", "outside"),
        ({"beacons": []}, "beacons", "at least 1"),
        ({"beacons": [[1.0]]}, "beacons.0.1", "required"),
        ({"grid": ["#...", "..#", "...."]}, "grid[1]", "ragged"),
        ({"grid": ["#...", "...."]}, "grid", "rows"),
        ({"grid": ["#...", "..x.", "...."]}, "grid[1]", "'x'"),
        ({"grid": ["####", "####", "####"]}, "grid", "zero free cells"),
        ({"grid": None, "rects": [{"x": 0, "y": 0, "w": 4, "h": 3}]}, "rects", "zero free cells"),
        ({"rects": [{"x": 3, "y": 0, "w": 2, "h": 1}]}, "rects[0]", "outside"),
        ({"rects": [{"x": 0, "y": 0, "w": 0, "h": 1}]}, "rects.0.w", "greater than 0"),
        ({"width": 0}, "width", "greater than 0"),
        ({"width": 1001}, "width", "less than or equal to 1000"),
        ({"beacons": [[0.5, 0.5]] * 1001}, "beacons", "at most 1000"),
        ({"name": ".."}, "name", ""),
        ({"name": "..."}, "name", ""),
        ({"name": "bad name!"}, "name", ""),
        ({"colour": "red"}, "colour", "not permitted"),
    ],
)
def test_validation_error_names_the_field(changes: dict, field: str, words: str) -> None:
    message = error_of(world_json(**changes))
    assert f"field '{field}'" in message
    assert words in message


def test_malformed_json_is_one_line_error() -> None:
    assert "Invalid JSON" in error_of('{"name": "tiny",')


def test_grid_top_row_first_and_rects_from_bottom() -> None:
    world = world_from_json(world_json(rects=[{"x": 1, "y": 0, "w": 2, "h": 1}]))
    free = world.tensors().is_free
    # grid row 0 is the top: its '#' at column 0 covers x in [0, 1), y in [2, 3)
    assert not free(torch.tensor([0.5, 2.5]))
    assert free(torch.tensor([0.5, 0.5]))
    # grid row 1 '#' at column 2: y in [1, 2)
    assert not free(torch.tensor([2.5, 1.5]))
    # the rect covers cells (1, 0) and (2, 0) counted from the bottom-left
    assert not free(torch.tensor([1.5, 0.5])) and not free(torch.tensor([2.99, 0.01]))
    assert free(torch.tensor([3.5, 0.5]))
    # outside the world is never free
    for point in ([-0.01, 1.0], [4.0, 1.0], [1.0, 3.0], [1.0, -1e-4]):
        assert not free(torch.tensor(point))


def test_json_round_trip_keeps_geometry(shipped_world: World) -> None:
    again = world_from_json(shipped_world.to_json())
    assert again.fingerprint() == shipped_world.fingerprint()
    assert np.array_equal(again.blocked, shipped_world.blocked)


def test_ascii_marks_walls_and_beacons() -> None:
    world = world_from_json(world_json(beacons=[[0.5, 2.5], [1.2, 0.3]]))
    assert world.ascii().splitlines() == ["B...", "..#.", ".b.."]


def test_unknown_world_and_missing_file() -> None:
    with pytest.raises(MepfrnnError, match="unknown world 'nowhere'"):
        get_world("nowhere")
    with pytest.raises(MepfrnnError, match="not found"):
        load_world(Path("does/not/exist.json"))


def test_binary_world_file_is_a_clean_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.json"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(MepfrnnError):
        load_world(path)


# --- reference CSV import -------------------------------------------------------------------


def read_csv(path: Path) -> list[list[int]]:
    return [[int(c) for c in line.split(",")] for line in path.read_text().split() if line]


def expected_beacons(rows: list[list[int]], convention: str) -> Counter:
    """Beacon positions written out from the reference README's formulas."""
    height = len(rows)
    out: Counter = Counter()
    for i, row in enumerate(rows):
        for j, cell in enumerate(row):
            if cell != 2:
                continue
            y0 = height - 1 - i
            if convention == "mepfrnn":
                out[(j + 0.5, y0 + 0.5)] += 1
            else:
                out.update([(j, y0), (j + 1, y0), (j, y0 + 1), (j + 1, y0 + 1)])
    return out


REFERENCE_FILES = {
    # file: (width, height, beacon cells) read off the files by eye
    "pfrnn-maze10.csv": (10, 10, 16),
    "mepfrnn-labyrinth34x14.csv": (34, 14, 14),
}


@pytest.mark.parametrize("filename", sorted(REFERENCE_FILES))
@pytest.mark.parametrize("convention", ["mepfrnn", "pfrnn"])
def test_reference_csv_import(reference_dir: Path, filename: str, convention: str) -> None:
    path = reference_dir / filename
    width, height, cells = REFERENCE_FILES[filename]
    world = import_reference_csv(path, convention)
    rows = read_csv(path)
    assert (world.width, world.height) == (width, height)
    per_cell = 1 if convention == "mepfrnn" else 4
    assert len(world.beacons) == cells * per_cell
    assert Counter(map(tuple, world.beacons)) == expected_beacons(rows, convention)
    # 1 and 2 are obstacles, 0 free; row 0 of the file is the top of the world
    blocked_top_first = np.array(rows) != 0
    assert np.array_equal(world.blocked[::-1], blocked_top_first)


def test_reference_beacon_positions_by_hand(reference_dir: Path) -> None:
    # maze row 0 (the top, y in [9, 10)) has beacon cells at columns 1 and 8
    path = reference_dir / "pfrnn-maze10.csv"
    centres = set(import_reference_csv(path, "mepfrnn").beacons)
    assert {(1.5, 9.5), (8.5, 9.5)} <= centres
    corners = Counter(import_reference_csv(path, "pfrnn").beacons)
    assert all(corners[p] >= 1 for p in [(1, 9), (2, 9), (1, 10), (2, 10)])
    # column 1 holds beacon cells in rows 0-2 stacked: shared corners are kept as duplicates
    assert corners[(1, 9)] == 2
    # labyrinth: beacon cells at column 2 of rows 0 and 1 (y in [13, 14) and [12, 13))
    lab = set(import_reference_csv(reference_dir / "mepfrnn-labyrinth34x14.csv").beacons)
    assert {(2.5, 13.5), (2.5, 12.5)} <= lab


def test_load_world_reads_csv_with_mepfrnn_convention(reference_dir: Path) -> None:
    world = load_world(reference_dir / "mepfrnn-labyrinth34x14.csv")
    assert world.name == "mepfrnn-labyrinth34x14"
    assert len(world.beacons) == 14


@pytest.mark.parametrize(
    ("text", "words"),
    [("0,1\n0,3\n", "other than 0, 1 or 2"), ("0,1\n0\n", "row 2"), ("0,a\n", "non-integer")],
)
def test_bad_csv_is_one_line_error(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(MepfrnnError, match=words):
        import_reference_csv(path)


def test_shipped_worlds_match_the_design(shipped_worlds: dict[str, World]) -> None:
    assert set(shipped_worlds) >= {"world10", "world18", "world27", "labyrinth"}
    sizes = {name: (w.width, w.height) for name, w in shipped_worlds.items()}
    assert sizes["world10"] == (10, 10)
    assert sizes["world18"] == (18, 18)
    assert sizes["world27"] == (27, 27)
    for name in ("world10", "world18", "world27"):
        blocked = shipped_worlds[name].blocked
        # symmetric under rotation by 90 degrees and reflection
        assert np.array_equal(blocked, np.rot90(blocked))
        assert np.array_equal(blocked, blocked[::-1])
    lab = shipped_worlds["labyrinth"]
    assert not np.array_equal(lab.blocked, lab.blocked[::-1])
    assert not np.array_equal(lab.blocked, lab.blocked[:, ::-1])
    # "beacons in the walls": every labyrinth beacon lies in an obstacle cell
    for x, y in lab.beacons:
        assert lab.blocked[min(int(y), lab.height - 1), min(int(x), lab.width - 1)]


# --- the CSV import on files the test writes (runs on a fresh clone too) -------------------


def test_csv_import_on_a_written_grid_keeps_top_row_on_top(tmp_path: Path) -> None:
    """An asymmetric 4x3 grid written here: a flipped or transposed import fails."""
    rows = [
        [2, 0, 0, 1],  # top row: a beacon cell top-left, a wall top-right
        [0, 0, 0, 0],
        [0, 1, 0, 0],  # bottom row: one wall
    ]
    path = tmp_path / "tiny.csv"
    path.write_text("\n".join(",".join(map(str, row)) for row in rows) + "\n")
    world = import_reference_csv(path, "mepfrnn")
    assert (world.width, world.height) == (4, 3)
    assert world.blocked[2, 0] and world.blocked[2, 3]  # y index 2 = the top row
    assert world.blocked[0, 1] and not world.blocked[0, 0]  # y index 0 = the bottom row
    assert int(world.blocked.sum()) == 3
    assert world.beacons == [(0.5, 2.5)]  # the beacon cell's centre, at the top
    corners = Counter(map(tuple, import_reference_csv(path, "pfrnn").beacons))
    assert corners == Counter({(0.0, 2.0): 1, (1.0, 2.0): 1, (0.0, 3.0): 1, (1.0, 3.0): 1})
