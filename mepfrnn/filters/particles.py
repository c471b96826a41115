"""What PF and MKF share: weighted particles in log-weights, resampling, obstacles, the estimate.

A particle's state is a column of ``state`` (D, B, K): rows 0-2 are its pose x, y, heading (the
MKF adds its covariance below). Rows are contiguous (B, K) tensors so every per-particle
operation is an elementwise op on long rows, and one 1-D ``index_select`` per row resamples.

One step is: resample (when the weights carry information from earlier measurements: every step,
or only when the effective sample size falls below ``ess_threshold * K``), jitter the resampled
particles, predict and weight (the subclass), give particles in obstacles or outside the world
log-weight -inf, normalise. If every particle of a trajectory is blocked its weights cannot be
normalised; by default that trajectory restarts from the uniform prior over free space with
uniform weights (``degenerate="reinitialize"``, a global relocalisation, also when the start was
known: the track is evidently lost), else it keeps the measurement weights without the obstacle
term (``"ignore_obstacles"``). The estimate is the weighted mean position and
the weighted circular mean heading.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

from mepfrnn.errors import MepfrnnError
from mepfrnn.filters.base import Filter
from mepfrnn.filters.fine_grid import FineGrid
from mepfrnn.filters.resampling import Method, ancestors, effective_sample_size
from mepfrnn.geometry import TWO_PI, wrap_angle_
from mepfrnn.memory import check_fits
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

#: A step shorter than this has no direction (the simulator's "stuck" step).
MIN_STEP = 1e-6


class ParticleConfig(BaseModel):
    """Options PF and MKF share (noise values are standard deviations)."""

    model_config = ConfigDict(extra="forbid")

    resampling: Method = Field("multinomial", description="multinomial or systematic")
    ess_threshold: float | None = Field(
        None, gt=0.0, le=1.0, description="resample only when ESS < threshold * K (None: always)"
    )
    jitter_xy: float = Field(0.01, ge=0.0, description="position jitter after resampling")
    jitter_heading: float = Field(0.0, ge=0.0, description="heading jitter after resampling")
    heading_from_motion: bool = Field(
        True, description="take the heading from the direction of each non-zero displacement"
    )
    init_std_xy: float = Field(0.05, ge=0.0, description="spread around a known start pose")
    init_std_heading: float = Field(0.05, ge=0.0, description="heading spread at a known start")
    degenerate: Literal["reinitialize", "ignore_obstacles"] = Field(
        "reinitialize", description="what a trajectory whose particles are all blocked does"
    )


def motion_heading(motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Direction atan2(dy, dx) of each displacement (B,) and 1.0 where it moved, else 0.0."""
    direction = torch.atan2(motion[:, 1], motion[:, 0])
    moving = (motion[:, :2].abs().amax(-1) > MIN_STEP).to(motion.dtype)
    return direction, moving


