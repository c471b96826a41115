"""A fine grid over a world, for per-particle table lookups: the cell index and obstacle tables.

Cells are ``1/n`` units on a side (``n`` subdivisions per unit cell) with a one-cell blocked
margin: positions outside the world map (clamped) to the margin, so one gather answers "free?"
and every table built on the grid (candidate beacons, range tables) is finite there. Unit-cell
obstacles are unions of fine cells, so the obstacle check is exact at any ``n``.

Tables depend only on the world's geometry, so they are built once per process and shared by
every filter of that world (:func:`cached_table`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar

import torch

from mepfrnn.geometry import WorldTensors

T = TypeVar("T")

#: Most tables kept in the per-process cache before it is cleared.
MAX_CACHED_TABLES = 32

_CACHE: dict[tuple[object, ...], tuple[torch.Tensor, ...]] = {}


def geometry_key(tensors: WorldTensors) -> tuple[object, ...]:
    """What a table of a world depends on: size, obstacles, beacons and device."""
    return (
        tensors.width,
        tensors.height,
        tensors.blocked.cpu().numpy().tobytes(),
        tensors.beacons.cpu().numpy().tobytes(),
        str(tensors.device),
    )


def cached_table(
    key: tuple[object, ...], build: Callable[[], tuple[torch.Tensor, ...]]
) -> tuple[torch.Tensor, ...]:
    """``build()`` once per ``key`` in this process (tables take up to a second to build)."""
    if key not in _CACHE:
        if len(_CACHE) >= MAX_CACHED_TABLES:
            _CACHE.clear()
        _CACHE[key] = build()
    return _CACHE[key]


class FineGrid:
    """Fine cells of one world: flat cell index of positions, free mask and log-free table."""

    def __init__(self, tensors: WorldTensors, subdivisions: int) -> None:
        if subdivisions < 1:
            raise ValueError(f"subdivisions must be at least 1, got {subdivisions}")
        self.n = subdivisions
        self.width, self.height = tensors.width, tensors.height
        self.nx = tensors.width * subdivisions + 2
        self.ny = tensors.height * subdivisions + 2
        self.num_cells = self.nx * self.ny
        key = ("free", subdivisions, *geometry_key(tensors))
        self.free_cell, self.log_free = cached_table(key, lambda: _free_tables(tensors, self))
        self._buffers: dict[tuple[str, tuple[int, ...], str], Any] = {}

    def cell_index(
        self, x: torch.Tensor, y: torch.Tensor, out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Flat fine-cell index (long, same shape as x) of each position; outside -> margin."""
        buf = self._cell_buffers(x.shape, x.device)
        cx, cy = buf.cell_xy[0], buf.cell_xy[1]
        cx.copy_(torch.mul(x, float(self.n), out=buf.scratch[0]).add_(1.0))  # truncation, a
        cy.copy_(torch.mul(y, float(self.n), out=buf.scratch[1]).add_(1.0))  # floor once clamped
        cx.clamp_(0, self.nx - 1)
        cy.clamp_(0, self.ny - 1)
        return torch.add(cx, cy, alpha=self.nx, out=buf.cell if out is None else out)

    def cell_index_xy(self, xy: torch.Tensor) -> torch.Tensor:
        """:meth:`cell_index` of positions stacked as (2, ...) (fewer ops). The result is a
        reused buffer, valid until the next call with the same shape."""
        buf = self._cell_buffers(xy.shape[1:], xy.device)
        cxy = buf.cell_xy
        cxy.copy_(torch.mul(xy, float(self.n), out=buf.scratch).add_(1.0))
        cxy[0].clamp_(0, self.nx - 1)
        cxy[1].clamp_(0, self.ny - 1)
        return torch.add(cxy[0], cxy[1], alpha=self.nx, out=buf.cell)

    def cell_centres(self) -> tuple[torch.Tensor, torch.Tensor]:
        """x and y (float64, flat, CPU) of every fine cell's centre, margin included."""
        index = torch.arange(self.num_cells)
        size = 1.0 / self.n
        x = ((index % self.nx).double() - 0.5) * size
        y = ((index // self.nx).double() - 0.5) * size
        return x, y

    def _cell_buffers(self, shape: torch.Size, device: torch.device) -> _CellBuffers:
        return self.reused("cell", shape, device, lambda: _CellBuffers(tuple(shape), device))

    def reused(
        self, name: str, shape: torch.Size, device: torch.device, make: Callable[[], T]
    ) -> T:
        """The work buffers ``name`` of one query shape, made once by ``make`` and reused from
        step to step (allocation and even view creation cost like small ops in the hot path)."""
        key = (name, tuple(shape), str(device))
        found = self._buffers.get(key)
        if found is None:
            if len(self._buffers) > 16:
                self._buffers.clear()
            found = self._buffers[key] = make()
        return found


class _CellBuffers:
    """Buffers of the cell index for one query shape, reused from step to step."""

    def __init__(self, shape: tuple[int, ...], device: torch.device) -> None:
        self.scratch = torch.empty((2, *shape), device=device)
        self.cell_xy = torch.empty((2, *shape), dtype=torch.long, device=device)
        self.cell = torch.empty(shape, dtype=torch.long, device=device)


def subdivisions_for(tensors: WorldTensors, max_cells: int, most: int) -> int:
    """The most subdivisions (at most ``most``) whose grid has about ``max_cells`` cells."""
    fits = int(math.sqrt(max_cells / (tensors.width * tensors.height)))
    return max(1, min(most, fits))


def _free_tables(tensors: WorldTensors, grid: FineGrid) -> tuple[torch.Tensor, torch.Tensor]:
    n = grid.n
    blocked = torch.ones(grid.ny, grid.nx, dtype=torch.bool)
    fine = tensors.blocked.cpu().repeat_interleave(n, 0).repeat_interleave(n, 1)
    blocked[1:-1, 1:-1] = fine
    free = (~blocked).reshape(-1)
    log_free = torch.where(free, 0.0, -math.inf)
    return free.to(tensors.device), log_free.to(tensors.device)
