"""The world editor's model (issue 16): edits, undo/redo, symmetric tools, validation,
import/export, the ambiguity map -- all without a GUI."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from mepfrnn.ambiguity import ambiguity_map, group_name, sample_stride
from mepfrnn.editing import TOOLS, WorldDraft, free_regions, safe_name
from mepfrnn.errors import MepfrnnError
from mepfrnn.symmetry import twin_poses, world_symmetries
from mepfrnn.world import World, get_world, world_from_json


def blocked_cells(draft: WorldDraft) -> set[tuple[int, int]]:
    iy, ix = np.nonzero(draft.blocked)
    return {(int(x), int(y)) for x, y in zip(ix, iy, strict=True)}


def beacon_set(draft: WorldDraft) -> set[tuple[float, float]]:
    return {(round(float(x), 6), round(float(y), 6)) for x, y in draft.beacons}


def d4_ring(size: int = 6) -> WorldDraft:
    """A small D4 world built with the D4 tool: 4 walls and 8 beacons."""
    draft = WorldDraft.empty(size, size, name="ring")
    draft.tool = "D4"
    draft.toggle_cell(1, 1)
    draft.add_beacon(0.5, 2.5)
    return draft


# --- edits and history -----------------------------------------------------------------------


def test_toggle_undo_redo_and_versions() -> None:
    draft = WorldDraft.empty(8, 5)
    assert draft.blocked.shape == (5, 8) and not draft.blocked.any()
    assert draft.toggle_cell(2, 3) is True
    assert blocked_cells(draft) == {(2, 3)}
    assert draft.toggle_cell(2, 3) is False and not draft.blocked.any()
    v = draft.version
    assert draft.undo() and blocked_cells(draft) == {(2, 3)} and draft.version == v + 1
    assert draft.undo() and not draft.blocked.any()
    assert not draft.undo()  # nothing left
    assert draft.redo() and blocked_cells(draft) == {(2, 3)}
    draft.add_beacon(1.25, 4.75)  # a new edit drops the redo stack
    assert not draft.can_redo and not draft.redo()
    assert draft.beacons.tolist() == [[1.25, 4.75]]
    with pytest.raises(MepfrnnError, match="outside"):
        draft.toggle_cell(8, 0)
    with pytest.raises(MepfrnnError, match="outside"):
        draft.add_beacon(9.0, 1.0)


def test_states_are_immutable_snapshots() -> None:
    draft = WorldDraft.empty(4, 4)
    before = draft.state
    draft.toggle_cell(0, 0)
    assert not before.blocked.any() and draft.blocked[0, 0]
    with pytest.raises(ValueError):
        draft.blocked[1, 1] = True  # read-only: edits go through the draft


def test_a_drag_gesture_undoes_as_one_step() -> None:
    draft = WorldDraft.empty(10, 10)
    draft.toggle_cell(9, 9)
    with draft.gesture():
        draft.paint_segment((0.5, 0.5), (5.5, 0.5), True)
        draft.paint_segment((5.5, 0.5), (5.5, 3.5), True)
    assert blocked_cells(draft) == {
        (9, 9),
        *((x, 0) for x in range(6)),
        *((5, y) for y in (1, 2, 3)),
    }
    draft.undo()
    assert blocked_cells(draft) == {(9, 9)}  # the whole stroke at once
    draft.redo()
    assert len(blocked_cells(draft)) == 10


def test_beacons_move_and_delete_and_undo_depth_is_bounded() -> None:
    draft = WorldDraft.empty(6, 6)
    draft.max_undo = 3
    for x in (1.0, 2.0, 3.0, 4.0, 5.0):
        draft.add_beacon(x, 1.5)
    assert draft.beacon_at(2.1, 1.6, 0.3) == 1 and draft.beacon_at(2.5, 3.0, 0.3) is None
    new_index = draft.move_beacon(1, 2.33333, 5.9)
    assert draft.beacons[new_index].tolist() == [2.3333, 5.9]  # free-floating, 4 decimals
    assert draft.remove_beacon(0) == 1 and len(draft.beacons) == 4
    for _ in range(3):
        assert draft.undo()
    assert not draft.undo()  # only max_undo steps kept


# --- symmetric tools -------------------------------------------------------------------------


def test_d4_tool_copies_every_edit_to_its_images() -> None:
    draft = d4_ring()
    assert blocked_cells(draft) == {(1, 1), (4, 1), (1, 4), (4, 4)}
    assert beacon_set(draft) == {
        (0.5, 2.5), (0.5, 3.5), (5.5, 2.5), (5.5, 3.5),
        (2.5, 0.5), (3.5, 0.5), (2.5, 5.5), (3.5, 5.5),
    }  # fmt: skip
    world = draft.to_world()
    exact = [s.name for s in world_symmetries(world) if s.kind == "exact"]
    assert len(exact) == 8 and group_name(world_symmetries(world)) == "D4"
    # Moving one beacon moves its whole orbit; deleting one deletes the orbit.
    index = draft.beacon_at(0.5, 2.5, 0.1)
    assert index is not None
    draft.move_beacon(index, 1.0, 2.0)
    assert (1.0, 2.0) in beacon_set(draft) and (0.5, 2.5) not in beacon_set(draft)
    assert len(draft.beacons) == 8 and group_name(world_symmetries(draft.to_world())) == "D4"
    assert draft.remove_beacon(0) == 8 and len(draft.beacons) == 0
    # Toggling a wall cell of the orbit frees the whole orbit (same new state, not a flip).
    draft.toggle_cell(0, 0)
    draft.tool = "none"
    draft.toggle_cell(5, 5)  # one corner back to free, alone
    assert blocked_cells(draft) == {(1, 1), (4, 1), (1, 4), (4, 4), (0, 5), (5, 0), (0, 0)}


def test_mirror_tool_places_points_on_the_axis_once() -> None:
    draft = WorldDraft.empty(7, 4)
    draft.tool = "mirror-v"
    assert draft.add_beacon(3.5, 1.0) == 1  # on the axis x = 3.5
    assert draft.add_beacon(1.0, 1.0) == 2
    assert beacon_set(draft) == {(3.5, 1.0), (1.0, 1.0), (6.0, 1.0)}
    draft.toggle_cell(3, 2)  # the middle column is its own image
    assert blocked_cells(draft) == {(3, 2)}


def test_square_only_tools_are_refused_on_a_rectangle() -> None:
    draft = WorldDraft.empty(6, 4)
    for tool in ("rot90", "D4"):
        with pytest.raises(MepfrnnError, match="square"):
            draft.tool = tool
    with pytest.raises(MepfrnnError, match="square"):
        draft.transform("rot90")
    with pytest.raises(MepfrnnError, match="unknown symmetric tool"):
        draft.tool = "spiral"
    draft.tool = "mirror-v+h"  # fine on any rectangle
    assert set(TOOLS) >= {"none", "mirror-v", "mirror-h", "mirror-v+h", "rot180", "rot90", "D4"}


def test_symmetrize_and_whole_map_transforms() -> None:
    rng = np.random.default_rng(3)
    draft = WorldDraft.empty(9, 9)
    draft.set_cells(rng.integers(0, 9, (12, 2)), True)
    for x, y in rng.uniform(0.2, 8.8, (6, 2)):
        draft.add_beacon(x, y)
    original = draft.state
    for motion in ("mirror-v", "mirror-h", "rot180", "mirror-d"):
        draft.transform(motion)
        draft.transform(motion)
        assert np.array_equal(draft.blocked, original.blocked), motion
        assert beacon_set(draft) == {(round(x, 6), round(y, 6)) for x, y in original.beacons}
    for _ in range(4):
        draft.transform("rot90")
    assert np.array_equal(draft.blocked, original.blocked)
    draft.transform("mirror-v")
    assert np.array_equal(draft.blocked, original.blocked[:, ::-1])
    draft.undo()
    draft.tool = "rot90"
    draft.symmetrize()
    names = {s.name for s in world_symmetries(draft.to_world()) if s.kind == "exact"}
    assert {"rot90", "rot180", "rot270"} <= names
    assert (draft.blocked | original.blocked).sum() == draft.blocked.sum()  # union: walls kept


# --- validation, files -----------------------------------------------------------------------


def test_problems_appear_while_editing() -> None:
    draft = WorldDraft.empty(6, 6, name="room")
    messages = [p.message for p in draft.problems()]
    assert any("0 beacons" in m and "place 5 more" in m for m in messages)
    draft = d4_ring()
    assert draft.problems() == []
    draft.tool = "none"
    draft.set_cells(np.array([[3, y] for y in range(6)]), True)  # a wall splits the room
    (warning,) = draft.problems()
    assert warning.level == "warning" and "2 separate regions" in warning.message
    draft.name = "bad name!"
    errors = [p for p in draft.problems() if p.level == "error"]
    assert errors and "name" in errors[0].message
    with pytest.raises(MepfrnnError, match="name"):
        draft.to_world()
    full = WorldDraft.empty(3, 3)
    full.set_cells(np.array([[x, y] for x in range(3) for y in range(3)]), True)
    assert "no free space" in full.problems()[0].message
    with pytest.raises(MepfrnnError, match="width"):
        WorldDraft.empty(1, 5)
    with pytest.raises(MepfrnnError, match="whole number"):
        WorldDraft.empty(float("nan"), 5)
    huge = World(name="huge", width=300, height=10, beacons=[(1.0, 1.0)])
    with pytest.raises(MepfrnnError, match="up to 200 cells"):
        WorldDraft.from_world(huge)


def test_free_regions_are_8_connected_and_vectorised() -> None:
    blocked = np.array(
        [[0, 1, 0, 0], [1, 0, 1, 1], [1, 1, 1, 0], [0, 1, 1, 0]], dtype=bool
    )  # (0,0)-(1,1)-(0,2)... diagonal neighbours join, the right column is its own
    labels, sizes = free_regions(blocked)
    assert sizes.tolist() == [4, 2, 1]
    assert labels[0, 0] == labels[1, 1] == labels[0, 2] == labels[0, 3] == 0
    assert labels[2, 3] == labels[3, 3] == 1 and labels[3, 0] == 2
    assert (labels[blocked] == -1).all()
    snake = np.ones((99, 99), dtype=bool)
    snake[::2] = False
    for i, row in enumerate(range(1, 99, 2)):
        snake[row, 98 if i % 2 == 0 else 0] = False
    started = time.perf_counter()
    _, sizes = free_regions(snake)
    assert sizes.tolist() == [int((~snake).sum())]
    assert time.perf_counter() - started < 2.0


@pytest.mark.parametrize("name", ["world10", "world18", "labyrinth"])
def test_shipped_worlds_round_trip_through_a_draft(name: str) -> None:
    world = get_world(name)
    draft = WorldDraft.from_world(world)
    assert draft.problems() == []
    again = world_from_json(draft.to_json())
    assert again.fingerprint() == world.fingerprint() and again.name == name


def test_csv_import_and_export() -> None:
    text = "0,0,2,0\n1,0,0,0\n0,0,0,2\n"
    draft = WorldDraft.from_csv(text.encode(), "my map.csv")
    assert draft.name == "my-map" and (draft.width, draft.height) == (4, 3)
    assert beacon_set(draft) == {(2.5, 2.5), (3.5, 0.5)}  # beacon cells' centres
    assert blocked_cells(draft) == {(0, 1), (2, 2), (3, 0)}  # beacon cells are walls
    out, notes = draft.to_csv()
    assert out == text and notes == []
    draft.add_beacon(0.2, 0.3)  # free-floating, in a free cell: the format cannot hold it
    out, notes = draft.to_csv()
    assert out.splitlines()[-1] == "2,0,0,2"
    assert any("centre" in n for n in notes) and any("become walls" in n for n in notes)
    with pytest.raises(MepfrnnError, match="line 2"):
        WorldDraft.from_csv(b"0,1\n0,x\n", "broken.csv")


def test_json_import_refuses_what_uploads_refuse() -> None:
    world = get_world("world10")
    assert WorldDraft.from_json(world.to_json()).to_world().fingerprint() == world.fingerprint()
    with pytest.raises(MepfrnnError, match="beacons"):
        WorldDraft.from_json('{"name": "x", "width": 3, "height": 3, "beacons": []}')
    assert safe_name("  ../my world (2).json") == "my-world--2-.json"
    assert safe_name("!!!") == "draft"


# --- live analysis ---------------------------------------------------------------------------


def test_group_names() -> None:
    assert group_name(world_symmetries(get_world("world10"))) == "D4"
    assert group_name(world_symmetries(get_world("labyrinth"))) == "C1 (trivial)"
    draft = WorldDraft.empty(6, 4)
    draft.tool = "mirror-v"
    draft.toggle_cell(0, 0)
    for x, y in ((0.5, 0.5), (1.5, 2.5), (2.5, 1.5)):
        draft.add_beacon(x, y)
    assert group_name(world_symmetries(draft.to_world())) == "D1 (mirror-v)"
    draft.tool = "mirror-v+h"
    draft.symmetrize()
    assert group_name(world_symmetries(draft.to_world())) == "D2 (mirror-h, mirror-v)"


def test_exact_symmetries_without_the_local_search() -> None:
    world = get_world("world18")
    everything = world_symmetries(world)
    exact = world_symmetries(world, local=False)
    assert [s.name for s in exact] == [s.name for s in everything if s.kind == "exact"]
    assert any(s.kind == "local" for s in everything)


def test_ambiguity_map_counts_the_twins_of_a_symmetric_world() -> None:
    world = get_world("world10")
    amap = ambiguity_map(world)
    assert amap.stride == 1 and amap.samples == world.free_area
    cells = amap.cells
    assert cells.shape == (10, 10) and np.isnan(cells[world.blocked]).all()
    # Every free cell centre looks like at least its exact twins farther than the exclusion.
    iy, ix = np.nonzero(~world.blocked)
    poses = torch.tensor(np.stack([ix + 0.5, iy + 0.5, np.zeros(len(ix))], 1), dtype=torch.float32)
    twins = twin_poses(world, poses, unique=True)
    far = torch.linalg.vector_norm(twins.poses[..., :2] - poses[:, None, :2], dim=-1) > 1.0
    expected = (twins.valid & far).sum(1).numpy()
    assert (cells[iy, ix] >= expected).all() and expected.max() == 7
    assert amap.ambiguous_share == 1.0
    # The labyrinth has no symmetry: few places look like another one.
    assert ambiguity_map(get_world("labyrinth")).ambiguous_share < 0.2


def test_ambiguity_map_is_bounded_on_a_100x100_map() -> None:
    rng = np.random.default_rng(0)
    draft = WorldDraft.empty(100, 100)
    draft.set_cells(rng.integers(0, 100, (1500, 2)), True)
    for x, y in rng.uniform(0, 100, (30, 2)):
        draft.add_beacon(x, y)
    world = draft.to_world()
    started = time.perf_counter()
    amap = ambiguity_map(world, max_samples=2500)
    assert time.perf_counter() - started < 10.0  # about 0.3 s on one free core
    assert amap.stride == sample_stride(world.free_area, 2500) == 2
    assert amap.samples <= 2500 and amap.cells.shape == (100, 100)
    with pytest.raises(MepfrnnError):
        ambiguity_map(world, num_beacons=31)
