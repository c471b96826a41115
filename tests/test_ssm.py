"""The one state-space model: the simulator draws from it, the filters weight with it."""

from __future__ import annotations

import math

import pytest
import torch

from mepfrnn.filters.pf import ParticleFilter, PFConfig, likelihood_sigma
from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.ssm import LocalizationModel, RangeLikelihood, SimConfig
from mepfrnn.world import get_world


def test_simulated_measurements_are_the_models_ranges_plus_its_noise() -> None:
    world, sim = get_world("world10"), SimConfig(steps=20)
    data = simulate(world, 200, sim, seed=0)
    model = LocalizationModel(world.tensors(), sim)
    noise = data.measurements - model.ranges(data.states[..., :2])
    assert float(noise.abs().max()) <= sim.measurement_noise + 1e-5
    assert float(noise.std()) == pytest.approx(model.range_noise_std, rel=0.02)
    assert model.range_noise_std == pytest.approx(0.1 / math.sqrt(3))
    # every move is the model's transition: steps bounded by its speed range
    low, high = sim.speed_bounds()
    step = data.motions[..., :2].norm(dim=-1)[~data.collided]
    assert float(step.min()) >= low - 1e-5 and float(step.max()) <= high + 1e-5


def test_range_likelihood_and_the_filters_explicit_choice() -> None:
    likelihood = RangeLikelihood(0.5)
    squared = torch.tensor([0.0, 1.0, 4.0])
    assert likelihood.log_weight_(squared.clone()).tolist() == pytest.approx([0.0, -2.0, -8.0])
    world = get_world("world10")
    pf = build_filter("pf:100", world)
    assert pf.likelihood == RangeLikelihood(0.3)  # not the true one
    # By particle count: 0.3 up to 1 000, halving per tenfold more, 0.15 from 10 000 on.
    sigmas = [likelihood_sigma(k) for k in (10, 200, 1000, 3162, 10_000, 100_000)]
    assert sigmas == pytest.approx([0.3, 0.3, 0.3, 0.3 * 0.5**0.5, 0.15, 0.15], rel=1e-3)
    assert build_filter("pf:10000", world).likelihood == RangeLikelihood(0.15)
    assert ParticleFilter(world, SimConfig(), 10_000, PFConfig(measurement_std=0.4)).likelihood == (
        RangeLikelihood(0.4)
    )  # an explicit sigma wins
    true = LocalizationModel(world.tensors(), SimConfig()).true_likelihood()
    assert true.sigma < pf.likelihood.sigma
    assert build_filter("mkf:10", world).likelihood.variance == pytest.approx(0.3**2)
