"""The multiparticle Kalman filter: interface, equality with a plain EKF, covariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mepfrnn.filters.mkf import MKFConfig, MultiparticleKalmanFilter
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
    batch, k = 3, 20
    data = simulate(shipped_world, batch, SIM, seed=4)
    mkf = build_filter(f"mkf:{k}", shipped_world)
    assert isinstance(mkf, MultiparticleKalmanFilter)
    assert (mkf.num_particles, mkf.num_parameters) == (k, 0)
    mkf.reset(batch, seed=1)
    for t in range(SIM.steps):
        mkf.step(data.motions[:, t], data.measurements[:, t])
    estimate, particles, weights = mkf.estimate(), mkf.particles(), mkf.weights()
    assert estimate.shape == (batch, 3) and particles.shape == (batch, k, 3)
    assert weights.shape == (batch, k)
    assert torch.allclose(weights.sum(-1), torch.ones(batch), atol=1e-5)
    for tensor in (estimate, particles, weights, mkf.covariances()):
        assert bool(torch.isfinite(tensor).all())
    out = mkf.run(data.motions, data.measurements, keep_particles=True, seed=1)
    assert out.estimates.shape == (batch, SIM.steps, 3)
    assert out.particles.shape == (batch, SIM.steps, k, 3)
    assert torch.allclose(out.weights.sum(-1), torch.ones(batch, SIM.steps), atol=1e-5)
    assert build_filter("mkf", shipped_world).num_particles == 50


def test_covariances_stay_symmetric_positive_definite() -> None:
    world = get_world("world18")
    data = simulate(world, 4, SIM, seed=0)
    mkf = MultiparticleKalmanFilter(world, SIM, 30)
    mkf.run(data.motions, data.measurements, seed=0)
    cov = mkf.covariances().double()
    assert cov.shape == (4, 30, 3, 3)
    assert torch.equal(cov, cov.transpose(-1, -2))
    assert float(torch.linalg.eigvalsh(cov).min()) > 0


def plain_ekf(
    beacons: np.ndarray,
    start: np.ndarray,
    motions: np.ndarray,
    ranges: np.ndarray,
    k: int,
    c: MKFConfig,
) -> np.ndarray:
    """A textbook EKF on pose (x, y, heading), in float64, written out step by step: predict
    with the displacement, then one update with the k sorted ranges and (after a non-zero step)
    the step's direction as a heading measurement."""
    x = start.astype(np.float64).copy()
    P = np.diag([c.init_std_xy**2, c.init_std_xy**2, c.init_std_heading**2])
    Q = np.diag([c.process_std_xy**2, c.process_std_xy**2, c.process_std_heading**2])
    poses = []
    for u, y in zip(motions, ranges, strict=True):
        x = x + u
        P = P + Q
        d = np.sqrt(((beacons - x[:2]) ** 2).sum(1))
        near = np.argsort(d)[:k]
        h = d[near]
        H = np.zeros((k, 3))
        H[:, 0] = (x[0] - beacons[near, 0]) / h
        H[:, 1] = (x[1] - beacons[near, 1]) / h
        innovation = y - h
        R = np.eye(k) * c.measurement_std**2
        if np.abs(u[:2]).max() > 1e-6:
            H = np.vstack([H, [0.0, 0.0, 1.0]])
            turn = math.atan2(u[1], u[0]) - x[2]
            innovation = np.append(innovation, math.atan2(math.sin(turn), math.cos(turn)))
            R = np.diag(np.append(np.diag(R), c.heading_std**2))
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ innovation
        x[2] = math.atan2(math.sin(x[2]), math.cos(x[2]))
        P = (np.eye(3) - K @ H) @ P
        poses.append(x)
    return np.array(poses)


def test_one_particle_from_the_true_start_is_an_ekf() -> None:
    world = get_world("world10")
    data = simulate(world, 3, SIM, seed=1)
    config = MKFConfig(jitter_xy=0.0, jitter_heading=0.0, degenerate="ignore_obstacles")
    mkf = MultiparticleKalmanFilter(world, SIM, 1, config)
    out = mkf.run(data.motions, data.measurements, init_pose=data.starts, seed=0)
    beacons = world.beacon_array.astype(np.float64)
    for b in range(3):
        reference = plain_ekf(
            beacons,
            data.starts[b].numpy(),
            data.motions[b].double().numpy(),
            data.measurements[b].double().numpy(),
            SIM.num_beacons,
            config,
        )
        got = out.estimates[b].double().numpy()
        assert np.abs(got[:, :2] - reference[:, :2]).max() < 1e-4
        turn = got[:, 2] - reference[:, 2]
        assert np.abs(np.arctan2(np.sin(turn), np.cos(turn))).max() < 1e-4
        # and the EKF itself tracks the truth
        assert np.abs(reference[:, :2] - data.states[b, :, :2].numpy()).max() < 0.2


def test_global_localization_in_world10() -> None:
    """Unknown start, 50 EKFs: most of 40 trajectories end within 1.0 of the truth."""
    world = get_world("world10")
    data = simulate(world, 40, SIM, seed=9)
    out = MultiparticleKalmanFilter(world, SIM, 50).run(data.motions, data.measurements, seed=0)
    assert float((fse(out.estimates, data.states) < 1.0).float().mean()) >= 0.7


@pytest.mark.parametrize(
    "config",
    [MKFConfig(resampling="systematic"), MKFConfig(ess_threshold=0.5)],
    ids=["systematic", "ess"],
)
def test_resampling_options(config: MKFConfig) -> None:
    world = get_world("labyrinth")
    data = simulate(world, 6, SIM, seed=2)
    out = MultiparticleKalmanFilter(world, SIM, 40, config).run(
        data.motions, data.measurements, seed=0, keep_particles=True
    )
    assert bool(torch.isfinite(out.estimates).all())
    assert torch.allclose(out.weights.sum(-1), torch.ones(6, SIM.steps), atol=1e-5)


def test_blocked_start_relocalizes() -> None:
    world = get_world("labyrinth")
    data = simulate(world, 2, SimConfig(steps=2), seed=0)
    wall = torch.tensor([[10.5, 12.5, 0.0]] * 2)
    mkf = MultiparticleKalmanFilter(world, SIM, 25)
    mkf.reset(2, seed=0, init_pose=wall)
    mkf.step(data.motions[:, 0], data.measurements[:, 0])
    assert bool(world.tensors().is_free(mkf.particles()[..., :2]).all())
    assert torch.allclose(mkf.weights().sum(-1), torch.ones(2), atol=1e-5)
