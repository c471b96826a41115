"""Mode clustering of weighted particle clouds and the ambiguity figures."""

from __future__ import annotations

import math

import pytest
import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.modes import ambiguity, find_modes, thin


def _cloud(centre: tuple[float, float], k: int, std: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.randn(k, 2, generator=g) * std + torch.tensor(centre)
    heading = torch.randn(k, 1, generator=g) * 0.1 + 1.0
    return torch.cat([xy, heading], 1)


def _two_and_one() -> tuple[torch.Tensor, torch.Tensor]:
    """Batch of 2 clouds of 400 particles: [0] two clouds 6 apart holding 0.7 / 0.3 of the
    weight, [1] one cloud."""
    a = _cloud((2.0, 2.0), 200, 0.2, 0)
    b = _cloud((8.0, 2.0), 200, 0.2, 1)
    one = _cloud((5.0, 5.0), 400, 0.2, 2)
    particles = torch.stack([torch.cat([a, b]), one])
    weights = torch.ones(2, 400)
    weights[0, :200] = 0.7 / 200 * 3  # unnormalised on purpose
    weights[0, 200:] = 0.3 / 200 * 3
    return particles, weights


def test_two_separated_clouds_are_two_modes_with_their_masses() -> None:
    particles, weights = _two_and_one()
    modes = find_modes(particles, weights, radius=1.0)
    assert int(modes.num_modes[0]) == 2
    assert modes.mass[0, :2].tolist() == pytest.approx([0.7, 0.3], abs=1e-5)
    assert modes.mean[0, 0, :2].tolist() == pytest.approx([2.0, 2.0], abs=0.05)
    assert modes.mean[0, 1, :2].tolist() == pytest.approx([8.0, 2.0], abs=0.05)
    assert modes.mean[0, 0, 2].item() == pytest.approx(1.0, abs=0.02)
    assert modes.spread[0, 0].item() == pytest.approx(0.2 * math.sqrt(2), rel=0.15)
    assert modes.count[0, :2].tolist() == [200, 200]
    assert (modes.assignment[0, :200] == 0).all() and (modes.assignment[0, 200:] == 1).all()
    amb = ambiguity(particles, weights)
    assert amb is not None
    assert amb.outside_mass[0].item() == pytest.approx(0.3, abs=1e-5)
    entropy = -(0.7 * math.log(0.7) + 0.3 * math.log(0.3))
    assert amb.entropy[0].item() == pytest.approx(entropy, abs=1e-4)
    assert amb.effective_modes[0].item() == pytest.approx(math.exp(entropy), abs=1e-3)


def test_one_cloud_is_merged_into_one_mode() -> None:
    particles, weights = _two_and_one()
    modes = find_modes(particles, weights, radius=1.0)
    assert int(modes.num_modes[1]) == 1
    assert modes.mass[1, 0].item() == pytest.approx(1.0, abs=1e-6)
    assert (modes.assignment[1] == 0).all()
    assert modes.mass[1, 1:].sum().item() == 0.0 and modes.mean[1, 1:].isnan().all()
    amb = ambiguity(particles, weights)
    assert amb is not None
    assert amb.outside_mass[1].item() == pytest.approx(0.0, abs=1e-6)
    assert amb.entropy[1].item() == pytest.approx(0.0, abs=1e-6)
    info = modes.summary(1)
    assert len(info) == 1 and info[0].particles == 400
    assert (info[0].x, info[0].y) == pytest.approx((5.0, 5.0), abs=0.05)


def test_a_cloud_spread_over_the_world_is_ambiguous() -> None:
    g = torch.Generator().manual_seed(3)
    particles = torch.rand(1, 500, 3, generator=g) * torch.tensor([10.0, 10.0, 6.0])
    amb = ambiguity(particles, radius=1.0)
    assert amb is not None
    assert amb.outside_mass[0] > 0.8 and amb.effective_modes[0] > 8


def test_circular_mean_heading_across_pi_and_leading_dims() -> None:
    cloud = _cloud((3.0, 3.0), 100, 0.1, 4)
    cloud[:50, 2] = math.pi - 0.1
    cloud[50:, 2] = -math.pi + 0.1
    over_time = cloud.expand(2, 3, 100, 3)  # (B, T, K, 3)
    modes = find_modes(over_time)
    assert modes.mass.shape == (2, 3, 16) and modes.assignment.shape == (2, 3, 100)
    assert abs(abs(modes.mean[1, 2, 0, 2].item()) - math.pi) < 1e-3
    amb = ambiguity(over_time)
    assert amb is not None and amb.entropy.shape == (2, 3)


def test_max_modes_caps_the_modes_and_every_particle_is_assigned() -> None:
    xs = torch.arange(10, dtype=torch.float32) * 5  # ten clouds far apart
    particles = torch.stack([xs.repeat_interleave(20), torch.zeros(200), torch.zeros(200)], 1)
    modes = find_modes(particles[None], max_modes=4)
    assert int(modes.num_modes[0]) == 4
    assert modes.count[0].sum().item() == 200
    assert modes.mass[0].sum().item() == pytest.approx(1.0, abs=1e-5)


def test_bad_input_and_filters_without_particles() -> None:
    assert ambiguity(None) is None
    with pytest.raises(MepfrnnError):
        find_modes(torch.zeros(2, 5, 2))
    with pytest.raises(MepfrnnError):
        find_modes(torch.zeros(2, 5, 3), torch.ones(2, 4))
    with pytest.raises(MepfrnnError):
        find_modes(torch.zeros(2, 5, 3), -torch.ones(2, 5))
    with pytest.raises(MepfrnnError):
        find_modes(torch.zeros(2, 5, 3), radius=0.0)


def test_thinning_keeps_every_mode_mass_and_is_deterministic() -> None:
    # Three clouds, one with uneven weights inside it: thinning to 500 of 3 000 particles
    # keeps each mode's mass within 1/500 and the same modes, and does so the same every time.
    clouds = [_cloud(c, 1000, 0.2, s) for s, c in enumerate(((2.0, 2.0), (8.0, 2.0), (5.0, 8.0)))]
    particles = torch.cat(clouds)[None].repeat(2, 1, 1)  # leading dim kept
    weights = torch.cat([torch.full((1000,), 0.5), torch.linspace(0, 1, 1000), torch.ones(1000)])
    weights = weights[None].repeat(2, 1)
    thinned, equal = thin(particles, weights, 500)
    assert thinned.shape == (2, 500, 3) and equal.shape == (2, 500)
    assert torch.allclose(equal, torch.full((2, 500), 1 / 500))
    full, small = find_modes(particles, weights), find_modes(thinned, equal)
    stray = float(full.mass[0, 3:].sum())  # outlying particles of the full clouds
    assert stray < 0.01 and int(small.num_modes[0]) == 3
    tolerance = 1 / 500 + stray
    assert small.mass[0, :3].tolist() == pytest.approx(full.mass[0, :3].tolist(), abs=tolerance)
    again, _ = thin(particles, weights, 500)
    assert torch.equal(thinned, again)
    # A zero-weight particle is never picked; clouds at or under the size are left as they are.
    assert not bool((thinned[0] == particles[0, 1000]).all(-1).any())
    same, w = thin(particles[:, :400], weights[:, :400], 500)
    assert same.shape == (2, 400, 3) and torch.equal(w, weights[:, :400])
    with pytest.raises(MepfrnnError, match="at least 1"):
        thin(particles, weights, 0)
