"""Exact k-nearest-beacon distances for many particles at once, without a top-k over all beacons.

The MKF needs them exact and needs *which* beacons they are (the EKF's Jacobian); the PF only
needs distances and reads them from a table (:mod:`mepfrnn.filters.range_table`). The MKF asks,
every step, for the sorted distances from each of K particles to its k nearest of M beacons
(M = 9 to 81 in the shipped worlds). ``torch.topk`` over (K, M) is slow on a CPU for short rows.
:class:`BeaconGrid` precomputes, on a fine grid (``subdivisions`` cells per unit), every beacon
that can be among the k nearest of *some* point of each cell: with R the k-th smallest
farthest-distance from the cell to the beacons, a beacon whose nearest distance to the cell is
not below R can at most tie with the k beacons that are always within R, so it never changes the
sorted distances. Lookups then compute distances to only C candidates (C = 9 to 12 here) and keep
the k smallest with a min/max insertion network:
elementwise ops on contiguous (N,) rows, with no per-step allocation (buffers are reused).

The grid and its blocked margin are :class:`mepfrnn.filters.fine_grid.FineGrid`'s; distances in
the margin, used only for particles that get zero weight, stay finite.
"""

from __future__ import annotations

import math

import torch

from mepfrnn.filters.fine_grid import FineGrid, cached_table, geometry_key, subdivisions_for
from mepfrnn.geometry import WorldTensors

#: Largest number of fine cells; big worlds get fewer subdivisions.
MAX_CELLS = 1 << 20
#: Subdivisions per unit cell side for small worlds.
DEFAULT_SUBDIVISIONS = 4
#: Where padding candidates sit: far enough to never be among the k nearest.
FAR = 1.0e4
#: Candidate tables larger than this use torch.topk instead of the insertion network.
MAX_NETWORK_CANDIDATES = 32
#: Up to this many positions a plain top-k over all beacons takes fewer ops (and less time).
DIRECT_MAX = 512


