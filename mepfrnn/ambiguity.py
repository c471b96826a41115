"""Where a world fools a filter before any filter runs: a map of look-alike places, and the
name of a world's exact symmetry group.

**Ambiguity map.** A place *looks like* another when their noise-free measurements (the sorted
distances to the ``num_beacons`` nearest beacons, :meth:`WorldTensors.beacon_distances`) differ
by at most ``tolerance`` in every range, and the two lie more than ``exclusion`` apart (every
place looks like its own neighbourhood). For each sampled free place the map gives the free
*area* (in cells) elsewhere that looks like it: 0 where a place is unique, about 7 at every
place of a D4-symmetric world, more in a tiled one. The default tolerance is twice the
simulator's range-noise half-width: two noisy readings of the same ranges can differ that much.

The cost is bounded on any map: places are sampled on a regular lattice of cell centres with
a stride chosen so that at most ``max_samples`` free samples remain (stride 1 up to that many
free cells; a 100x100 open map is sampled every 2 cells), and all pairs of samples are compared
in row blocks with one ``torch.cdist`` (L-infinity over ranges) each, never a Python loop over
places. Each sample stands for its ``stride x stride`` block of cells.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.symmetry import Symmetry
from mepfrnn.world import World

DEFAULT_TOLERANCE = 0.2  # 2 x SimConfig().measurement_noise
DEFAULT_EXCLUSION = 1.0
DEFAULT_MAX_SAMPLES = 2500
_BLOCK_ROWS = 512


@dataclass(frozen=True)
class AmbiguityMap:
    """Look-alike area per sampled place, on a lattice of ``stride`` cells.

    ``area[j, i]`` belongs to the sample at cell ``(i * stride + offset, j * stride + offset)``
    (``iy`` from the bottom) and to the ``stride x stride`` block of cells around it; NaN where
    the sample cell is blocked. ``cells`` spreads it back onto the world's cells (H, W)."""

    area: np.ndarray  # (Hs, Ws) float, NaN at blocked samples
    stride: int
    offset: int
    samples: int  # free samples compared
    tolerance: float
    exclusion: float
    num_beacons: int
    seconds: float  # wall time of the computation

    @property
    def cells(self) -> np.ndarray:
        """The map on the world's cells (H, W): each cell takes its block's sample value
        (NaN where that sample is blocked)."""
        height = self.area.shape[0] * self.stride
        width = self.area.shape[1] * self.stride
        return np.repeat(np.repeat(self.area, self.stride, 0), self.stride, 1)[:height, :width]

    @property
    def ambiguous_share(self) -> float:
        """The share of free samples with any look-alike place (0 = every place unique)."""
        free = self.area[np.isfinite(self.area)]
        return float((free > 0).mean()) if free.size else 0.0


def sample_stride(free_cells: int, max_samples: int) -> int:
    """The smallest lattice stride that leaves at most about ``max_samples`` free samples."""
    if max_samples < 1:
        raise MepfrnnError(f"max_samples must be at least 1, got {max_samples}")
    return max(1, math.ceil(math.sqrt(free_cells / max_samples)))


def ambiguity_map(
    world: World,
    *,
    num_beacons: int = 5,
    tolerance: float = DEFAULT_TOLERANCE,
    exclusion: float = DEFAULT_EXCLUSION,
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> AmbiguityMap:
    """The ambiguity map of ``world`` (see the module docstring)."""
    if not 0 < num_beacons <= len(world.beacons):
        raise MepfrnnError(
            f"num_beacons must be between 1 and the world's {len(world.beacons)} beacons, "
            f"got {num_beacons}"
        )
    if not (tolerance >= 0 and math.isfinite(tolerance)):
        raise MepfrnnError(f"tolerance must be a non-negative number, got {tolerance}")
    if not (exclusion >= 0 and math.isfinite(exclusion)):
        raise MepfrnnError(f"exclusion must be a non-negative number, got {exclusion}")
    started = time.perf_counter()
    stride = sample_stride(world.free_area, max_samples)
    offset = stride // 2
    blocked = world.blocked[offset::stride, offset::stride]  # (Hs, Ws)
    jy, jx = np.nonzero(~blocked)
    xy = torch.from_numpy(
        np.stack([jx * stride + offset + 0.5, jy * stride + offset + 0.5], 1).astype(np.float32)
    )
    ranges = world.tensors().beacon_distances(xy, num_beacons)  # (N, k)
    counts = torch.zeros(len(xy), dtype=torch.long)
    for start in range(0, len(xy), _BLOCK_ROWS):
        rows = slice(start, start + _BLOCK_ROWS)
        alike = torch.cdist(ranges[rows], ranges, p=float("inf")) <= tolerance + 1e-6
        apart = torch.cdist(xy[rows], xy) > exclusion
        counts[rows] = (alike & apart).sum(1)
    area = np.full(blocked.shape, np.nan)
    area[jy, jx] = counts.numpy().astype(np.float64) * stride**2
    return AmbiguityMap(
        area=area,
        stride=stride,
        offset=offset,
        samples=len(xy),
        tolerance=float(tolerance),
        exclusion=float(exclusion),
        num_beacons=num_beacons,
        seconds=time.perf_counter() - started,
    )


_ROTATIONS = frozenset({"rot90", "rot180", "rot270"})


def group_name(symmetries: list[Symmetry]) -> str:
    """The name of the exact symmetry group among ``symmetries`` (a subgroup of D4 about the
    world centre): ``D4``, ``C4``, ``D2``, ``C2``, ``D1`` or ``C1`` (trivial), with the
    mirrors it holds where that tells subgroups apart, e.g. ``D1 (mirror-v)``."""
    names = {s.name for s in symmetries if s.kind == "exact" and not s.is_identity}
    mirrors = sorted(names - _ROTATIONS)
    order = 1 + len(names)
    if order == 8:
        return "D4"
    if not mirrors:
        return {1: "C1 (trivial)", 2: "C2 (rot180)", 4: "C4"}.get(order, f"order {order}")
    kind = {2: "D1", 4: "D2"}.get(order, f"order {order}")
    return f"{kind} ({', '.join(mirrors)})"


__all__ = ["AmbiguityMap", "ambiguity_map", "group_name", "sample_stride"]
