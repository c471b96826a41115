"""Sorted distances to the k nearest beacons, tabulated at the centres of fine cells (PF).

The PF's likelihood needs, for every particle and step, the sorted distances to its k nearest
beacons. Computed exactly per particle that is a nearest-neighbour search (a top-k, or the
candidate tables of :mod:`mepfrnn.filters.beacon_grid`: about 150 small tensor ops per step,
whose fixed cost per op is what a CPU PF spends its time on). :class:`RangeTable` instead stores
the k sorted distances from the centre of every fine cell (cells ``1/n`` units on a side, ``n``
up to :data:`MOST_SUBDIVISIONS`), so a lookup is k 1-D gathers at the particle's cell.

Error: each sorted distance is the k-th order statistic of 1-Lipschitz functions, hence
1-Lipschitz itself, so the tabulated value is off by at most the distance from the particle to
its cell centre, ``sqrt(2) / (2 n)`` (:attr:`RangeTable.max_error`: 0.022 on world10, 0.025 on
world18, 0.031 on the labyrinth, 0.039 on world27). That is below the measurement noise
(uniform +-0.1) and far below the likelihood's sigma (0.3); particles in the same cell share a
likelihood, and the process noise and jitter (0.02 and 0.01 per step) move them across cells.
The obstacle check uses the same cell index and is exact.
"""

from __future__ import annotations

import math

import torch

from mepfrnn.filters.beacon_grid import DIRECT_PAIRS, FAR, candidates
from mepfrnn.filters.fine_grid import FineGrid, cached_table, geometry_key, subdivisions_for
from mepfrnn.geometry import WorldTensors

#: Cells in a table (k float32 each: 5 MB at k = 5; larger tables gather more slowly, from
#: farther down the cache hierarchy); big worlds get fewer subdivisions.
MAX_CELLS = 1 << 18
#: Subdivisions per unit for small worlds (error bound 0.022).
MOST_SUBDIVISIONS = 32


class RangeTable(FineGrid):
    """The k sorted nearest-beacon distances of every fine cell's centre (see module docstring)."""

    def __init__(self, tensors: WorldTensors, k: int, subdivisions: int | None = None) -> None:
        if k > tensors.beacons.shape[0]:
            raise ValueError(f"k = {k} exceeds the {tensors.beacons.shape[0]} beacons")
        if subdivisions is None:
            subdivisions = subdivisions_for(tensors, MAX_CELLS, MOST_SUBDIVISIONS)
        super().__init__(tensors, subdivisions)
        self.k = k
        key = ("ranges", k, subdivisions, *geometry_key(tensors))
        (self.distances,) = cached_table(key, lambda: (_distances(tensors, k, self),))
        self._rows = list(self.distances)
        #: Largest difference between a tabulated and an exact distance.
        self.max_error = math.sqrt(0.5) / subdivisions

    def squared_error(
        self, cell: torch.Tensor, measurement: torch.Tensor, out: torch.Tensor
    ) -> torch.Tensor:
        """``sum_i (y_i - d_i)^2`` into ``out`` (B, K): ``measurement`` y (B, k) sorted, d the
        tabulated distances of each particle's ``cell`` (B, K)."""
        flat = cell.view(-1)
        diff, rows = self._diff_buffer(cell.shape, cell.device)
        for table, row in zip(self._rows, rows, strict=True):
            torch.index_select(table, 0, flat, out=row)
        diff.sub_(measurement.t().unsqueeze(-1))
        diff.square_()
        return torch.sum(diff, 0, out=out)

    def lookup(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Tabulated distances (k, *x.shape) at positions x, y (for tests and tools)."""
        cell = self.cell_index(x, y).view(-1)
        return self.distances[:, cell].view(self.k, *x.shape)

    def _diff_buffer(
        self, shape: torch.Size, device: torch.device
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """A (k, *shape) buffer and its k rows flattened."""

        def make() -> tuple[torch.Tensor, list[torch.Tensor]]:
            buf = torch.empty((self.k, *shape), device=device)
            return buf, list(buf.view(self.k, -1))

        return self.reused("diff", shape, device, make)


def _distances(tensors: WorldTensors, k: int, grid: FineGrid) -> torch.Tensor:
    """(k, cells) float32: sorted k smallest distances from each cell centre (float64 maths).

    Each centre is tested against every beacon while that is cheap; past
    :data:`~mepfrnn.filters.beacon_grid.DIRECT_PAIRS` cell x beacon pairs only against the
    cell's candidate beacons (:func:`~mepfrnn.filters.beacon_grid.candidates`, exact), so a big
    world with many beacons builds in seconds, not minutes."""
    x, y = grid.cell_centres()
    beacons = tensors.beacons.double().cpu()
    m = beacons.shape[0]
    among = None
    if grid.num_cells * m > DIRECT_PAIRS:
        among = candidates(beacons, k, grid.n, grid.nx, grid.ny).T  # (cells, C), M pads
        beacons = torch.cat([beacons, torch.full((1, 2), -FAR, dtype=beacons.dtype)])
    width = m if among is None else among.shape[1]
    chunk = max(1, (1 << 22) // width)
    rows = []
    for start in range(0, grid.num_cells, chunk):
        cx, cy = x[start : start + chunk, None], y[start : start + chunk, None]
        if among is None:
            bx, by = beacons[:, 0], beacons[:, 1]
        else:
            ids = among[start : start + chunk]
            bx, by = beacons[ids, 0], beacons[ids, 1]
        d2 = (cx - bx).square_().add_((cy - by).square_())
        rows.append(torch.topk(d2, k, dim=1, largest=False, sorted=True).values.sqrt_())
    return torch.cat(rows).T.float().contiguous().to(tensors.device)
