"""The filter slots a tab offers: which kinds exist, how each is configured, and its spec string.

Classical filters (registered in :mod:`mepfrnn.filters.registry`) are configured by a particle
count and built from ``kind:count``; neural filters by a checkpoint directory. Both go through
:func:`mepfrnn.filters.build_filter`, so the app never special-cases a model.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from mepfrnn.filters.registry import filter_kinds
from mepfrnn.kinds import NEURAL_KINDS

#: Default particle count and slider range (min, max, step) of the classical filters.
DEFAULT_PARTICLES = {"pf": 200, "mkf": 50}
PARTICLE_RANGE = {"pf": (10, 100_000, 10), "mkf": (5, 500, 5)}
FALLBACK_RANGE = (1, 1000, 1)


def classical_kinds() -> list[str]:
    """Kinds built from a particle count, in the registry's order (PF first)."""
    kinds = filter_kinds()
    preferred = list(DEFAULT_PARTICLES)
    return sorted(kinds, key=lambda k: (preferred.index(k) if k in preferred else 99, k))


def neural_kinds() -> list[str]:
    """Kinds loaded from checkpoints: the model registry's kinds, the known ones first."""
    from mepfrnn import models

    kinds = list(models.MODEL_CLASSES)
    ordered = [k for k in NEURAL_KINDS if k in kinds]
    return ordered + sorted(k for k in kinds if k not in ordered)


@dataclass(frozen=True)
class SlotConfig:
    """How one filter slot of a tab is set: on/off, and its particles or its checkpoint."""

    kind: str
    classical: bool
    enabled: bool = False
    particles: int = 0
    checkpoint: Path | None = None
    # Particle filters (PF, MKF): the resampling scheme and the ESS threshold (None: every step)
    resampling: str = "multinomial"
    ess_threshold: float | None = None

    @property
    def spec(self) -> str | None:
        """The ``build_filter`` spec, or None while a neural slot has no checkpoint."""
        if self.classical:
            return f"{self.kind}:{self.particles}"
        return None if self.checkpoint is None else str(self.checkpoint)

    def with_(self, **changes: object) -> SlotConfig:
        return replace(self, **changes)  # type: ignore[arg-type]


def particle_range(kind: str) -> tuple[int, int, int]:
    return PARTICLE_RANGE.get(kind, FALLBACK_RANGE)


def default_slots() -> list[SlotConfig]:
    """Every slot a new tab starts with: classical ones on, neural ones off until a checkpoint
    that fits the world is chosen."""
    slots = [
        SlotConfig(kind, classical=True, enabled=True, particles=DEFAULT_PARTICLES.get(kind, 100))
        for kind in classical_kinds()
    ]
    slots += [SlotConfig(kind, classical=False) for kind in neural_kinds()]
    return slots
