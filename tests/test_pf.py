"""The particle filter: interface, accuracy, options, obstacles, and its building blocks (the
range tables, the exact k-nearest-beacon tables of the MKF, and the resamplers)."""

from __future__ import annotations

import math

import pytest
import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.filters.beacon_grid import DIRECT_MAX, BeaconGrid
from mepfrnn.filters.pf import ParticleFilter, PFConfig
from mepfrnn.filters.range_table import RangeTable
from mepfrnn.filters.resampling import ancestors
from mepfrnn.metrics import fse
from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, get_world

SIM = SimConfig()


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


def test_interface_in_every_world(shipped_world: World) -> None:
    """Shapes, normalised weights and no NaN after 100 steps, streaming and on sequences."""
    batch, k = 3, 64
    data = simulate(shipped_world, batch, SIM, seed=4)
    pf = build_filter(f"pf:{k}", shipped_world)
    assert isinstance(pf, ParticleFilter)
    assert (pf.num_particles, pf.num_parameters, pf.parameter_memory_mb) == (k, 0, 0.0)
    assert pf.name and len(pf.color) == 3
    pf.reset(batch, seed=1)
    assert pf.estimate().shape == (batch, 3)  # the prior's estimate, before any step
    for t in range(SIM.steps):
        pf.step(data.motions[:, t], data.measurements[:, t])
    estimate, particles, weights = pf.estimate(), pf.particles(), pf.weights()
    assert estimate.shape == (batch, 3) and particles.shape == (batch, k, 3)
    assert weights.shape == (batch, k)
    assert torch.allclose(weights.sum(-1), torch.ones(batch), atol=1e-5)
    assert bool((weights >= 0).all())
    for tensor in (estimate, particles, weights):
        assert bool(torch.isfinite(tensor).all())
    assert bool((estimate[:, 2].abs() <= math.pi + 1e-6).all())

    out = pf.run(data.motions, data.measurements, keep_particles=True, seed=1)
    assert out.estimates.shape == (batch, SIM.steps, 3)
    assert out.particles.shape == (batch, SIM.steps, k, 3)
    assert out.weights.shape == (batch, SIM.steps, k)
    assert torch.allclose(out.weights.sum(-1), torch.ones(batch, SIM.steps), atol=1e-5)
    assert torch.allclose(out.estimates[:, -1], estimate)  # same seed, same result


def test_labyrinth_global_localization_with_10000_particles() -> None:
    """The paper's asymmetric labyrinth: from an unknown start, PF with 10 000 particles ends
    within 1.0 of the truth on at least 80% of 50 trajectories."""
    world = get_world("labyrinth")
    data = simulate(world, 50, SIM, seed=7)
    pf = ParticleFilter(world, SIM, 10_000)
    estimates = pf.run(data.motions, data.measurements, seed=0).estimates
    final = fse(estimates, data.states)
    assert float((final < 1.0).float().mean()) >= 0.8, final


def test_tracking_from_a_known_start_stays_on_the_truth() -> None:
    world = get_world("world27")  # symmetric: hopeless without the start, easy with it
    data = simulate(world, 8, SIM, seed=2)
    pf = ParticleFilter(world, SIM, 200)
    out = pf.run(data.motions, data.measurements, seed=0, init_pose=data.starts)
    error = torch.linalg.vector_norm(out.estimates[..., :2] - data.states[..., :2], dim=-1)
    assert float(error.max()) < 0.3
    heading = torch.remainder(out.estimates[..., 2] - data.states[..., 2] + math.pi, 2 * math.pi)
    assert float((heading - math.pi).abs().max()) < 0.05  # the heading comes from the motion


def test_seed_makes_runs_reproducible() -> None:
    world = get_world("world10")
    data = simulate(world, 2, SimConfig(steps=20), seed=0)
    pf = ParticleFilter(world, SIM, 100)
    a = pf.run(data.motions, data.measurements, seed=5).estimates
    b = pf.run(data.motions, data.measurements, seed=5).estimates
    c = pf.run(data.motions, data.measurements, seed=6).estimates
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


