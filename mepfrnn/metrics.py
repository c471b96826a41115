"""Metrics and losses of the paper, in torch, differentiable, batch-first (B, T, 3) poses.

* ``mse_c``: per trajectory, the mean over steps of the squared xy error (the paper's MSE_c).
* ``fse``: per trajectory, the Euclidean xy error at the final step (final-step error, in world
  units).
* ``wmse``: xy MSE + beta * squared heading difference, NOT wrapped: the paper's wMSE, the
  baselines' training loss. Its seam at +-pi (a tiny angular error can cost (2 pi)^2) is the
  paper's argument for mePFRNN's loss L.
* ``wmse_wrapped``: the same with the difference wrapped to (-pi, pi] (an option, not the paper).
* ``loss_l``: xy MSE + beta * [(sin a - sin a*)^2 + (cos a - cos a*)^2], mePFRNN's loss L.
"""

from __future__ import annotations

import torch

from mepfrnn.geometry import wrap_angle

DEFAULT_BETA = 0.1


def squared_xy_error(estimates: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Squared xy distance per step, (B, T)."""
    return ((estimates[..., :2] - truth[..., :2]) ** 2).sum(-1)


def mse_c(estimates: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """MSE_c per trajectory, (B,)."""
    return squared_xy_error(estimates, truth).mean(-1)


def fse(estimates: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Final-step xy error per trajectory, (B,): the Euclidean distance at the last step.

    ``vector_norm`` rather than ``sqrt`` of the square: its gradient at a zero error is 0, not NaN.
    """
    return torch.linalg.vector_norm(estimates[:, -1, :2] - truth[:, -1, :2], dim=-1)


def wmse(estimates: torch.Tensor, truth: torch.Tensor, beta: float = DEFAULT_BETA) -> torch.Tensor:
    """The paper's weighted MSE (scalar): xy MSE plus beta times the squared heading difference,
    unwrapped."""
    heading = (estimates[..., 2] - truth[..., 2]) ** 2
    return (squared_xy_error(estimates, truth) + beta * heading).mean()


def wmse_wrapped(
    estimates: torch.Tensor, truth: torch.Tensor, beta: float = DEFAULT_BETA
) -> torch.Tensor:
    """Weighted MSE (scalar) with the heading difference wrapped to (-pi, pi]."""
    heading = wrap_angle(estimates[..., 2] - truth[..., 2]) ** 2
    return (squared_xy_error(estimates, truth) + beta * heading).mean()


def loss_l(
    estimates: torch.Tensor, truth: torch.Tensor, beta: float = DEFAULT_BETA
) -> torch.Tensor:
    """The paper's loss L (scalar): xy MSE plus beta times the sin/cos heading error."""
    a, b = estimates[..., 2], truth[..., 2]
    heading = (torch.sin(a) - torch.sin(b)) ** 2 + (torch.cos(a) - torch.cos(b)) ** 2
    return (squared_xy_error(estimates, truth) + beta * heading).mean()


LOSSES = {"wmse": wmse, "wmse_wrapped": wmse_wrapped, "loss_l": loss_l}
