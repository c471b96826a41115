"""Vectorised geometry shared by the simulator and every filter: angles, free space, beacons."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to (-pi, pi], the project's one convention (``atan2``'s range):
    pi - ((pi - a) mod 2 pi)."""
    return math.pi - torch.remainder(math.pi - angle, TWO_PI)


def wrap_angle_(angle: torch.Tensor) -> torch.Tensor:
    """:func:`wrap_angle` in place (the filters' hot loops)."""
    return angle.neg_().add_(math.pi).remainder_(TWO_PI).neg_().add_(math.pi)


def circular_mean(angles: torch.Tensor, weights: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Weighted circular mean of angles along ``dim`` (weights need not be normalised)."""
    sin = (torch.sin(angles) * weights).sum(dim)
    cos = (torch.cos(angles) * weights).sum(dim)
    return torch.atan2(sin, cos)


def nearest_beacons(
    xy: torch.Tensor, beacons: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distances (..., k) from positions (..., 2) to the k nearest of ``beacons`` (M, 2),
    ascending, and those beacons' indices: h(x), the noise-free measurement (differentiable
    in ``xy``, which the sensor-weighted mePFRNN needs)."""
    dist = torch.linalg.vector_norm(xy[..., None, :] - beacons, dim=-1)  # (..., M)
    values, index = torch.topk(dist, k, dim=-1, largest=False, sorted=True)
    return values, index


@dataclass(frozen=True)
class WorldTensors:
    """A world's occupancy grid and beacons as tensors on one device.

    ``blocked[iy, ix]`` is True when the unit cell [ix, ix+1) x [iy, iy+1) is an obstacle, with
    ``iy`` counted from the bottom (y grows upwards). Everything outside the grid is blocked.
    """

    blocked: torch.Tensor  # (H, W) bool
    beacons: torch.Tensor  # (M, 2) float32
    free_cells: torch.Tensor  # (F, 2) long, (ix, iy) of every free cell
    width: int
    height: int

    @property
    def device(self) -> torch.device:
        return self.beacons.device

    def is_free(self, xy: torch.Tensor) -> torch.Tensor:
        """True where a position (..., 2) lies inside the world and not in an obstacle."""
        x, y = xy[..., 0], xy[..., 1]
        inside = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)
        ix = x.floor().long().clamp(0, self.width - 1)
        iy = y.floor().long().clamp(0, self.height - 1)
        return inside & ~self.blocked[iy, ix]

    def sample_free(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Positions (n, 2) drawn uniformly over free space (every free cell has unit area)."""
        pick = torch.randint(len(self.free_cells), (n,), generator=generator, device=self.device)
        offset = torch.rand((n, 2), generator=generator, device=self.device)
        corner = self.free_cells[pick].to(offset.dtype)
        # corner + offset can round up to corner + 1 in float32 (the next, maybe blocked, cell):
        # clamp to the largest float below it so every sample stays inside its free cell.
        return torch.minimum(corner + offset, torch.nextafter(corner + 1.0, corner))

    def nearest_beacons(self, xy: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Distances (..., k) to the k nearest beacons, ascending, and the beacons' indices."""
        return nearest_beacons(xy, self.beacons, k)

    def beacon_distances(self, xy: torch.Tensor, k: int) -> torch.Tensor:
        """Sorted distances (..., k) to the k nearest beacons: the noise-free measurement."""
        return self.nearest_beacons(xy, k)[0]
