"""The state-space model of the paper's localization task, defined once: the simulator draws
trajectories from it and the classical filters weight their particles with it (as the
``particles`` SMC library's one model object serves both).

* state: pose (x, y, heading) in a world with obstacles;
* transition: the heading turns by 2 pi U[-h, h], the object moves ``speed + U[-s, s]`` along
  it; a blocked move draws fresh uniform headings, up to ``max_retries`` times, and a
  trajectory with no free move stays put for that step (so poses are never blocked);
* observation: the sorted distances to the k nearest beacons, each plus U[-noise, noise];
* motion input: the true displacement (dx, dy, dheading).

Filters may weight with another likelihood than the true one, but say so: a
:class:`RangeLikelihood` is built with an explicit sigma (the PF and MKF default to 0.3, wider
than the true range noise's standard deviation noise / sqrt(3) = 0.058, which
:meth:`LocalizationModel.true_likelihood` gives).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from pydantic import BaseModel, ConfigDict, Field

from mepfrnn.geometry import TWO_PI, WorldTensors


class SimConfig(BaseModel):
    """Every constant of the model (the paper's values as defaults)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    steps: int = Field(100, gt=0, le=100_000, description="N, steps per trajectory")
    speed: float = Field(0.2, ge=0.0, description="u, nominal speed per step")
    speed_noise: float = Field(0.02, ge=0.0, description="engine noise half-width")
    heading_noise: float = Field(0.01, ge=0.0, description="heading noise, in turns (x 2 pi)")
    num_beacons: int = Field(5, gt=0, le=1000, description="k, nearest beacons measured")
    measurement_noise: float = Field(0.1, ge=0.0, description="range noise half-width")
    max_retries: int = Field(
        100, gt=0, le=10_000, description="fresh headings tried after a collision"
    )

    def max_heading_step(self) -> float:
        """Largest heading change of a collision-free step."""
        return TWO_PI * self.heading_noise

    def speed_bounds(self) -> tuple[float, float]:
        """Smallest and largest step length of a collision-free step."""
        return max(self.speed - self.speed_noise, 0.0), self.speed + self.speed_noise


@dataclass(frozen=True)
class RangeLikelihood:
    """A Gaussian likelihood of the k measured ranges around the predicted ones, std ``sigma``
    (per range, independent): log p = -|y - h(x)|^2 / (2 sigma^2) + const."""

    sigma: float

    @property
    def variance(self) -> float:
        return self.sigma**2

    def log_weight_(self, squared_error: torch.Tensor) -> torch.Tensor:
        """The log-likelihood up to its constant, from |y - h(x)|^2, in place."""
        return squared_error.mul_(-0.5 / self.variance)


@dataclass(frozen=True)
class LocalizationModel:
    """The model on one world's tensors."""

    world: WorldTensors
    config: SimConfig

    def transition(
        self, xy: torch.Tensor, heading: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One move of every trajectory: new positions (B, 2), headings (B,) and where the
        first try was blocked (B,)."""
        c, device = self.config, xy.device
        uniform = torch.rand(xy.shape[0], 2, generator=generator, device=device) * 2 - 1
        heading = heading + TWO_PI * c.heading_noise * uniform[:, 0]
        speed = c.speed + c.speed_noise * uniform[:, 1]
        proposal = xy + speed[:, None] * torch.stack([torch.cos(heading), torch.sin(heading)], 1)
        blocked = ~self.world.is_free(proposal)
        hit = blocked.clone()
        for _ in range(c.max_retries):  # over retries, not trajectories: all blocked at once
            index = blocked.nonzero().squeeze(1)
            if index.numel() == 0:
                break
            fresh = torch.rand(index.numel(), generator=generator, device=device) * TWO_PI
            heading[index] = fresh
            step = speed[index, None] * torch.stack([torch.cos(fresh), torch.sin(fresh)], 1)
            proposal[index] = xy[index] + step
            blocked[index] = ~self.world.is_free(proposal[index])
        proposal = torch.where(blocked[:, None], xy, proposal)  # no free heading: stay
        return proposal, heading, hit

    def ranges(self, xy: torch.Tensor) -> torch.Tensor:
        """h(x): sorted distances (..., k) to the k nearest beacons, without noise."""
        return self.world.beacon_distances(xy, self.config.num_beacons)

    def observe(self, ranges: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Measurements: ``ranges`` plus U[-noise, noise] each."""
        noise = torch.rand(ranges.shape, generator=generator, device=ranges.device) * 2 - 1
        return ranges + noise * self.config.measurement_noise

    @property
    def range_noise_std(self) -> float:
        """The standard deviation of the true range noise (uniform: half-width / sqrt 3)."""
        return self.config.measurement_noise / math.sqrt(3.0)

    def true_likelihood(self) -> RangeLikelihood:
        """The Gaussian likelihood with the true noise's standard deviation."""
        return RangeLikelihood(self.range_noise_std)


__all__ = ["LocalizationModel", "RangeLikelihood", "SimConfig"]
