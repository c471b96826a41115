"""Modes of weighted particle clouds and how ambiguous a cloud is.

Clustering method (*density-led leader clustering*, vectorised over clouds and particles):

1. Each particle's density is (approximately) the weight mass within ``radius`` of it:
   positions are binned on a grid of cell side ``radius / 2`` and the cells whose centres lie
   within ``radius`` are summed (a disc convolution), so the cost is linear in K.
2. Repeatedly, in every cloud at once, the unassigned particle of highest density becomes a
   mode centre and takes every unassigned particle within ``radius`` of it; this stops when all
   particles are assigned or after ``max_modes`` centres (the left-over particles then join their
   nearest centre). Every mode is so a disc of radius ``radius`` around a density peak: one
   compact cloud is one mode, two clouds farther apart than ``2 * radius`` are two modes, and a
   cloud spread over the whole world breaks into many light modes (high ambiguity).
3. Per mode: weight mass, weighted mean position, circular mean heading, spread (the weighted
   RMS distance of its particles to its mean position) and particle count; modes are sorted by
   mass, heaviest first, and the particle -> mode assignment uses the sorted indices.

The loop in step 2 is over modes (at most ``max_modes``), never over particles or clouds.
Ambiguity figures: the mass outside the heaviest mode (0 when one mode holds everything) and the
entropy over the mode masses in nats (``exp(entropy)`` is the effective number of modes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from pydantic import BaseModel

from mepfrnn.errors import MepfrnnError

DEFAULT_RADIUS = 1.0
DEFAULT_MAX_MODES = 16
_BLOCK_ELEMENTS = 1 << 24  # histogram cells per density block


class ModeInfo(BaseModel):
    """One mode of one cloud, for tables and labels."""

    mass: float
    x: float
    y: float
    heading: float
    spread: float
    particles: int


@dataclass(frozen=True)
class Modes:
    """Modes of clouds with leading shape ``L`` (e.g. (B,) or (B, T)), M = ``max_modes`` slots.

    Slots past ``num_modes`` are empty: mass 0, count 0, mean and spread NaN."""

    mass: torch.Tensor  # (*L, M), sorted descending
    mean: torch.Tensor  # (*L, M, 3) x, y, heading
    spread: torch.Tensor  # (*L, M)
    count: torch.Tensor  # (*L, M) long
    num_modes: torch.Tensor  # (*L,) long
    assignment: torch.Tensor  # (*L, K) long, the mode of each particle

    def summary(self, index: tuple[int, ...] | int = ()) -> list[ModeInfo]:
        """The non-empty modes of one cloud (``index`` into the leading shape), heaviest first."""
        index = (index,) if isinstance(index, int) else index
        n = int(self.num_modes[index])
        mass, mean = self.mass[index][:n].tolist(), self.mean[index][:n].tolist()
        spread, count = self.spread[index][:n].tolist(), self.count[index][:n].tolist()
        return [
            ModeInfo(mass=m, x=p[0], y=p[1], heading=p[2], spread=s, particles=c)
            for m, p, s, c in zip(mass, mean, spread, count, strict=True)
        ]


@dataclass(frozen=True)
class Ambiguity:
    """Ambiguity figures per cloud, leading shape ``L``."""

    outside_mass: torch.Tensor  # (*L,) mass outside the heaviest mode, in [0, 1)
    entropy: torch.Tensor  # (*L,) entropy over mode masses, nats
    effective_modes: torch.Tensor  # (*L,) exp(entropy), >= 1
    num_modes: torch.Tensor  # (*L,) long


def _check(
    particles: torch.Tensor, weights: torch.Tensor | None, radius: float, max_modes: int
) -> torch.Tensor:
    if particles.dim() < 2 or particles.shape[-1] != 3 or particles.shape[-2] == 0:
        raise MepfrnnError(f"particles must have shape (..., K, 3), got {tuple(particles.shape)}")
    if not bool(torch.isfinite(particles).all()):
        raise MepfrnnError("particle poses must be finite")
    if not (radius > 0 and math.isfinite(radius)):
        raise MepfrnnError(f"mode radius must be a positive number, got {radius}")
    if max_modes < 1:
        raise MepfrnnError(f"max_modes must be at least 1, got {max_modes}")
    if weights is None:
        return torch.full(particles.shape[:-1], 1.0, device=particles.device)
    if weights.shape != particles.shape[:-1]:
        raise MepfrnnError(
            f"weights shape {tuple(weights.shape)} does not match particles "
            f"{tuple(particles.shape)}"
        )
    if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
        raise MepfrnnError("particle weights must be finite and non-negative")
    return weights.float()


def _normalise(weights: torch.Tensor) -> torch.Tensor:
    total = weights.sum(-1, keepdim=True)
    uniform = torch.full_like(weights, 1.0 / weights.shape[-1])
    return torch.where(total > 0, weights / total.clamp_min(1e-30), uniform)


def _density(xy: torch.Tensor, w: torch.Tensor, radius: float) -> torch.Tensor:
    """Approximate weight mass within ``radius`` of each particle, (N, K): particles are binned
    on a grid of cell side ``radius / 2`` (coarser if the clouds span a huge extent) and each
    particle gets the mass of the cells whose centres lie within ``radius`` of its cell's centre.
    Cost O(N K + N G), not O(N K^2); used only to pick mode centres."""
    n, k = w.shape
    lo = xy.reshape(-1, 2).amin(0)
    extent = float((xy.reshape(-1, 2).amax(0) - lo).max())
    side = max(radius / 2.0, extent / 1024.0)
    # Anchor the grid on the lattice of side ``side``, not on this batch's corner, so that a
    # cloud's density (and so its modes) does not depend on the other clouds in the batch.
    lo = (lo / side).floor() * side
    cells = ((xy - lo) / side).floor().long()  # (N, K, 2)
    gx, gy = (int(v) + 1 for v in cells.reshape(-1, 2).amax(0))
    reach = int(math.floor(radius / side))
    offsets = torch.arange(-reach, reach + 1, device=xy.device, dtype=torch.float32)
    disc = (offsets[:, None] ** 2 + offsets[None, :] ** 2) * side**2 <= radius**2 + 1e-9
    kernel = disc.float()[None, None]  # (1, 1, 2R+1, 2R+1)
    flat = cells[..., 0] * gy + cells[..., 1]  # (N, K)
    block = max(1, _BLOCK_ELEMENTS // (gx * gy))
    parts = []
    for start in range(0, n, block):
        f, ww = flat[start : start + block], w[start : start + block]
        hist = torch.zeros(len(f), gx * gy, device=xy.device).scatter_add_(1, f, ww)
        smooth = torch.nn.functional.conv2d(hist.view(-1, 1, gx, gy), kernel, padding=reach)
        parts.append(smooth.view(len(f), gx * gy).gather(1, f))
    return torch.cat(parts)


def thin(
    particles: torch.Tensor, weights: torch.Tensor | None, size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """At most ``size`` equally weighted particles per cloud: clouds (..., K, 3) with weights
    (..., K) of K > ``size`` are resampled systematically with the fixed offset 1/2 (no random
    numbers, so the same cloud always thins the same way). Any region's weight mass is kept to
    within 1/``size``; find_modes on the thinned clouds costs a fraction of the full ones (the
    lab's live figures for a PF of 100 000 particles)."""
    particles = torch.as_tensor(particles)
    weights = _check(particles, weights, DEFAULT_RADIUS, DEFAULT_MAX_MODES)
    lead, k = weights.shape[:-1], weights.shape[-1]
    n = math.prod(lead)
    if size < 1:
        raise MepfrnnError(f"a thinned cloud needs at least 1 particle, not {size}")
    if k <= size:
        return particles, weights
    cdf = _normalise(weights.reshape(n, k)).cumsum(-1)
    u = ((torch.arange(size, device=cdf.device) + 0.5) / size).expand(n, size).contiguous()
    picks = torch.searchsorted(cdf, u.to(cdf.dtype)).clamp_max(k - 1)  # (N, size)
    thinned = particles.reshape(n, k, 3).gather(1, picks[..., None].expand(n, size, 3))
    equal = torch.full((*lead, size), 1.0 / size, device=cdf.device)
    return thinned.reshape(*lead, size, 3), equal


def find_modes(
    particles: torch.Tensor,
    weights: torch.Tensor | None = None,
    radius: float = DEFAULT_RADIUS,
    max_modes: int = DEFAULT_MAX_MODES,
) -> Modes:
    """Modes of clouds ``particles`` (..., K, 3) with ``weights`` (..., K) (normalised here;
    None = equal). See the module docstring for the method."""
    particles = torch.as_tensor(particles)
    weights = _check(particles, weights, radius, max_modes)
    lead, k = particles.shape[:-2], particles.shape[-2]
    poses = particles.reshape(-1, k, 3).float()
    w = _normalise(weights.reshape(-1, k))
    n, device = poses.shape[0], poses.device
    xy = poses[..., :2]
    rows = torch.arange(n, device=device)

    density = _density(xy, w, radius)
    assignment = torch.full((n, k), -1, dtype=torch.long, device=device)
    centres = torch.full((n, max_modes, 2), float("inf"), device=device)
    for m in range(max_modes):
        free = assignment < 0
        if not bool(free.any()):
            break
        leader = torch.where(free, density, torch.tensor(-1.0, device=device)).argmax(-1)
        centre = xy[rows, leader]  # (N, 2)
        active = free.any(-1)
        centres[:, m] = torch.where(active[:, None], centre, centres[:, m])
        near = ((xy - centre[:, None]) ** 2).sum(-1) < radius**2
        take = free & near & active[:, None]  # the leader itself is always near
        assignment = torch.where(take, torch.full_like(assignment, m), assignment)
    left = assignment < 0
    if bool(left.any()):
        to_centres = torch.linalg.vector_norm(xy[:, :, None] - centres[:, None], dim=-1)
        nearest = to_centres.argmin(-1)  # unused slots are at infinity
        assignment = torch.where(left, nearest, assignment)

    slots = max_modes
    mass = torch.zeros(n, slots, device=device).scatter_add_(1, assignment, w)
    count = torch.zeros(n, slots, dtype=torch.long, device=device).scatter_add_(
        1, assignment, torch.ones_like(assignment)
    )
    idx2 = assignment[..., None].expand(n, k, 2)
    sums = torch.zeros(n, slots, 2, device=device).scatter_add_(1, idx2, w[..., None] * xy)
    safe = mass.clamp_min(1e-30)[..., None]
    mean_xy = sums / safe
    sin = torch.zeros(n, slots, device=device).scatter_add_(1, assignment, w * poses[..., 2].sin())
    cos = torch.zeros(n, slots, device=device).scatter_add_(1, assignment, w * poses[..., 2].cos())
    heading = torch.atan2(sin, cos)
    sq = ((xy - mean_xy.gather(1, idx2)) ** 2).sum(-1)  # (N, K)
    spread = (
        torch.zeros(n, slots, device=device).scatter_add_(1, assignment, w * sq) / safe[..., 0]
    ).sqrt()
    # A mode of zero-weight particles has no weighted mean: use its plain mean.
    plain = torch.zeros(n, slots, 2, device=device).scatter_add_(1, idx2, xy)
    plain = plain / count.clamp_min(1)[..., None]
    mean_xy = torch.where((mass > 0)[..., None], mean_xy, plain)

    present = count > 0
    key = torch.where(present, mass, torch.tensor(-1.0, device=device))
    order = torch.sort(key, dim=-1, descending=True, stable=True).indices  # new slot -> old slot
    rank = torch.empty_like(order).scatter_(
        1, order, torch.arange(slots, device=device).expand(n, slots).contiguous()
    )
    mean = torch.cat([mean_xy, heading[..., None]], -1).gather(
        1, order[..., None].expand(n, slots, 3)
    )
    mass, count = mass.gather(1, order), count.gather(1, order)
    spread = spread.gather(1, order)
    empty = count == 0
    nan = torch.tensor(float("nan"), device=device)
    mean = torch.where(empty[..., None], nan, mean)
    spread = torch.where(empty, nan, spread)
    return Modes(
        mass=mass.reshape(*lead, slots),
        mean=mean.reshape(*lead, slots, 3),
        spread=spread.reshape(*lead, slots),
        count=count.reshape(*lead, slots),
        num_modes=(~empty).sum(-1).reshape(lead),
        assignment=rank.gather(1, assignment).reshape(*lead, k),
    )


def mode_ambiguity(modes: Modes) -> Ambiguity:
    """Mass outside the heaviest mode and entropy over modes, from computed modes."""
    mass = modes.mass
    p = mass / mass.sum(-1, keepdim=True).clamp_min(1e-30)
    entropy = -(p * p.clamp_min(1e-30).log()).sum(-1)
    entropy = entropy.clamp_min(0.0)
    return Ambiguity(
        outside_mass=(1.0 - p[..., 0]).clamp_min(0.0),
        entropy=entropy,
        effective_modes=entropy.exp(),
        num_modes=modes.num_modes,
    )


def ambiguity(
    particles: torch.Tensor | None,
    weights: torch.Tensor | None = None,
    radius: float = DEFAULT_RADIUS,
    max_modes: int = DEFAULT_MAX_MODES,
) -> Ambiguity | None:
    """Ambiguity of clouds (..., K, 3); None for a filter without particles (particles None).

    For an ambiguity-against-time plot pass the (B, T, K, 3) particles of ``Filter.run(...,
    keep_particles=True)``: the figures come back as (B, T)."""
    if particles is None:
        return None
    return mode_ambiguity(find_modes(particles, weights, radius, max_modes))


__all__ = ["ModeInfo", "Modes", "Ambiguity", "find_modes", "mode_ambiguity", "ambiguity"]
