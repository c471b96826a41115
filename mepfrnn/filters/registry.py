"""The classical filters by kind: ``pf``, ``mkf``, built from a particle count.

Filter modules register a factory with :func:`register_filter`; the registry imports the
modules listed in ``FILTER_MODULES`` on first use, so adding a filter is one line there. Specs
that name a checkpoint are resolved above this package, in :mod:`mepfrnn.specs`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.filters.base import Filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

FilterFactory = Callable[[World, SimConfig, int | None, torch.device], Filter]

FILTER_MODULES = ["mepfrnn.filters.pf", "mepfrnn.filters.mkf"]
MAX_PARTICLES = 10_000_000  # per trajectory; memory is checked again when a batch is allocated
_FACTORIES: dict[str, FilterFactory] = {}
_loaded = False


def register_filter(kind: str) -> Callable[[FilterFactory], FilterFactory]:
    """Decorator: register ``factory(world, sim, num_particles_or_None, device)`` for ``kind``."""

    def decorate(factory: FilterFactory) -> FilterFactory:
        _FACTORIES[kind] = factory
        return factory

    return decorate


def _load_modules() -> None:
    global _loaded
    if not _loaded:
        for module in FILTER_MODULES:
            importlib.import_module(module)
        _loaded = True


def filter_kinds() -> list[str]:
    _load_modules()
    return sorted(_FACTORIES)


def build_classical(
    kind: str, count: str, spec: str, world: World, sim: SimConfig, device: torch.device
) -> Filter:
    """A registered classical filter from its spec's parts (``count`` may be empty: the
    filter's default particle count). Checkpoints are :mod:`mepfrnn.specs`' business."""
    _load_modules()
    particles: int | None = None
    if count:
        try:
            particles = int(count)
        except ValueError:
            raise MepfrnnError(
                f"filter '{spec}': particle count '{count}' is not an integer"
            ) from None
        if not 0 < particles <= MAX_PARTICLES:
            raise MepfrnnError(f"filter '{spec}': particle count must be in 1..{MAX_PARTICLES}")
    return _FACTORIES[kind](world, sim, particles, device)