class ParticleFilterBase(Filter):
    """Weighted particles with log-weights; subclasses define the state and one step."""

    #: Rows of the state (3 for a pose; the MKF adds 6 covariance entries).
    state_rows: int = 3
    grid: FineGrid

    def __init__(
        self,
        world: World,
        sim: SimConfig,
        num_particles: int,
        config: ParticleConfig,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(world, sim, device)
        if num_particles <= 0:
            raise MepfrnnError(f"number of particles must be positive, got {num_particles}")
        if len(world.beacons) < sim.num_beacons:
            raise MepfrnnError(
                f"world '{world.name}' has {len(world.beacons)} beacons, fewer than the "
                f"{sim.num_beacons} nearest ones the measurement needs"
            )
        self.config = config
        self._num_particles = num_particles
        self.tensors = world.tensors(self.device)
        self.grid = self._build_grid()
        self.generator = torch.Generator(device=self.device)
        self.batch_size = 0
        self._state = torch.empty(0)
        self._spare = torch.empty(0)
        self._logw = torch.empty(0)
        self._logw_spare = torch.empty(0)
        self._free = torch.empty(0)
        self._w = torch.empty(0)
        self._trig = torch.empty(0)
        self._fresh = True
        self._estimate: torch.Tensor | None = None
        #: Flat ancestor indices (B * K,) drawn at the start of the last step (None: that
        #: step did not resample), for views that show the resampling (``mepfrnn.explain``).
        self.last_ancestors: torch.Tensor | None = None
        jitter = [config.jitter_xy] * 2 + [config.jitter_heading]
        #: Jitter std per state row (3, 1, 1), or None without jitter.
        self._jitter = (
            torch.tensor(jitter, device=self.device).view(3, 1, 1) if any(jitter) else None
        )

    @property
    def num_particles(self) -> int:
        return self._num_particles

    def set_resampling(self, method: str, ess_threshold: float | None) -> None:
        """Choose the resampling scheme and the ESS threshold (None: resample every step)
        for the following steps, validated like the config."""
        values = {**self.config.model_dump(), "resampling": method, "ess_threshold": ess_threshold}
        try:
            checked = type(self.config).model_validate(values)
        except ValueError as error:
            raise MepfrnnError(f"{self.name}: {error}") from None
        self.config.resampling = checked.resampling
        self.config.ess_threshold = checked.ess_threshold

    # --- streaming --------------------------------------------------------------------------

    @torch.no_grad()
    def reset(
        self, batch_size: int, *, seed: int | None = None, init_pose: torch.Tensor | None = None
    ) -> None:
        if batch_size <= 0:
            raise MepfrnnError(f"batch size must be positive, got {batch_size}")
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(seed)
        k = self._num_particles
        if batch_size * k >= 2**31:  # the resampling indexes the flattened batch with int32
            raise MepfrnnError(
                f"{self.name}: {batch_size} trajectories x {k} particles is more than the "
                f"{2**31 - 1} particles one batch can index; use fewer trajectories per batch"
            )
        # state, its spare, trig and the filter's own rows, float32, plus temporaries
        check_fits(4.0 * batch_size * k * (3 * self.state_rows + 12), f"{self.name} x {batch_size}")
        self.batch_size = batch_size
        if init_pose is not None:
            init_pose = torch.as_tensor(init_pose, dtype=torch.float32, device=self.device)
            init_pose = init_pose.expand(batch_size, 3).clone()
        self._state = torch.empty(self.state_rows, batch_size, k, device=self.device)
        self._spare = torch.empty_like(self._state)
        self._initialize(self._state, init_pose)
        self._logw = torch.full((batch_size, k), -math.log(k), device=self.device)
        self._logw_spare = torch.empty_like(self._logw)
        self._free = torch.empty_like(self._logw)
        self._w = torch.full((batch_size, k), 1.0 / k, device=self.device)
        self._trig = torch.empty(4, batch_size, k, device=self.device)
        self._fresh = True
        self._estimate = None
        self._allocate(batch_size)

    @torch.no_grad()
    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        if self.batch_size == 0:
            raise RuntimeError("step() before reset()")
        motion = motion.to(self.device, torch.float32)
        measurement = measurement.to(self.device, torch.float32)
        jitter = self._resample()
        loglik, cell = self._advance(motion, measurement, jitter)
        self._fresh = False
        self._estimate = None
        logw = self._logw.add_(loglik)
        torch.index_select(self.grid.log_free, 0, cell.view(-1), out=self._free.view(-1))
        free = self._free
        weighted = torch.add(logw, free, out=self._logw_spare)
        top = weighted.amax(-1, keepdim=True)
        dead = top.view(-1) == -math.inf
        if bool(dead.any()):
            self._degenerate(dead, logw, weighted)
            top = weighted.amax(-1, keepdim=True)
        self._logw, self._logw_spare = weighted, logw
        self._normalize(top)

    def estimate(self) -> torch.Tensor:
        if self._estimate is None:
            if self.batch_size == 0:
                raise RuntimeError("estimate() before reset()")
            # Weighted sums of x, y, sin and cos of every trajectory: one batched
            # matrix-vector product (B, 4, K) @ (B, K, 1) over a reused buffer.
            trig = self._trig
            heading = self._state[2]
            trig[:2].copy_(self._state[:2])
            torch.sin(heading, out=trig[2])
            torch.cos(heading, out=trig[3])
            mean = torch.bmm(trig.transpose(0, 1), self._w.unsqueeze(-1)).squeeze(-1)  # (B, 4)
            heading_mean = torch.atan2(mean[:, 2:3], mean[:, 3:4])
            self._estimate = torch.cat([mean[:, :2], heading_mean], -1)
        return self._estimate

    def particles(self) -> torch.Tensor | None:
        if self.batch_size == 0:
            return None
        return self._state[:3].permute(1, 2, 0).clone()

    def weights(self) -> torch.Tensor | None:
        if self.batch_size == 0:
            return None
        return self._w.clone()

    # --- for subclasses ---------------------------------------------------------------------

    @abstractmethod
    def _build_grid(self) -> FineGrid:
        """The fine grid whose cell index :meth:`_advance` returns (it gives the obstacle check)."""

    @abstractmethod
    def _initialize(self, state: torch.Tensor, init_pose: torch.Tensor | None) -> None:
        """Fill ``state`` (D, B', K) with prior particles (``init_pose`` (B', 3) or None)."""

    @abstractmethod
    def _advance(
        self, motion: torch.Tensor, measurement: torch.Tensor, jitter: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict and weight in place: returns the log-likelihood (B, K) of ``measurement`` and
        the fine-grid cell index (B, K) of each particle's position for the obstacle check.
        ``jitter`` (3, B, 1) is the jitter std of each resampled trajectory (None: none)."""

    def _allocate(self, batch_size: int) -> None:
        """Allocate per-batch work buffers (called by reset)."""

    def _prior_pose(self, init_pose: torch.Tensor | None, batch: int) -> torch.Tensor:
        """Poses (3, batch, K) from the prior: uniform over free space with uniform heading, or
        Gaussian around a known start pose."""
        k = self._num_particles
        g = self.generator
        pose = torch.empty(3, batch, k, device=self.device)
        if init_pose is None:
            xy = self.tensors.sample_free(batch * k, g)
            pose[:2] = xy.T.reshape(2, batch, k)
            pose[2] = torch.rand(batch, k, generator=g, device=self.device) * TWO_PI - math.pi
        else:
            pose.normal_(generator=g)
            std = torch.tensor(
                [self.config.init_std_xy] * 2 + [self.config.init_std_heading], device=self.device
            )
            pose.mul_(std[:, None, None]).add_(init_pose.T[:, :, None])
            wrap_angle_(pose[2])
        return pose

    # --- internals --------------------------------------------------------------------------

    def _resample(self) -> torch.Tensor | None:
        """Resample where due; returns the jitter std (3, B or 1, 1) of the resampled
        trajectories (0 for the others), or None."""
        self.last_ancestors = None
        if self._fresh:
            return None
        k = self._num_particles
        rows: torch.Tensor | None = None
        if self.config.ess_threshold is not None:
            rows = effective_sample_size(self._w) < self.config.ess_threshold * k
            if not bool(rows.any()):
                return None
            if bool(rows.all()):
                rows = None
        picked = ancestors(self._w, self.config.resampling, self.generator)
        if rows is not None:
            keep = torch.arange(self.batch_size * k, device=self.device)
            picked = torch.where(rows.repeat_interleave(k), picked, keep)
        self.last_ancestors = picked
        source = self._state.view(self.state_rows, -1)
        target = self._spare.view(self.state_rows, -1)
        for row in range(self.state_rows):
            torch.index_select(source[row], 0, picked, out=target[row])
        self._state, self._spare = self._spare, self._state
        uniform = -math.log(k)
        if rows is None:
            self._logw.fill_(uniform)
            self._w.fill_(1.0 / k)
            return self._jitter
        self._logw[rows] = uniform
        self._w[rows] = 1.0 / k
        if self._jitter is None:
            return None
        return self._jitter * rows.to(torch.float32).view(1, -1, 1)

    def _degenerate(self, dead: torch.Tensor, logw: torch.Tensor, weighted: torch.Tensor) -> None:
        """Rows ``dead`` (B,) have every particle blocked (see module docstring): fix their
        log-weights in ``weighted`` (``logw`` holds them without the obstacle term)."""
        if self.config.degenerate == "ignore_obstacles":
            weighted[dead] = logw[dead]
            return
        count = int(dead.sum())
        fresh = torch.empty(self.state_rows, count, self._num_particles, device=self.device)
        self._initialize(fresh, None)  # global relocalisation, also when the start was known
        self._state[:, dead] = fresh
        weighted[dead] = -math.log(self._num_particles)

    def _normalize(self, top: torch.Tensor) -> None:
        """Normalise the log-weights (shifted by their row maximum ``top``) and the weights."""
        logw = self._logw.sub_(top)
        torch.exp(logw, out=self._w)
        total = self._w.sum(-1, keepdim=True)
        self._w.div_(total)
        logw.sub_(total.log_())
