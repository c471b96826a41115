"""Constructed failing filters for the Failures tab's tests (in-process and in Chromium): each
wraps a real PF and fails in a known way, so a test can say what a search must find.

* :class:`FlippedMotionPF` (kind ``flippf``) is fed the motions turned by 180 degrees. In a
  world with the rot180 symmetry the rot180 twin of the truth explains its inputs and the
  truth does not, so it settles on that twin (a *twin failure*).
* :class:`ShiftedPF` (kind ``shiftpf``) reports its cloud moved by :data:`SHIFT` from step
  :data:`SHIFT_AFTER` on: a large error near no twin (*lost elsewhere*) that starts at a
  known step.

:func:`registered` offers both to the lab (and any new tab) while it is active.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

from mepfrnn.filters import registry
from mepfrnn.filters.base import Filter
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

#: How far (x, y) the shifted PF moves its cloud and estimate, and from which step.
SHIFT = (0.0, 3.0)
SHIFT_AFTER = 30


class _WrappedPF(Filter):
    """A PF behind the Filter interface, for subclasses that change its inputs or outputs."""

    def __init__(self, inner: Filter) -> None:
        super().__init__(inner.world, inner.sim, inner.device)
        self.inner = inner

    @property
    def num_particles(self) -> int:
        return self.inner.num_particles

    def reset(
        self, batch_size: int, *, seed: int | None = None, init_pose: torch.Tensor | None = None
    ) -> None:
        self.inner.reset(batch_size, seed=seed, init_pose=init_pose)

    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        self.inner.step(motion, measurement)

    def estimate(self) -> torch.Tensor:
        return self.inner.estimate()

    def particles(self) -> torch.Tensor | None:
        return self.inner.particles()

    def weights(self) -> torch.Tensor | None:
        return self.inner.weights()


class FlippedMotionPF(_WrappedPF):
    """A PF fed the motions turned by 180 degrees: it settles on the rot180 twin."""

    kind = "flippf"

    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        self.inner.step(motion * torch.tensor([-1.0, -1.0, 1.0]), measurement)


class ShiftedPF(_WrappedPF):
    """A PF whose cloud and estimate are reported :data:`SHIFT` away from step
    :data:`SHIFT_AFTER` on (the estimate of step index ``SHIFT_AFTER``, counted from 0)."""

    kind = "shiftpf"

    def reset(
        self, batch_size: int, *, seed: int | None = None, init_pose: torch.Tensor | None = None
    ) -> None:
        super().reset(batch_size, seed=seed, init_pose=init_pose)
        self.t = 0

    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        super().step(motion, measurement)
        self.t += 1

    def _moved(self, poses: torch.Tensor) -> torch.Tensor:
        if self.t <= SHIFT_AFTER:
            return poses
        return poses + torch.tensor([*SHIFT, 0.0], dtype=poses.dtype, device=poses.device)

    def estimate(self) -> torch.Tensor:
        return self._moved(self.inner.estimate())

    def particles(self) -> torch.Tensor | None:
        particles = self.inner.particles()
        return None if particles is None else self._moved(particles)


def _factory(cls: type[_WrappedPF]) -> registry.FilterFactory:
    """The registry factory of a wrapped PF kind (100 particles unless given)."""

    def build(world: World, sim: SimConfig, particles: int | None, device: torch.device) -> Filter:
        return cls(build_filter(f"pf:{particles or 100}", world, sim, device))

    return build


@contextmanager
def registered() -> Iterator[None]:
    """Offer ``flippf`` and ``shiftpf`` (100 particles by default) while the block runs."""
    kinds = {FlippedMotionPF.kind: FlippedMotionPF, ShiftedPF.kind: ShiftedPF}
    for kind, cls in kinds.items():
        registry.register_filter(kind)(_factory(cls))
    try:
        yield
    finally:
        for kind in kinds:
            registry._FACTORIES.pop(kind, None)