class BeaconGrid(FineGrid):
    """Candidate-beacon tables of one world for k-nearest queries (see module docstring)."""

    def __init__(self, tensors: WorldTensors, k: int, subdivisions: int | None = None) -> None:
        if k > tensors.beacons.shape[0]:
            raise ValueError(f"k = {k} exceeds the {tensors.beacons.shape[0]} beacons")
        if subdivisions is None:
            subdivisions = subdivisions_for(tensors, MAX_CELLS, DEFAULT_SUBDIVISIONS)
        super().__init__(tensors, subdivisions)
        self.k = k
        key = ("candidates", k, subdivisions, *geometry_key(tensors))
        self.cand_x, self.cand_y = cached_table(key, lambda: _tables(tensors, k, self))
        self.num_candidates = self.cand_x.shape[0]
        self._rows_x, self._rows_y = list(self.cand_x), list(self.cand_y)
        self.beacon_x = tensors.beacons[:, 0].float().contiguous()
        self.beacon_y = tensors.beacons[:, 1].float().contiguous()

    # --- lookups ----------------------------------------------------------------------------

    def nearest(
        self, x: torch.Tensor, y: torch.Tensor, cell: torch.Tensor, with_beacons: bool = False
    ) -> tuple[list[torch.Tensor], torch.Tensor | None, torch.Tensor | None]:
        """Distances to the k nearest beacons, ascending, as k tensors shaped like ``x``, and
        with ``with_beacons`` those beacons' x and y coordinates (k, *x.shape).

        Few positions (<= DIRECT_MAX) use a plain top-k over all beacons (fewer ops); more use
        the candidate tables. Results may be workspace buffers, valid until the next call.
        """
        if x.numel() <= DIRECT_MAX:
            return self._direct(x, y, with_beacons)
        tagged = self._network(x, y, cell, with_beacons)
        if not with_beacons:
            return [row.sqrt_() for row in tagged], None, None
        return self._beacons_of(tagged)

    def _direct(
        self, x: torch.Tensor, y: torch.Tensor, with_beacons: bool
    ) -> tuple[list[torch.Tensor], torch.Tensor | None, torch.Tensor | None]:
        d2 = (x[..., None] - self.beacon_x).square_().add_((y[..., None] - self.beacon_y).square_())
        values, index = torch.topk(d2, self.k, dim=-1, largest=False, sorted=True)
        dist = list(values.sqrt_().movedim(-1, 0))
        if not with_beacons:
            return dist, None, None
        index = index.movedim(-1, 0)
        return dist, self.beacon_x[index], self.beacon_y[index]

    def _network(
        self, x: torch.Tensor, y: torch.Tensor, cell: torch.Tensor, with_slots: bool
    ) -> list[torch.Tensor]:
        """The k smallest squared distances over the cell's candidates, ascending; with
        ``with_slots`` each carries its candidate slot in its lowest mantissa bits (a relative
        change below 1e-5, see :meth:`_beacons_of`)."""
        ws = self._workspace(x.shape, x.device)
        tmp = ws.tmp
        flat = cell.view(-1)
        network = self.num_candidates <= MAX_NETWORK_CANDIDATES
        kept: list[torch.Tensor] = []
        spare = ws.swap
        mask = ~ws.slot_bits.mask
        # One candidate slot at a time, straight into the insertion network: the working set
        # is a few (N,) rows, not (C, N) arrays, so it stays in cache for large N. Row views
        # are prepared once per workspace (indexing costs as much as a small op).
        for j, (table_x, table_y, bx, by, bx_flat, by_flat, row) in enumerate(
            zip(
                self._rows_x,
                self._rows_y,
                ws.bx_rows,
                ws.by_rows,
                ws.bx_flat,
                ws.by_flat,
                ws.d2_rows,
                strict=True,
            )
        ):
            torch.index_select(table_x, 0, flat, out=bx_flat)
            torch.index_select(table_y, 0, flat, out=by_flat)
            torch.sub(bx, x, out=row).mul_(row)
            torch.sub(by, y, out=tmp)
            row.addcmul_(tmp, tmp)
            if with_slots:
                row.view(torch.int32).bitwise_and_(mask).bitwise_or_(j)
            if network:
                spare = _insert(kept, row, self.k, spare)
        if not network:
            return list(torch.topk(ws.d2, self.k, dim=0, largest=False, sorted=True).values)
        return kept

    def _beacons_of(
        self, tagged: list[torch.Tensor]
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """Distances and beacon coordinates from slot-tagged squared distances."""
        ws = self._workspace(tagged[0].shape, tagged[0].device)
        mask = ws.slot_bits.mask
        for i, value in enumerate(tagged):
            torch.bitwise_and(value.view(torch.int32), mask, out=ws.slot[i])
            ws.dist[i].copy_(value).view(torch.int32).bitwise_and_(~mask)
        torch.gather(ws.bx, 0, ws.slot, out=ws.sel_x)
        torch.gather(ws.by, 0, ws.slot, out=ws.sel_y)
        return list(ws.dist.sqrt_()), ws.sel_x, ws.sel_y

    def _workspace(self, shape: torch.Size, device: torch.device) -> _Workspace:
        return self.reused(
            "candidates",
            shape,
            device,
            lambda: _Workspace(tuple(shape), self.num_candidates, self.k, device),
        )


class _SlotBits:
    """Integer mask for hiding a candidate slot in a float's lowest mantissa bits."""

    def __init__(self, candidates: int) -> None:
        self.mask = (1 << max(1, math.ceil(math.log2(max(candidates, 2))))) - 1


class _Workspace:
    """Buffers of one query shape, reused from step to step."""

    def __init__(
        self, shape: tuple[int, ...], candidates: int, k: int, device: torch.device
    ) -> None:
        full = (candidates, *shape)
        self.bxy = torch.empty((2, *full), device=device)
        self.bx, self.by = self.bxy[0], self.bxy[1]
        self.d2 = torch.empty(full, device=device)
        self.tmp = torch.empty(shape, device=device)
        self.bx_rows, self.by_rows, self.d2_rows = list(self.bx), list(self.by), list(self.d2)
        self.bx_flat = [row.view(-1) for row in self.bx_rows]
        self.by_flat = [row.view(-1) for row in self.by_rows]
        self.swap = torch.empty(shape, device=device)
        self.slot = torch.empty((k, *shape), dtype=torch.long, device=device)
        self.dist = torch.empty((k, *shape), device=device)
        self.sel_x = torch.empty((k, *shape), device=device)
        self.sel_y = torch.empty((k, *shape), device=device)
        self.slot_bits = _SlotBits(candidates)


def _insert(
    kept: list[torch.Tensor], row: torch.Tensor, k: int, spare: torch.Tensor
) -> torch.Tensor:
    """Insert ``row`` elementwise into the ascending list ``kept`` (at most k rows) with
    min/max, in place; ``row`` is consumed (it may become a list entry). Returns the spare
    buffer for the next call."""
    full = len(kept) == k
    for i in range(len(kept)):
        if full and i == len(kept) - 1:
            torch.minimum(kept[i], row, out=kept[i])  # the largest falls off the end
            return spare
        torch.minimum(kept[i], row, out=spare)
        torch.maximum(kept[i], row, out=row)
        kept[i], spare = spare, kept[i]
    kept.append(row)
    return spare


def _tables(tensors: WorldTensors, k: int, grid: FineGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate coordinates x and y, each (C, cells), padded with far-away beacons."""
    cands = candidates(tensors.beacons.double().cpu(), k, grid.n, grid.nx, grid.ny)
    beacons = torch.cat([tensors.beacons.float().cpu(), torch.full((1, 2), -FAR)])
    cand_x = beacons[cands, 0].contiguous()
    cand_y = beacons[cands, 1].contiguous()
    return cand_x.to(tensors.device), cand_y.to(tensors.device)


#: Cell x beacon pairs one pass may test; past it, candidates are first found per tile of cells.
DIRECT_PAIRS = 1 << 24


def candidates(beacons: torch.Tensor, k: int, n: int, nx: int, ny: int) -> torch.Tensor:
    """(C, nx * ny) long: each fine cell's candidate beacons (index M pads), nearest first.

    Cell ``i`` is the square of side ``1/n`` whose lower-left corner is
    ``((i % nx - 1) / n, (i // nx - 1) / n)`` (a :class:`FineGrid`, margin included). Testing
    every cell against every beacon costs cells x M; on a big world with many beacons (1000 x 1000
    cells, 1000 beacons) that is minutes. So past :data:`DIRECT_PAIRS` the search runs twice:
    first for square tiles of ``t x t`` cells (few enough that tiles x M fits the budget), then
    for each cell against only its tile's candidates. Exact: a cell's candidate is its tile's
    too (the beacon's distance to the tile is at most that to the cell, and the tile's radius,
    the k-th smallest farthest distance, at least the cell's).
    """
    m = beacons.shape[0]
    if nx * ny * m <= DIRECT_PAIRS:
        return _search(beacons, k, 1.0 / n, nx, ny, -1.0 / n, None).T.contiguous()
    t = 2
    while math.ceil(nx / t) * math.ceil(ny / t) * m > DIRECT_PAIRS:
        t *= 2
    tx, ty = math.ceil(nx / t), math.ceil(ny / t)
    tiles = _search(beacons, k, t / n, tx, ty, -1.0 / n, None)
    cells = torch.arange(nx * ny)
    tile_of = (cells % nx) // t + ((cells // nx) // t) * tx
    return _search(beacons, k, 1.0 / n, nx, ny, -1.0 / n, tiles[tile_of]).T.contiguous()


def _search(
    beacons: torch.Tensor,
    k: int,
    size: float,
    nx: int,
    ny: int,
    origin: float,
    among: torch.Tensor | None,
) -> torch.Tensor:
    """(nx * ny, C) long: the candidate beacons of each square (side ``size``, lower-left
    corner ``origin + (i % nx, i // nx) * size``), nearest to its centre first, padded with M.
    ``among`` (squares, C') restricts each square to those beacons (M pads)."""
    m = beacons.shape[0]
    padded = torch.cat([beacons, torch.full((1, 2), -FAR, dtype=beacons.dtype)])
    width_in = m if among is None else among.shape[1]
    chunk = max(1, (1 << 22) // max(width_in, 1))
    squares = torch.arange(nx * ny)
    lists: list[torch.Tensor] = []
    for start in range(0, nx * ny, chunk):
        index = squares[start : start + chunk]
        if among is None:
            ids = None
            bx, by = beacons[:, 0], beacons[:, 1]
        else:
            ids = among[start : start + chunk]
            bx, by = padded[ids, 0], padded[ids, 1]
        x0 = (index % nx).double()[:, None] * size + origin
        y0 = (index // nx).double()[:, None] * size + origin
        gap_x = torch.clamp(torch.maximum(x0 - bx, bx - (x0 + size)), min=0.0)
        gap_y = torch.clamp(torch.maximum(y0 - by, by - (y0 + size)), min=0.0)
        near = torch.hypot(gap_x, gap_y)
        far = torch.hypot(
            torch.maximum((bx - x0).abs(), (bx - x0 - size).abs()),
            torch.maximum((by - y0).abs(), (by - y0 - size).abs()),
        )
        radius = far.kthvalue(k, dim=1).values[:, None]
        member = near < radius - 1e-9
        # Members sorted by their distance to the square's centre; non-members pushed last.
        centre = torch.hypot(x0 + size / 2 - bx, y0 + size / 2 - by)
        key = torch.where(member, centre, math.inf)
        count = min(max(int(member.sum(1).max()), k), key.shape[1])
        chosen = key.topk(count, dim=1, largest=False, sorted=True).indices
        valid = member.gather(1, chosen)
        if ids is not None:
            chosen = ids.gather(1, chosen)
        lists.append(torch.where(valid, chosen, m))
    width = max(t.shape[1] for t in lists)
    padded_lists = [torch.nn.functional.pad(t, (0, width - t.shape[1]), value=m) for t in lists]
    return torch.cat(padded_lists, 0)
