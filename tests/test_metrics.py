"""Metrics and losses against values worked out by hand, including the heading wrap."""

from __future__ import annotations

import math

import pytest
import torch

from mepfrnn.geometry import circular_mean, wrap_angle
from mepfrnn.metrics import DEFAULT_BETA, fse, loss_l, mse_c, wmse, wmse_wrapped

PI = math.pi


def example() -> tuple[torch.Tensor, torch.Tensor]:
    """Two trajectories of two steps (B=2, T=2, pose x, y, heading).

    Trajectory 0: step 0 is 1 off in y with equal headings; step 1 is a 3-4-5 triangle off
    in xy with headings pi - 0.1 and -pi + 0.1, only 0.2 apart across the wrap.
    Trajectory 1: exact everywhere.
    """
    estimates = torch.tensor(
        [
            [[1.0, 1.0, 0.5], [0.0, 0.0, PI - 0.1]],
            [[2.0, 2.0, 1.0], [3.0, 3.0, -1.0]],
        ],
        dtype=torch.float64,
    )
    truth = torch.tensor(
        [
            [[1.0, 2.0, 0.5], [3.0, 4.0, -PI + 0.1]],
            [[2.0, 2.0, 1.0], [3.0, 3.0, -1.0]],
        ],
        dtype=torch.float64,
    )
    return estimates, truth


def test_mse_c_per_trajectory() -> None:
    estimates, truth = example()
    # trajectory 0: (1 + 25) / 2 = 13; trajectory 1: 0
    assert mse_c(estimates, truth).tolist() == pytest.approx([13.0, 0.0])


def test_fse_is_the_final_step_distance() -> None:
    estimates, truth = example()
    assert fse(estimates, truth).tolist() == pytest.approx([5.0, 0.0])


def test_wmse_wrapped_wraps_the_heading_difference() -> None:
    estimates, truth = example()
    # squared xy per step: 1, 25, 0, 0; wrapped heading diff at (0, 1) is -0.2 -> 0.04
    expected = (1 + 25 + DEFAULT_BETA * 0.04) / 4
    assert wmse_wrapped(estimates, truth).item() == pytest.approx(expected)
    assert wmse_wrapped(estimates, truth, beta=1.0).item() == pytest.approx((26 + 0.04) / 4)
    assert wmse_wrapped(estimates, truth, beta=0.0).item() == pytest.approx(26 / 4)


def test_paper_wmse_does_not_wrap() -> None:
    estimates, truth = example()
    # the same pair seen by the paper's wMSE: (2 pi - 0.2)^2, the seam loss L avoids
    seam = (2 * PI - 0.2) ** 2
    assert wmse(estimates, truth, beta=1.0).item() == pytest.approx((26 + seam) / 4)
    assert wmse(estimates, truth, beta=0.0).item() == pytest.approx(26 / 4)


def test_loss_l_uses_sin_and_cos() -> None:
    estimates, truth = example()
    a, b = PI - 0.1, -PI + 0.1
    heading = (math.sin(a) - math.sin(b)) ** 2 + (math.cos(a) - math.cos(b)) ** 2
    assert heading == pytest.approx(4 * math.sin(0.1) ** 2)  # = 2 - 2 cos(0.2)
    assert loss_l(estimates, truth).item() == pytest.approx((26 + DEFAULT_BETA * heading) / 4)
    assert loss_l(estimates, truth, beta=2.0).item() == pytest.approx((26 + 2 * heading) / 4)


def test_heading_terms_agree_for_small_errors() -> None:
    # for a small wrapped error d: 2 - 2 cos d ~ d^2, so L ~ wMSE
    estimates = torch.tensor([[[0.0, 0.0, PI - 0.005]]], dtype=torch.float64)
    truth = torch.tensor([[[0.0, 0.0, -PI + 0.005]]], dtype=torch.float64)
    assert loss_l(estimates, truth, beta=1.0).item() == pytest.approx(1e-4, rel=1e-4)
    assert wmse_wrapped(estimates, truth, beta=1.0).item() == pytest.approx(1e-4, rel=1e-6)


@pytest.mark.parametrize("metric", [mse_c, fse, wmse, wmse_wrapped, loss_l])
def test_metrics_are_differentiable(metric) -> None:
    torch.manual_seed(0)
    estimates = torch.randn(3, 4, 3, dtype=torch.float64, requires_grad=True)
    truth = torch.randn(3, 4, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda e: metric(e, truth), (estimates,))


def test_fse_gradient_is_finite_at_zero_error() -> None:
    estimates, truth = example()
    estimates.requires_grad_(True)
    fse(estimates, truth).sum().backward()
    assert bool(torch.isfinite(estimates.grad).all())


def test_wrap_angle_range_and_circular_mean() -> None:
    angles = torch.tensor([-3 * PI, -PI, 0.0, PI, 3 * PI + 0.5, 7.0], dtype=torch.float64)
    wrapped = wrap_angle(angles)
    assert wrapped.tolist() == pytest.approx([PI, PI, 0.0, PI, -PI + 0.5, 7.0 - 2 * PI])
    assert bool((wrapped > -PI).all() and (wrapped <= PI).all())
    # the mean of pi - 0.1 and -pi + 0.1 is pi, not 0
    mean = circular_mean(torch.tensor([PI - 0.1, -PI + 0.1]), torch.tensor([1.0, 1.0]))
    assert abs(abs(mean.item()) - PI) < 1e-6