@pytest.mark.parametrize(
    "config",
    [
        PFConfig(resampling="systematic"),
        PFConfig(ess_threshold=0.5),
        PFConfig(resampling="systematic", ess_threshold=0.3, jitter_heading=0.05),
        PFConfig(heading_from_motion=False, process_std_heading=0.02),
    ],
    ids=["systematic", "ess", "systematic-ess", "heading-noise"],
)
def test_resampling_options_localize(config: PFConfig) -> None:
    world = get_world("labyrinth")
    data = simulate(world, 10, SIM, seed=3)
    pf = ParticleFilter(world, SIM, 2000, config)
    out = pf.run(data.motions, data.measurements, seed=0, keep_particles=True)
    assert bool(torch.isfinite(out.estimates).all())
    assert torch.allclose(out.weights.sum(-1), torch.ones(10, SIM.steps), atol=1e-5)
    assert float((fse(out.estimates, data.states) < 1.0).float().mean()) >= 0.7


def test_ess_threshold_keeps_weights_until_they_degenerate() -> None:
    """With a tiny threshold the weights are not reset to uniform after every step."""
    world = get_world("world10")
    data = simulate(world, 1, SimConfig(steps=3), seed=0)
    pf = ParticleFilter(world, SIM, 500, PFConfig(ess_threshold=1e-6))
    pf.reset(1, seed=0)
    pf.step(data.motions[:, 0], data.measurements[:, 0])
    first = pf.weights()
    pf.step(data.motions[:, 1], data.measurements[:, 1])
    assert float(first.std()) > 0 and float(pf.weights().std()) > 0


def test_particles_in_obstacles_lose_their_weight() -> None:
    world = get_world("labyrinth")
    data = simulate(world, 4, SimConfig(steps=5), seed=1)
    pf = ParticleFilter(world, SIM, 3000, PFConfig(process_std_xy=0.3))  # pushes some into walls
    tensors = world.tensors()
    pf.reset(4, seed=0)
    for t in range(5):
        pf.step(data.motions[:, t], data.measurements[:, t])
        free = tensors.is_free(pf.particles()[..., :2])
        assert bool((~free).any())
        assert float(pf.weights()[~free].abs().max()) == 0.0
        assert float(pf.weights()[free].sum()) > 0


@pytest.mark.parametrize("mode", ["reinitialize", "ignore_obstacles"])
def test_all_particles_blocked_never_zeroes_the_weights(mode: str) -> None:
    """A start inside a wall puts every particle in the obstacle: the trajectory restarts
    from the uniform prior (or keeps its measurement weights), never all-zero or NaN."""
    world = get_world("labyrinth")
    data = simulate(world, 2, SimConfig(steps=3), seed=0)
    wall = torch.tensor([[10.5, 12.5, 0.0], [10.5, 12.5, 0.0]])  # cell (10, 12) is blocked
    assert not bool(world.tensors().is_free(wall[:, :2]).any())
    pf = ParticleFilter(world, SIM, 300, PFConfig(degenerate=mode, init_std_xy=0.01))
    pf.reset(2, seed=0, init_pose=wall)
    pf.step(data.motions[:, 0], data.measurements[:, 0])
    weights = pf.weights()
    assert bool(torch.isfinite(weights).all())
    assert torch.allclose(weights.sum(-1), torch.ones(2), atol=1e-5)
    assert bool(torch.isfinite(pf.estimate()).all())
    if mode == "reinitialize":
        assert bool(world.tensors().is_free(pf.particles()[..., :2]).all())
        assert torch.allclose(weights, torch.full_like(weights, 1 / 300))


