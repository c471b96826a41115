"""Simulator invariants on every shipped world, reproducibility, fixed starts, data files."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from mepfrnn.data import (
    load_or_simulate,
    load_split_prefix,
    load_trajectories,
    save_trajectories,
    split_path,
)
from mepfrnn.errors import MepfrnnError
from mepfrnn.geometry import wrap_angle
from mepfrnn.simulate import Trajectories, simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, world_from_json

BATCH = 200
CONFIG = SimConfig(steps=60)
EPS = 1e-4


@pytest.fixture(scope="module")
def runs(shipped_worlds: dict[str, World]) -> dict[str, Trajectories]:
    return {name: simulate(w, BATCH, CONFIG, seed=7) for name, w in shipped_worlds.items()}


def free_numpy(world: World, xy: np.ndarray) -> np.ndarray:
    """Free-space test written independently of WorldTensors.is_free."""
    x, y = xy[..., 0], xy[..., 1]
    inside = (x >= 0) & (x < world.width) & (y >= 0) & (y < world.height)
    ix = np.clip(np.floor(x).astype(int), 0, world.width - 1)
    iy = np.clip(np.floor(y).astype(int), 0, world.height - 1)
    return inside & ~world.blocked[iy, ix]


def test_shapes_and_heading_range(shipped_world: World, runs: dict[str, Trajectories]) -> None:
    run = runs[shipped_world.name]
    assert run.starts.shape == (BATCH, 3)
    assert run.states.shape == run.motions.shape == (BATCH, CONFIG.steps, 3)
    assert run.measurements.shape == (BATCH, CONFIG.steps, CONFIG.num_beacons)
    assert run.collided.shape == (BATCH, CONFIG.steps)
    for heading in (run.states[..., 2], run.starts[:, 2]):
        assert bool((heading > -math.pi).all() and (heading <= math.pi).all())


def test_never_inside_an_obstacle_or_outside(
    shipped_world: World, runs: dict[str, Trajectories]
) -> None:
    run = runs[shipped_world.name]
    assert free_numpy(shipped_world, run.starts[:, :2].numpy()).all()
    assert free_numpy(shipped_world, run.states[..., :2].numpy()).all()


def test_motions_are_the_true_displacements(
    shipped_world: World, runs: dict[str, Trajectories]
) -> None:
    run = runs[shipped_world.name]
    previous = torch.cat([run.starts[:, None], run.states[:, :-1]], dim=1)
    assert torch.allclose(previous[..., :2] + run.motions[..., :2], run.states[..., :2], atol=EPS)
    turned = wrap_angle(run.states[..., 2] - previous[..., 2])
    assert torch.allclose(wrap_angle(turned - run.motions[..., 2]), torch.zeros(()), atol=EPS)
    assert bool((run.motions[..., 2].abs() <= math.pi + EPS).all())


def test_steps_within_noise_bounds_except_collisions(
    shipped_world: World, runs: dict[str, Trajectories]
) -> None:
    run = runs[shipped_world.name]
    length = run.motions[..., :2].norm(dim=-1)
    low, high = CONFIG.speed_bounds()
    assert (low, high) == pytest.approx((0.18, 0.22))
    assert CONFIG.max_heading_step() == pytest.approx(2 * math.pi * 0.01)
    calm = ~run.collided
    assert bool(calm.any())
    assert bool((length[calm] >= low - EPS).all() and (length[calm] <= high + EPS).all())
    assert bool((run.motions[..., 2][calm].abs() <= CONFIG.max_heading_step() + EPS).all())
    # a collision step moves at most a full step (zero when no free heading was found)
    assert bool((length <= high + EPS).all())


def test_collisions_happen_and_turn_the_object(runs: dict[str, Trajectories]) -> None:
    run = runs["world10"]  # small world: many wall hits
    assert 0.01 < float(run.collided.float().mean()) < 0.5
    turns = run.motions[..., 2][run.collided].abs()
    assert float(turns.max()) > 10 * CONFIG.max_heading_step()


def test_measurements_within_noise_of_true_sorted_distances(
    shipped_world: World, runs: dict[str, Trajectories]
) -> None:
    run = runs[shipped_world.name]
    xy = run.states[..., :2].double().numpy()
    beacons = np.asarray(shipped_world.beacons, dtype=np.float64)
    distances = np.linalg.norm(xy[..., None, :] - beacons, axis=-1)
    true = np.sort(distances, axis=-1)[..., : CONFIG.num_beacons]
    error = run.measurements.double().numpy() - true
    assert np.abs(error).max() <= CONFIG.measurement_noise + EPS
    # the noise is really there and spans its range
    assert np.abs(error).max() > 0.9 * CONFIG.measurement_noise
    assert abs(error.mean()) < 0.01


def test_start_uniform_over_free_space(shipped_worlds: dict[str, World]) -> None:
    world = shipped_worlds["world10"]
    run = simulate(world, 4000, SimConfig(steps=1), seed=1)
    cells = np.floor(run.starts[:, :2].numpy()).astype(int)
    counts = np.zeros_like(world.blocked, dtype=int)
    np.add.at(counts, (cells[:, 1], cells[:, 0]), 1)
    assert counts[world.blocked].sum() == 0
    expected = 4000 / world.free_area
    assert counts[~world.blocked].min() > 0.4 * expected
    assert counts[~world.blocked].max() < 1.8 * expected
    assert float(run.starts[:, 2].std()) > 1.5  # heading spread over the circle (uniform: 1.81)


def test_deterministic_under_a_seed(shipped_world: World) -> None:
    config = SimConfig(steps=20)
    a = simulate(shipped_world, 50, config, seed=3)
    b = simulate(shipped_world, 50, config, seed=3)
    c = simulate(shipped_world, 50, config, seed=4)
    for name in ("starts", "states", "motions", "measurements", "collided"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    assert not torch.equal(a.states, c.states)
    assert not torch.equal(a.measurements, c.measurements)


def test_fixed_start(shipped_worlds: dict[str, World]) -> None:
    world = shipped_worlds["world27"]
    pose = torch.tensor([0.5, 0.5, 0.3])
    run = simulate(world, 16, SimConfig(steps=10), seed=0, start=pose)
    assert torch.allclose(run.starts, pose.expand(16, 3))
    assert torch.allclose(run.states[:, 0, :2] - run.motions[:, 0, :2], pose[:2].expand(16, 2))
    # the same start, different noise: trajectories spread out
    assert float(run.states[:, -1, :2].std(0).sum()) > 0
    with pytest.raises(MepfrnnError, match="obstacle"):
        simulate(world, 4, SimConfig(steps=2), start=torch.tensor([4.5, 4.5, 0.0]))
    with pytest.raises(MepfrnnError, match="outside"):
        simulate(world, 4, SimConfig(steps=2), start=torch.tensor([-1.0, 4.5, 0.0]))
    with pytest.raises(MepfrnnError, match="shape"):
        simulate(world, 4, SimConfig(steps=2), start=torch.zeros(3, 3))


def test_trapped_object_stays_in_place() -> None:
    # a 1x1 free pocket: the object bounces off its walls all the time, and with few retries
    # some steps find no free heading (it then stays put); it must never leave the pocket
    world = world_from_json(
        '{"name": "pocket", "width": 3, "height": 3, "grid": ["###", "#.#", "###"],'
        ' "beacons": [[0, 0], [3, 0], [0, 3], [3, 3], [1.5, 1.5]]}'
    )
    run = simulate(world, 64, SimConfig(steps=40, max_retries=2), seed=0)
    assert free_numpy(world, run.states[..., :2].numpy()).all()
    still = run.motions[..., :2].norm(dim=-1) == 0
    assert bool(still.any())  # some steps found no free heading ...
    assert bool(run.collided[still].all())  # ... and only at collisions


def test_too_few_beacons_is_a_clear_error(shipped_worlds: dict[str, World]) -> None:
    with pytest.raises(MepfrnnError, match="beacons"):
        simulate(shipped_worlds["world10"], 4, SimConfig(num_beacons=50))


def test_sample_free_never_rounds_into_the_next_cell(
    shipped_worlds: dict[str, World], monkeypatch: pytest.MonkeyPatch
) -> None:
    tensors = shipped_worlds["world27"].tensors()
    largest_below_one = torch.tensor(1.0).nextafter(torch.tensor(0.0)).item()
    monkeypatch.setattr(torch, "rand", lambda *size, **kw: torch.full(size[0], largest_below_one))
    xy = tensors.sample_free(500)
    assert bool(tensors.is_free(xy).all())
    assert torch.equal(xy.floor().long(), xy.floor().long().clamp(0, 26))


def test_data_round_trip_and_cache(tmp_path: Path, shipped_worlds: dict[str, World]) -> None:
    world = shipped_worlds["world10"]
    config = SimConfig(steps=8)
    first = load_or_simulate(world, "val", 12, config, data_dir=tmp_path)
    path = split_path(tmp_path, world, "val", 12, config)
    assert path.is_file() and path.name != "val-12.npz"  # non-default config: own file
    assert split_path(tmp_path, world, "val", 12).name == "val-12.npz"
    loaded, cached_world, cached_config, seed = load_trajectories(path)
    assert cached_world.fingerprint() == world.fingerprint() and cached_config == config
    assert torch.equal(loaded.measurements, first.measurements)
    calls: list[int] = []
    again = load_or_simulate(
        world, "val", 12, config, data_dir=tmp_path, progress=lambda d, _: calls.append(d)
    )
    assert not calls and torch.equal(again.states, first.states)
    # a different world with the same name is not served from the cache
    other = World.model_validate({**world.model_dump(), "beacons": world.beacons[1:]})
    fresh = load_or_simulate(other, "val", 12, config, data_dir=tmp_path)
    assert not torch.equal(fresh.measurements, first.measurements)
    save_trajectories(tmp_path / "x.npz", first, world, config, seed=5)
    assert load_trajectories(tmp_path / "x.npz")[3] == 5


def test_a_split_prefix_is_the_start_of_the_papers_split(
    tmp_path: Path, shipped_worlds: dict[str, World]
) -> None:
    """Table 2's runs are the first 1 000 of Table 1's 10 000; a split simulated at 1 000 is not
    (the simulator draws a batch's noise at once), which is why load_split_prefix exists."""
    world, config = shipped_worlds["world10"], SimConfig(steps=6)
    full = load_or_simulate(world, "val", 1000, config, data_dir=tmp_path)
    first = load_split_prefix(world, "val", 40, config, data_dir=tmp_path)
    assert torch.equal(first.states, full.states[:40])
    assert torch.equal(first.measurements, full.measurements[:40])
    alone = load_or_simulate(world, "val", 40, config, data_dir=tmp_path)
    assert not torch.equal(alone.states, first.states)
    # Beyond the paper's size (or for an unknown split) it is the split as asked.
    larger = load_split_prefix(world, "val", 1200, config, data_dir=tmp_path)
    assert len(larger) == 1200
    with pytest.raises(MepfrnnError, match="unknown split"):
        load_split_prefix(world, "nosuch", 4, config, data_dir=tmp_path)


def test_corrupt_data_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.npz"
    path.write_bytes(b"not a zip file")
    with pytest.raises(MepfrnnError, match="corrupt"):
        load_trajectories(path)
    with pytest.raises(MepfrnnError, match="unknown split"):
        load_or_simulate(
            world_from_json(
                '{"name": "t", "width": 2, "height": 2, "beacons": [[0,0],[1,1],[2,2],[0,2],[2,0]]}'
            ),
            "training",
            4,
            data_dir=tmp_path,
        )


@pytest.mark.parametrize(
    ("damage", "expected"),
    [
        ("truncate", "'states' has shape (3, 8, 3), expected (5, 8, 3)"),
        ("nan", "'measurements' holds NaN"),
    ],
)
def test_damaged_data_cache_is_refused_on_load_and_regenerated(
    tmp_path: Path, shipped_worlds: dict[str, World], damage: str, expected: str
) -> None:
    """Arrays that disagree with each other or with the file's config, or hold NaN, fail in one
    line on load; the cache behind load_or_simulate is derived data and is simulated again."""
    world, config = shipped_worlds["world10"], SimConfig(steps=8)
    good = load_or_simulate(world, "val", 5, config, data_dir=tmp_path)
    path = split_path(tmp_path, world, "val", 5, config)
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files}
    if damage == "truncate":
        arrays["states"] = arrays["states"][:3]
    else:
        arrays["measurements"][1, 2, 0] = np.nan
    np.savez_compressed(path, **arrays)
    with pytest.raises(MepfrnnError, match=re.escape(expected)):
        load_trajectories(path)
    again = load_or_simulate(world, "val", 5, config, data_dir=tmp_path)
    assert torch.equal(again.measurements, good.measurements)
    assert load_trajectories(path)[0].states.shape == (5, 8, 3)
