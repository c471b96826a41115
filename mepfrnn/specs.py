"""Filter specs: the one string that names a filter anywhere (command line, recipes, the lab).

A spec is either ``KIND[:PARTICLES]`` with a classical kind registered in
:mod:`mepfrnn.filters.registry` (``pf``, ``pf:200``, ``mkf:50``), or the path of a checkpoint
folder. The rule is the kind, not a guess: a spec whose part before ``:`` is not a classical
kind is a checkpoint path, and a missing folder says so. This sits above ``filters/`` and the
checkpoints, so neither imports the other.
"""

from __future__ import annotations

from pathlib import Path

import torch

from mepfrnn.checkpoint import load_filter
from mepfrnn.errors import MepfrnnError
from mepfrnn.filters.base import Filter
from mepfrnn.filters.registry import build_classical, filter_kinds
from mepfrnn.paths import shipped
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World


def build_filter(
    spec: str, world: World, sim: SimConfig | None = None, device: torch.device | str = "cpu"
) -> Filter:
    """The filter a spec names, on ``world`` (see the module docstring)."""
    sim = sim or SimConfig()
    device = torch.device(device)
    kind, _, count = spec.partition(":")
    if kind in filter_kinds():
        return build_classical(kind, count, spec, world, sim, device)
    path = checkpoint_path(spec)
    if path.is_dir():
        return load_filter(path, world, device=device)
    raise MepfrnnError(
        f"unknown filter '{spec}': use one of {', '.join(filter_kinds())} "
        "(optionally ':<particles>') or a checkpoint directory"
        + (f" ({spec} is not a directory)" if path.exists() else "")
    )


def checkpoint_path(spec: str) -> Path:
    """A checkpoint folder named on the command line: the path itself when it exists, else the
    shipped checkpoint of that name (``world10/mepfrnn`` or ``checkpoints/world10/mepfrnn``),
    so an installed mepfrnn evaluates its shipped checkpoints from any folder."""
    path = Path(spec)
    if path.exists() or path.is_absolute():
        return path
    parts = path.parts[1:] if path.parts[:1] == ("checkpoints",) else path.parts
    candidate = shipped("checkpoints").joinpath(*parts)
    return candidate if candidate.is_dir() else path
