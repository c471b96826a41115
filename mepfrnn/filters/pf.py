"""The classical particle filter (PF) with K particles per trajectory.

* Prior: uniform over free space with uniform heading (``WorldTensors.sample_free``), or a
  Gaussian around a known start pose.
* Predict: add the given displacement (dx, dy, dheading) and Gaussian process noise. The motion is
  the object's true world-frame displacement, so noise only keeps the cloud diverse. With
  ``heading_from_motion`` a particle's heading after a non-zero step is the step's direction (plus
  ``process_std_heading`` noise, default 0): the object moves along its heading, so the
  displacement reveals it; position and heading are independent given the inputs, so this moves
  no weight.
* Weight: Gaussian likelihood of all k measured distances against the particle's k nearest
  beacon distances, both sorted, ``log p = -sum_i (y_i - d_i)^2 / (2 sigma^2)`` with ``sigma =
  measurement_std``. The true noise is uniform on +-0.1 (std 0.058): a bare uniform likelihood
  gives weight 0 to every particle more than 0.1 off in any distance, which with a few hundred
  particles spread over the world is all of them. A Gaussian never reaches 0, ranks particles by
  how far off they are and, with sigma above the true std (by default chosen by the particle
  count, :func:`likelihood_sigma`, see docs/filters.md), tolerates the particle spacing. The
  distances d come from a :class:`RangeTable`: those of the centre of the particle's fine cell,
  at most ``max_error`` (0.022 to 0.039 in the shipped worlds) from the exact ones, for 5 gathers
  per step instead of a nearest-beacon search.
* Obstacles, resampling, degenerate trajectories and the estimate: see
  :mod:`mepfrnn.filters.particles`.
"""

from __future__ import annotations

import math

import torch
from pydantic import Field

from mepfrnn.filters.particles import ParticleConfig, ParticleFilterBase, motion_heading
from mepfrnn.filters.range_table import RangeTable
from mepfrnn.filters.registry import register_filter
from mepfrnn.geometry import wrap_angle_
from mepfrnn.ssm import RangeLikelihood, SimConfig
from mepfrnn.world import World

DEFAULT_PARTICLES = 200


class PFConfig(ParticleConfig):
    """PF noise values (standard deviations) and the shared particle options."""

    measurement_std: float | None = Field(
        None,
        gt=0.0,
        description="sigma of the Gaussian range likelihood; None: by the particle count "
        "(likelihood_sigma: 0.3 up to 1 000 particles, halving per tenfold more, 0.15 from "
        "10 000), always wider than the true noise's std (0.058 for U[-0.1, 0.1])",
    )
    process_std_xy: float = Field(0.02, ge=0.0, description="position noise per step")
    process_std_heading: float = Field(
        0.0, ge=0.0, description="heading noise per step (0: the motion gives the heading)"
    )


#: The PF's likelihood sigma by particle count (docs/filters.md, "How wide a likelihood"):
#: WIDE_SIGMA up to WIDE_UNTIL particles, then halving per tenfold more, never below
#: NARROW_SIGMA (reached at 10 000; no sweep went beyond, so it is not extrapolated).
WIDE_SIGMA, NARROW_SIGMA, WIDE_UNTIL = 0.3, 0.15, 1000


def likelihood_sigma(num_particles: int) -> float:
    """The range likelihood's sigma for a PF of ``num_particles``: the validation sweep of
    benchmarks/pf_sigma_sweep.py found 0.3 best at 200 and 1 000 particles on every shipped
    world, and at 10 000 the best sigma between 0.1 and 0.3 depending on the world; 0.15 is
    within 17% of each world's best MSE_c there (0.1 is 42-43% off on world18 and world27, 0.3
    3.4x on the labyrinth)."""
    if num_particles <= WIDE_UNTIL:
        return WIDE_SIGMA
    sigma = WIDE_SIGMA * (WIDE_UNTIL / num_particles) ** math.log10(2.0)
    return max(NARROW_SIGMA, sigma)


class ParticleFilter(ParticleFilterBase):
    """PF: K weighted pose particles per trajectory, vectorised over trajectories and particles."""

    kind = "pf"
    grid: RangeTable

    def __init__(
        self,
        world: World,
        sim: SimConfig,
        num_particles: int = DEFAULT_PARTICLES,
        config: PFConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.config: PFConfig = config or PFConfig()
        super().__init__(world, sim, num_particles, self.config, device)
        c = self.config
        self._process = torch.tensor(
            [c.process_std_xy] * 2 + [c.process_std_heading], device=self.device
        ).view(3, 1, 1)
        self._heading_noise = c.process_std_heading > 0
        # the filter's explicit choice, by default by its particle count
        sigma = c.measurement_std or likelihood_sigma(self.num_particles)
        self.likelihood = RangeLikelihood(sigma)
        self._noise = torch.empty(0)
        self._loglik = torch.empty(0)

    def _build_grid(self) -> RangeTable:
        return RangeTable(self.tensors, self.sim.num_beacons)

    def _allocate(self, batch_size: int) -> None:
        self._noise = torch.empty(3, batch_size, self.num_particles, device=self.device)
        self._loglik = torch.empty(batch_size, self.num_particles, device=self.device)

    def _initialize(self, state: torch.Tensor, init_pose: torch.Tensor | None) -> None:
        state.copy_(self._prior_pose(init_pose, state.shape[1]))

    def _advance(
        self, motion: torch.Tensor, measurement: torch.Tensor, jitter: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        state = self._state
        shift = motion.T[:, :, None]  # (3, B, 1)
        # Gaussian noise; the heading row only when it has any (the RNG is a hot spot).
        rows = 3 if self._heading_noise or jitter is not None and self.config.jitter_heading else 2
        turned = rows == 3  # headings that may have left [-pi, pi) and need wrapping
        if self.config.heading_from_motion:
            direction, moving = motion_heading(motion)
            if bool(moving.all()):  # the usual step: every heading is the step's direction
                state[2].copy_(direction[:, None].expand(state.shape[1:]))
            else:
                still = (1.0 - moving)[:, None]
                turn = still * motion[:, 2:3] + moving[:, None] * direction[:, None]
                state[2].mul_(still).add_(turn)
                turned = True
        else:
            state[2].add_(shift[2])
            turned = True
        std = self._process
        if jitter is not None:  # independent Gaussians: one draw with the combined std
            std = (std.square() + jitter.square()).sqrt_()
        state[:2].add_(shift[:2])
        noise = self._noise[:rows].normal_(generator=self.generator)
        state[:rows].addcmul_(noise, std[:rows])
        if turned:
            wrap_angle_(state[2])

        cell = self.grid.cell_index_xy(state[:2])
        squared_error = self.grid.squared_error(cell, measurement, out=self._loglik)
        return self.likelihood.log_weight_(squared_error), cell


@register_filter("pf")
def build_pf(
    world: World, sim: SimConfig, num_particles: int | None, device: torch.device
) -> ParticleFilter:
    return ParticleFilter(world, sim, num_particles or DEFAULT_PARTICLES, device=device)