def test_specs_and_errors() -> None:
    world = get_world("world10")
    assert build_filter("pf", world).num_particles == 200
    assert build_filter("pf:7", world).num_particles == 7
    for bad in ("pf:-3", "pf:0", "pf:abc", "foo-no-such-filter"):
        with pytest.raises(MepfrnnError):
            build_filter(bad, world)
    few = World(name="few", width=4, height=4, beacons=[(1.0, 1.0), (3.0, 3.0)])
    with pytest.raises(MepfrnnError, match="beacons"):
        ParticleFilter(few, SIM, 10)
    with pytest.raises(MepfrnnError):
        ParticleFilter(world, SIM, 10).reset(0)


# --- building blocks --------------------------------------------------------------------------


@pytest.mark.parametrize("count", [DIRECT_MAX // 2, 20_000])
def test_beacon_grid_is_exact(shipped_world: World, count: int) -> None:
    """Sorted k-nearest distances (and which beacons) equal a brute-force top-k everywhere in
    the world, on both the small (direct) and the large (candidate table) path, including
    points on cell edges and corners where beacons tie."""
    tensors = shipped_world.tensors()
    grid = BeaconGrid(tensors, SIM.num_beacons)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(count, generator=g) * shipped_world.width
    y = torch.rand(count, generator=g) * shipped_world.height
    x[: count // 4] = torch.round(x[: count // 4] * 4) / 4  # on fine-cell edges
    y[: count // 8] = torch.round(y[: count // 8] * 2) / 2
    x, y = x.clamp(max=shipped_world.width - 1e-3), y.clamp(max=shipped_world.height - 1e-3)
    x, y = x.view(2, -1), y.view(2, -1)
    truth = tensors.beacon_distances(torch.stack([x, y], -1), SIM.num_beacons)
    cell = grid.cell_index(x, y)
    dist = torch.stack(grid.nearest(x, y, cell)[0], -1)
    assert torch.allclose(dist, truth, atol=1e-5)
    rows, bx, by = grid.nearest(x, y, grid.cell_index(x, y), with_beacons=True)
    assert torch.allclose(torch.stack(rows, -1), truth, atol=1e-4)
    assert torch.allclose(torch.hypot(x - bx, y - by), torch.stack(rows), atol=1e-4)
    free = grid.free_cell[grid.cell_index(x, y)]
    assert torch.equal(free, tensors.is_free(torch.stack([x, y], -1)))


def test_range_table_is_within_its_error_bound(shipped_world: World) -> None:
    """Tabulated sorted distances equal brute force at cell centres and differ from it by at
    most half a cell diagonal anywhere in the world (cell edges included); the obstacle mask
    agrees with the world's."""
    tensors = shipped_world.tensors()
    table = RangeTable(tensors, SIM.num_beacons)
    assert table.max_error < 0.05
    g = torch.Generator().manual_seed(0)
    count = 20_000
    x = torch.rand(count, generator=g) * shipped_world.width
    y = torch.rand(count, generator=g) * shipped_world.height
    x[: count // 4] = torch.round(x[: count // 4] * table.n) / table.n  # on cell edges
    x, y = x.clamp(max=shipped_world.width - 1e-3), y.clamp(max=shipped_world.height - 1e-3)
    truth = tensors.beacon_distances(torch.stack([x, y], -1), SIM.num_beacons)
    error = (table.lookup(x, y).T - truth).abs()
    assert float(error.max()) <= table.max_error + 1e-5
    assert float(error.max()) > table.max_error / 4  # it is a table, not the exact distances
    centre_x = (torch.floor(x * table.n) + 0.5) / table.n
    centre_y = (torch.floor(y * table.n) + 0.5) / table.n
    at_centre = tensors.beacon_distances(torch.stack([centre_x, centre_y], -1), SIM.num_beacons)
    assert torch.allclose(table.lookup(x, y).T, at_centre, atol=1e-5)
    free = table.free_cell[table.cell_index(x, y)]
    assert torch.equal(free, tensors.is_free(torch.stack([x, y], -1)))


def _crowded_world(seed: int) -> World:
    """A 30 x 20 world with 300 random beacons, an obstacle block, and ties on a lattice."""
    g = torch.Generator().manual_seed(seed)
    points = (torch.rand(280, 2, generator=g) * torch.tensor([30.0, 20.0])).tolist()
    lattice = [(float(x), float(y)) for x in range(5, 25, 5) for y in range(4, 20, 4)]
    beacons = [(float(x), float(y)) for x, y in points] + lattice
    rects = [{"x": 10, "y": 5, "w": 4, "h": 6}]
    return World(name=f"crowded{seed}", width=30, height=20, rects=rects, beacons=beacons)


def test_tiled_candidate_search_is_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    """Past DIRECT_PAIRS cell x beacon pairs the candidates are searched tile first, then cell
    by cell: the range table (at every cell centre) and the MKF's beacon grid (anywhere) still
    equal a brute-force top-k over all beacons."""
    from mepfrnn.filters import beacon_grid

    world = _crowded_world(3)
    tensors = world.tensors()
    table = RangeTable(tensors, SIM.num_beacons)
    assert table.num_cells * len(world.beacons) > beacon_grid.DIRECT_PAIRS  # the tiled path
    x, y = table.cell_centres()
    inside = (x > 0) & (x < world.width) & (y > 0) & (y < world.height)
    truth = tensors.beacon_distances(
        torch.stack([x[inside], y[inside]], -1).float(), SIM.num_beacons
    )
    assert torch.allclose(table.distances[:, inside].T, truth, atol=1e-5)

    monkeypatch.setattr(beacon_grid, "DIRECT_PAIRS", 1 << 12)  # force tiles on the MKF grid
    grid = BeaconGrid(_crowded_world(4).tensors(), SIM.num_beacons)
    tensors = _crowded_world(4).tensors()
    g = torch.Generator().manual_seed(5)
    px = (torch.rand(2, 5000, generator=g) * 30).clamp(max=30 - 1e-3)
    py = (torch.rand(2, 5000, generator=g) * 20).clamp(max=20 - 1e-3)
    px[:, :500] = torch.round(px[:, :500])  # on cell edges, where lattice beacons tie
    expected = tensors.beacon_distances(torch.stack([px, py], -1), SIM.num_beacons)
    got = torch.stack(grid.nearest(px, py, grid.cell_index(px, py))[0], -1)
    assert torch.allclose(got, expected, atol=1e-5)


def test_range_table_squared_error_matches_a_hand_computation() -> None:
    world = get_world("labyrinth")
    table = RangeTable(world.tensors(), SIM.num_beacons)
    g = torch.Generator().manual_seed(1)
    x, y = torch.rand(3, 400, generator=g) * 30, torch.rand(3, 400, generator=g) * 12
    measurement = torch.sort(torch.rand(3, SIM.num_beacons, generator=g) * 4, -1).values
    cell = table.cell_index(x, y)
    got = table.squared_error(cell, measurement, out=torch.empty(3, 400))
    expected = (table.lookup(x, y) - measurement.T[:, :, None]).square().sum(0)
    assert torch.allclose(got, expected, rtol=1e-5)


def test_fine_grid_outside_the_world_is_blocked_and_finite() -> None:
    world = get_world("world10")
    table = RangeTable(world.tensors(), SIM.num_beacons)
    x = torch.tensor([[-5.0, -0.01, 10.0, 12.0, 3.0, 1e6]] * 200)
    y = torch.tensor([[5.0, 5.0, 5.0, 5.0, -0.5, 1e6]] * 200)
    assert not bool(table.free_cell[table.cell_index(x, y)].any())
    assert bool(torch.isfinite(table.lookup(x, y)).all())


def test_beacon_grid_outside_the_world_is_blocked_and_finite() -> None:
    world = get_world("world10")
    grid = BeaconGrid(world.tensors(), SIM.num_beacons)
    x = torch.tensor([[-5.0, -0.01, 10.0, 12.0, 3.0, 1e6]] * 200)
    y = torch.tensor([[5.0, 5.0, 5.0, 5.0, -0.5, 1e6]] * 200)
    cell = grid.cell_index(x, y)
    assert not bool(grid.free_cell[cell].any())
    assert bool(torch.isfinite(torch.stack(grid.nearest(x, y, cell)[0])).all())


def _skewed_weights(batch: int, k: int, g: torch.Generator) -> torch.Tensor:
    weights = torch.rand(batch, k, generator=g) ** 4  # far from uniform
    weights[1, : k // 2] = 0.0  # never drawn
    weights[2] = 0.0
    weights[2, 7] = 1.0  # always drawn
    return weights / weights.sum(-1, keepdim=True)


@pytest.mark.parametrize("shape", [(3, 100), (4, 3000)])  # torch.multinomial and bucket paths
def test_multinomial_resampling_passes_a_chi_square_test(shape: tuple[int, int]) -> None:
    """Pooled copy counts against the exact multinomial expectation: Pearson's statistic is
    chi-square with (cells - 1) degrees of freedom, so it stays within 6 standard deviations of
    its mean; a resampler that ignored the weights would be off by orders of magnitude."""
    batch, k = shape
    g = torch.Generator().manual_seed(0)
    weights = _skewed_weights(batch, k, g)
    counts = torch.zeros(batch * k, dtype=torch.float64)
    draws = 200
    for _ in range(draws):
        picked = ancestors(weights, "multinomial", g)
        assert picked.shape == (batch * k,)
        assert torch.equal(picked // k, torch.arange(batch).repeat_interleave(k))  # own row
        counts.index_add_(0, picked, torch.ones(batch * k, dtype=torch.float64))
    counts = counts.view(batch, k)
    assert float(counts[1, : k // 2].sum()) == 0 and float(counts[2, 7]) == draws * k
    for row in (r for r in range(batch) if r != 2):  # row 2 has one certain particle
        expected = weights[row].double() * draws * k
        big = expected >= 5  # Pearson's approximation needs >= 5 expected per cell: the
        observed = torch.cat([counts[row][big], counts[row][~big].sum().view(1)])  # rest pooled
        expected = torch.cat([expected[big], expected[~big].sum().view(1)])
        statistic = float(((observed - expected) ** 2 / expected).sum())
        df = len(expected) - 1
        assert abs(statistic - df) < 6 * math.sqrt(2 * df), (row, statistic, df)
    uniform = torch.full((batch, k), 1 / k)  # the weights matter: a uniform resampler fails
    wrong = ((counts[0] - uniform[0] * draws * k) ** 2 / (uniform[0] * draws * k)).sum()
    assert float(wrong) > 10 * k


@pytest.mark.parametrize("shape", [(3, 100), (4, 3000)])
def test_systematic_resampling_copies_floor_or_ceil_of_k_w(shape: tuple[int, int]) -> None:
    """Systematic resampling's defining property: particle j gets floor(K w_j) or
    ceil(K w_j) copies, in every draw."""
    batch, k = shape
    g = torch.Generator().manual_seed(1)
    weights = _skewed_weights(batch, k, g)
    for _ in range(20):
        copies = ancestors(weights, "systematic", g).bincount(minlength=batch * k).view(batch, k)
        share = weights.double() * k
        assert bool(((copies >= share.floor() - 1e-6) & (copies <= share.ceil() + 1e-6)).all())
        assert bool((copies.sum(-1) == k).all())


def test_multinomial_counts_have_multinomial_variance() -> None:
    """Multinomial draws are independent: with uniform weights the copies of a particle are
    Binomial(K, 1/K) (variance ~1); systematic copies are exactly 1 each."""
    g = torch.Generator().manual_seed(0)
    weights = torch.full((1, 5000), 1 / 5000)
    copies = ancestors(weights, "multinomial", g).bincount(minlength=5000).float()
    assert 0.9 < float(copies.var()) < 1.1
    copies = ancestors(weights, "systematic", g).bincount(minlength=5000)
    assert bool((copies == 1).all())
