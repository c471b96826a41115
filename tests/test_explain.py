"""mepfrnn.explain: the computations behind the lab's teaching views."""

from __future__ import annotations

import numpy as np
import torch

from mepfrnn.explain import ess, likelihood_map, measured_beacons, weight_histogram
from mepfrnn.simulate import simulate
from mepfrnn.ssm import RangeLikelihood, SimConfig
from mepfrnn.world import get_world


def test_measured_beacons_are_the_ones_the_simulator_measured() -> None:
    world = get_world("world27")
    sims = simulate(world, 1, SimConfig(steps=20), seed=4)
    for t in range(20):
        xy = sims.states[0, t, :2].numpy()
        index, distance = measured_beacons(world, xy, 5)
        beacons = world.beacon_array[index]
        np.testing.assert_allclose(np.linalg.norm(beacons - xy, axis=1), distance, atol=1e-4)
        # The i-th measured range is the i-th nearest beacon's distance plus U[-0.1, 0.1].
        noise = sims.measurements[0, t].numpy() - distance
        assert np.all(np.abs(noise) <= 0.1 + 1e-5)
        others = np.delete(np.arange(len(world.beacons)), index)
        far = np.linalg.norm(world.beacon_array[others] - xy, axis=1)
        assert far.min() >= distance.max() - 1e-5


def test_ess_and_the_weight_histogram() -> None:
    assert abs(ess(np.full(50, 0.02)) - 50.0) < 1e-9
    assert abs(ess(np.array([1.0, 0.0, 0.0])) - 1.0) < 1e-12
    assert abs(ess(np.array([0.5, 0.5, 0.0, 0.0])) - 2.0) < 1e-12
    counts, labels = weight_histogram(np.full(10, 1.0))
    assert counts.sum() == 10 and counts[labels.index("0.9-1.1")] == 10
    counts, labels = weight_histogram(np.array([97.0, 1.0, 1.0, 1.0] + [0.0] * 96))
    assert counts[labels.index(">20")] == 1 and counts[labels.index("<0.01")] == 96


def test_the_likelihood_map_is_bright_at_the_truth_and_dark_in_walls() -> None:
    world = get_world("labyrinth")  # no symmetry: one bright spot
    sims = simulate(world, 1, SimConfig(steps=5), seed=1)
    truth = sims.states[0, -1, :2].numpy()
    values = likelihood_map(world, sims.measurements[0, -1].numpy(), RangeLikelihood(0.3), 4)
    assert values.shape == (world.height * 4, world.width * 4) and values.max() == 1.0
    row, col = np.unravel_index(np.argmax(values), values.shape)
    assert np.linalg.norm((np.array([col, row]) + 0.5) / 4 - truth) < 0.5
    iy, ix = np.nonzero(world.blocked)
    assert np.all(values[iy * 4 + 1, ix * 4 + 1] == 0.0)
    assert torch.isfinite(torch.as_tensor(values)).all()


def test_a_particle_filter_reports_its_ancestors_and_takes_a_resampling_choice() -> None:
    from mepfrnn.errors import MepfrnnError
    from mepfrnn.filters.pf import ParticleFilter

    world = get_world("world10")
    sims = simulate(world, 1, SimConfig(steps=6), seed=3)
    pf = ParticleFilter(world, SimConfig(steps=6), 300)
    pf.reset(1, seed=0)
    pf.step(sims.motions[:, 0], sims.measurements[:, 0])
    assert pf.last_ancestors is None  # the first step has nothing to resample
    before = pf.particles()[0].clone()
    pf.step(sims.motions[:, 1], sims.measurements[:, 1])
    ancestors = pf.last_ancestors
    assert ancestors is not None and ancestors.shape == (300,)
    # After resampling each particle is a copy of its ancestor, then moved by the motion
    # plus a little noise (process 0.02 and jitter 0.01 per axis).
    moved = before[ancestors, :2] + sims.motions[0, 1, :2]
    assert (pf.particles()[0, :, :2] - moved).abs().max() < 0.25
    pf.set_resampling("systematic", 0.01)  # resample only when ESS < 1% of K: almost never
    assert pf.config.resampling == "systematic" and pf.config.ess_threshold == 0.01
    for t in (2, 3, 4):
        spread = ess(pf.weights()[0].numpy())
        pf.step(sims.motions[:, t], sims.measurements[:, t])
        assert (pf.last_ancestors is None) == (spread >= 0.01 * 300), (t, spread)
    try:
        pf.set_resampling("stratified-ish", None)
    except MepfrnnError as error:
        assert "resampling" in str(error)
    else:
        raise AssertionError("an unknown scheme was accepted")


def test_kidnap_poses_and_commanded_steps() -> None:
    from mepfrnn.explain import commanded_step, kidnap_pose

    world = get_world("world10")
    tensors = world.tensors()
    here = np.array([1.5, 1.5])
    for seed in range(20):
        pose = kidnap_pose(world, seed, here)
        assert bool(tensors.is_free(torch.as_tensor(pose[None, :2], dtype=torch.float32))[0])
        assert np.linalg.norm(pose[:2] - here) >= 3.0 and -np.pi <= pose[2] <= np.pi
    np.testing.assert_array_equal(kidnap_pose(world, 4, here), kidnap_pose(world, 4, here))
    sim = SimConfig()
    pose, motion, measurement = commanded_step(world, sim, np.array([0.5, 0.5, 0.0]), 0.5, 1)
    np.testing.assert_allclose(
        pose[:2], [0.5 + 0.2 * np.cos(0.5), 0.5 + 0.2 * np.sin(0.5)], atol=1e-6
    )
    np.testing.assert_allclose(motion, [pose[0] - 0.5, pose[1] - 0.5, 0.5], atol=1e-6)
    _, distances = measured_beacons(world, pose[:2], 5)
    assert np.all(np.abs(measurement - distances) <= 0.1 + 1e-5)
    # Into the border: it stays put, and only turns.
    pose, motion, _ = commanded_step(world, sim, np.array([0.1, 0.5, np.pi]), 0.0, 1)
    np.testing.assert_allclose(pose[:2], [0.1, 0.5], atol=1e-6)
    assert np.abs(motion[:2]).max() < 1e-6
