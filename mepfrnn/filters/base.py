"""The one interface of all six filters, so the app, the evaluator and the trainer never
special-case a model.

A filter is built for one world and SimConfig. It is used either streaming::

    f.reset(batch_size=B, seed=0)
    for t in range(T):
        f.step(motions[:, t], measurements[:, t])
        f.estimate()      # (B, 3) pose: x, y, heading in (-pi, pi]
        f.particles()     # (B, K, 3) or None
        f.weights()       # (B, K) normalised, or None

or on whole sequences with :meth:`Filter.run`. Filters without particles of their own (HeavyGRU)
return None from ``particles``/``weights``; EnsembleGRU returns its members with equal weights.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import torch

from mepfrnn import kinds
from mepfrnn.kinds import Color
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World


@dataclass
class FilterOutput:
    """A filter's output over whole sequences."""

    estimates: torch.Tensor  # (B, T, 3)
    particles: torch.Tensor | None = None  # (B, T, K, 3)
    weights: torch.Tensor | None = None  # (B, T, K)


class Filter(ABC):
    """A pose filter for a batch of trajectories in one world."""

    kind: ClassVar[str]

    def __init__(self, world: World, sim: SimConfig, device: torch.device | str = "cpu") -> None:
        self.world = world
        self.sim = sim
        self.device = torch.device(device)

    # --- description ------------------------------------------------------------------------

    @property
    def name(self) -> str:
        """Label for tables and the app, e.g. ``PF (200)``."""
        return f"{self.kind} ({self.num_particles})"

    @property
    def color(self) -> Color:
        return kinds.color(self.kind)

    @property
    @abstractmethod
    def num_particles(self) -> int:
        """Particles (or ensemble members) per trajectory; 1 for a filter without particles."""

    @property
    def num_parameters(self) -> int:
        """Trainable parameters (0 for classical filters)."""
        return 0

    @property
    def parameter_memory_mb(self) -> float:
        """Memory of the trainable parameters in MB (2**20 bytes) at float32."""
        return self.num_parameters * 4 / 2**20

    # --- streaming --------------------------------------------------------------------------

    @abstractmethod
    def reset(
        self, batch_size: int, *, seed: int | None = None, init_pose: torch.Tensor | None = None
    ) -> None:
        """Start ``batch_size`` trajectories. ``init_pose`` (B, 3), when given, is a known start
        (tracking); otherwise the start is unknown (global localization). ``seed`` makes the
        filter's own randomness reproducible."""

    @abstractmethod
    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        """Advance by one motion (B, 3) and the measurement (B, k) taken after it."""

    @abstractmethod
    def estimate(self) -> torch.Tensor:
        """Current pose estimate (B, 3)."""

    def particles(self) -> torch.Tensor | None:
        """Current particle poses (B, K, 3), or None."""
        return None

    def weights(self) -> torch.Tensor | None:
        """Current normalised particle weights (B, K), or None."""
        return None

    # --- whole sequences --------------------------------------------------------------------

    @torch.no_grad()
    def run(
        self,
        motions: torch.Tensor,
        measurements: torch.Tensor,
        *,
        keep_particles: bool = False,
        seed: int | None = None,
        init_pose: torch.Tensor | None = None,
    ) -> FilterOutput:
        """Filter (B, T, 3) motions and (B, T, k) measurements; estimates (B, T, 3), and with
        ``keep_particles`` the particles and weights of every step."""
        motions = motions.to(self.device)
        measurements = measurements.to(self.device)
        batch, steps = motions.shape[:2]
        self.reset(batch, seed=seed, init_pose=init_pose)
        estimates = []
        particles: list[torch.Tensor] = []
        weights: list[torch.Tensor] = []
        for t in range(steps):
            self.step(motions[:, t], measurements[:, t])
            estimates.append(self.estimate())
            if keep_particles:
                p, w = self.particles(), self.weights()
                if p is not None and w is not None:
                    particles.append(p)
                    weights.append(w)
        return FilterOutput(
            torch.stack(estimates, 1),
            torch.stack(particles, 1) if particles else None,
            torch.stack(weights, 1) if weights else None,
        )
