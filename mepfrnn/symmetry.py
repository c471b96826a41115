"""Symmetries of a world and the twin poses they give: look-alike places a filter can settle on.

A *symmetry* is a rigid motion of the plane ``p -> M p + t`` (``M`` a 2x2 orthogonal matrix)
that maps the world's obstacles and beacons onto themselves. It acts on poses (x, y, heading):
the position moves by the motion and the heading direction is rotated (or mirrored) by ``M``.

Two kinds are reported, in one list (identity first, then exact, then local):

* **exact** -- the motion maps the world rectangle onto itself, every cell onto a cell of the
  same kind (free/blocked), and the beacons onto the beacons (as a multiset, within ``tol``).
  Candidates: the rotations by 0/90/180/270 degrees about the world centre and the reflections
  about its vertical and horizontal axes and (square worlds) its two diagonals. The exact ones
  form a group (a subgroup of D4, or D2 for non-square worlds).
* **local** -- for tiled worlds. No translation maps a bounded world onto itself, so a motion
  is a local symmetry when it matches obstacles and beacons *wherever both a point and its image
  lie in the world* (the overlap of the world and its image), in both directions. Candidates:
  first the translation periods ``px`` (the smallest divisor of the width, below the width, for
  which the shift by ``(px, 0)`` is local; likewise ``py``), then every composition "point-group
  candidate, then shift by ``(i px, j py)``" with a non-zero shift inside the world. This yields
  the shifts by the motif period and the rotations/reflections about the other motif centres.
  A motion that does not map cell centres onto cell centres (within ``tol``) is never a symmetry.

Twins of a pose are its images under every non-identity symmetry, kept only when they lie in
free space and do not coincide with the pose itself (an exact twin always lies in free space; a
local twin may fall outside the world or into a wall of another tile). Noise-free measurements
(distances to the nearest beacons) of a pose and of an exact twin are equal; for a local twin
they are equal when the nearest beacons of both lie in the overlap (away from the world edge).
Note the simulator's motion input (dx, dy) is in world coordinates: it is the same for a pose
and its translated twin, but a rotated/mirrored twin would need rotated motions, so those twins
only look alike instantaneously.

Obstacles are a discrete grid and are compared cell by cell (no tolerance); ``tol`` applies to
beacon positions and to cell-centre alignment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict

from mepfrnn.errors import MepfrnnError
from mepfrnn.geometry import wrap_angle
from mepfrnn.world import World

SymmetryKind = Literal["exact", "local"]

Matrix = tuple[tuple[float, float], tuple[float, float]]


class Symmetry(BaseModel):
    """A rigid motion ``p -> matrix @ p + translation`` of the plane that maps a world onto
    itself, exactly or locally (see the module docstring)."""

    model_config = ConfigDict(frozen=True)

    name: str
    matrix: Matrix
    translation: tuple[float, float]
    kind: SymmetryKind = "exact"

    @property
    def is_reflection(self) -> bool:
        """True when the motion mirrors (determinant -1): headings are flipped."""
        (a, b), (c, d) = self.matrix
        return a * d - b * c < 0

    @property
    def is_identity(self) -> bool:
        return self.matrix == ((1.0, 0.0), (0.0, 1.0)) and self.translation == (0.0, 0.0)

    def apply(self, poses: torch.Tensor) -> torch.Tensor:
        """The images (..., 3) of poses (..., 3) under this motion."""
        return apply_symmetries([self], poses)[..., 0, :]


@dataclass(frozen=True)
class Twins:
    """Twin poses of a batch of poses (..., 3) under the S non-identity symmetries of a world.

    ``poses[..., s, :]`` is the image under ``names[s]``; it is NaN where ``valid`` is False
    (the image lies in an obstacle or outside the world, or coincides with the pose).
    ``gap[..., s]`` is the largest difference between the noise-free measurements (distances
    to the k nearest beacons) of the twin and of the pose: 0 (up to rounding) for exact twins,
    and for local twins whose nearest beacons all lie in the overlap; NaN where invalid."""

    poses: torch.Tensor  # (..., S, 3)
    valid: torch.Tensor  # (..., S) bool
    gap: torch.Tensor  # (..., S)
    names: list[str]  # (S,)
    kinds: list[SymmetryKind]  # (S,)


# --- candidates -----------------------------------------------------------------------------


def _point_group(world: World) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Rotations/reflections about the world centre as (name, M, t) with p -> M p + t."""
    c = np.array([world.width / 2.0, world.height / 2.0])
    mats = {
        "identity": ((1, 0), (0, 1)),
        "rot90": ((0, -1), (1, 0)),
        "rot180": ((-1, 0), (0, -1)),
        "rot270": ((0, 1), (-1, 0)),
        "mirror-v": ((-1, 0), (0, 1)),  # about the vertical axis x = cx
        "mirror-h": ((1, 0), (0, -1)),  # about the horizontal axis y = cy
        "mirror-d": ((0, 1), (1, 0)),  # about the diagonal y - cy = x - cx
        "mirror-a": ((0, -1), (-1, 0)),  # about the anti-diagonal y - cy = -(x - cx)
    }
    out = []
    for name, m in mats.items():
        matrix = np.array(m, dtype=np.float64)
        out.append((name, matrix, c - matrix @ c))
    return out


def _maps_rect_onto_itself(world: World, matrix: np.ndarray, t: np.ndarray, tol: float) -> bool:
    corners = np.array(
        [[0, 0], [world.width, 0], [0, world.height], [world.width, world.height]], float
    )
    images = corners @ matrix.T + t
    return bool((np.abs(images[:, None] - corners[None]).max(-1) < tol).any(1).all())


class _Checker:
    """Vectorised check of candidate motions against a world's cells and beacons."""

    def __init__(self, world: World, tol: float) -> None:
        self.world, self.tol = world, tol
        self.blocked = world.blocked
        iy, ix = np.mgrid[0 : world.height, 0 : world.width]
        self.cells = np.stack([ix.ravel() + 0.5, iy.ravel() + 0.5], 1)  # (N, 2)
        self.cell_blocked = self.blocked[iy.ravel(), ix.ravel()]
        self.beacons = np.asarray(world.beacons, dtype=np.float64).reshape(-1, 2)
        self.self_count = self._count(self.beacons[None])[0]  # (M,)

    def _inside(self, xy: np.ndarray) -> np.ndarray:
        w, h, tol = self.world.width, self.world.height, self.tol
        x, y = xy[..., 0], xy[..., 1]
        return (x >= -tol) & (x <= w + tol) & (y >= -tol) & (y <= h + tol)

    def _count(self, points: np.ndarray) -> np.ndarray:
        """Beacons within tol of each point (C, M, 2) -> (C, M)."""
        dist = np.linalg.norm(points[:, :, None, :] - self.beacons[None, None], axis=-1)
        return (dist < self.tol).sum(-1)

    def _beacons_one_way(self, mats: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """Per candidate (C,): every beacon's image inside the world lands on as many beacons
        as the beacon itself does (forward direction only)."""
        b_images = np.einsum("cij,mj->cmi", mats, self.beacons) + ts[:, None]  # (C, M, 2)
        b_inside = self._inside(b_images)
        counts = self._count(b_images)
        return ((counts == self.self_count[None]) | ~b_inside).all(1)

    def _cells_one_way(self, mats: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ok, overlap) per candidate: cell centres map onto cell centres of the same kind
        wherever the image lies inside the world (forward direction only)."""
        images = np.einsum("cij,nj->cni", mats, self.cells) + ts[:, None]  # (C, N, 2)
        floor = np.floor(images)
        aligned = np.abs(images - floor - 0.5).max(-1) < self.tol  # (C, N)
        inside = (
            (floor[..., 0] >= 0)
            & (floor[..., 0] < self.world.width)
            & (floor[..., 1] >= 0)
            & (floor[..., 1] < self.world.height)
        )
        ix = np.clip(floor[..., 0], 0, self.world.width - 1).astype(int)
        iy = np.clip(floor[..., 1], 0, self.world.height - 1).astype(int)
        same = self.blocked[iy, ix] == self.cell_blocked[None]
        return (aligned.all(1)) & (same | ~inside).all(1), inside.sum(1)

    def check(self, mats: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """True per candidate (C,) when it matches cells and beacons on the overlap, both ways,
        and the overlap holds at least one cell.

        Beacons are checked first (M points, cheap) and cells (every cell of the world) only
        for the candidates that pass, in chunks of a few million points, so a 1000 x 1000
        world without symmetry is rejected in well under a second and memory stays bounded."""
        ok = np.zeros(len(mats), dtype=bool)
        if len(mats) == 0:
            return ok
        inv_m = np.transpose(mats, (0, 2, 1))
        inv_t = -np.einsum("cij,cj->ci", inv_m, ts)
        chunk = max(1, (1 << 21) // max(len(self.beacons) ** 2, len(self.cells)))
        for start in range(0, len(mats), chunk):
            part = slice(start, start + chunk)
            ok[part] = self._beacons_one_way(mats[part], ts[part])
            ok[part] &= self._beacons_one_way(inv_m[part], inv_t[part])
        for start in range(0, len(mats), chunk):
            index = np.flatnonzero(ok[start : start + chunk]) + start
            if len(index) == 0:
                continue
            ok_fwd, overlap = self._cells_one_way(mats[index], ts[index])
            ok_inv, _ = self._cells_one_way(inv_m[index], inv_t[index])
            ok[index] = ok_fwd & ok_inv & (overlap > 0)
        return ok


def _divisors_below(n: int) -> list[int]:
    return [p for p in range(1, n) if n % p == 0]


def _period(checker: _Checker, size: int, axis: int) -> int | None:
    """The smallest divisor p of ``size`` (p < size) whose shift along ``axis`` is local."""
    periods = _divisors_below(size)
    if not periods:
        return None
    ts = np.zeros((len(periods), 2))
    ts[:, axis] = periods
    mats = np.repeat(np.eye(2)[None], len(periods), 0)
    ok = checker.check(mats, ts)
    return periods[int(np.argmax(ok))] if ok.any() else None


def _fmt(v: float) -> str:
    return f"{v:g}"


def _compute_symmetries(world: World, tol: float, local: bool = True) -> list[Symmetry]:
    checker = _Checker(world, tol)
    group = _point_group(world)
    result: list[Symmetry] = []
    for name, matrix, t in group:
        if not _maps_rect_onto_itself(world, matrix, t, tol):
            continue
        if name == "identity" or checker.check(matrix[None], t[None])[0]:
            result.append(_symmetry(name, matrix, t, "exact"))
    if not local:
        return result

    px = _period(checker, world.width, 0)
    py = _period(checker, world.height, 1)
    if px is None and py is None:
        return result
    ni = world.width // px - 1 if px else 0
    nj = world.height // py - 1 if py else 0
    shifts = [
        (i * (px or 0), j * (py or 0))
        for i in range(-ni, ni + 1)
        for j in range(-nj, nj + 1)
        if (i, j) != (0, 0)
    ]
    names, mats, ts = [], [], []
    for g_name, matrix, t in group:
        for sx, sy in shifts:
            shift = f"shift({_fmt(sx)},{_fmt(sy)})"
            names.append(shift if g_name == "identity" else f"{g_name}+{shift}")
            mats.append(matrix)
            ts.append(t + np.array([sx, sy], dtype=np.float64))
    ok = checker.check(np.stack(mats), np.stack(ts))
    result += [
        _symmetry(n, m, t, "local")
        for n, m, t, good in zip(names, mats, ts, ok, strict=True)
        if good
    ]
    return result


def _symmetry(name: str, matrix: np.ndarray, t: np.ndarray, kind: SymmetryKind) -> Symmetry:
    m = tuple(tuple(float(v) + 0.0 for v in row) for row in matrix)
    return Symmetry(
        name=name,
        matrix=m,  # type: ignore[arg-type]
        translation=(float(t[0]) + 0.0, float(t[1]) + 0.0),
        kind=kind,
    )


_CACHE: dict[tuple[str, float, bool], list[Symmetry]] = {}


def world_symmetries(world: World, tol: float = 1e-6, *, local: bool = True) -> list[Symmetry]:
    """Exact then local symmetries of ``world`` (identity first); cached per geometry.

    ``local=False`` skips the local search, whose cost grows with the number of motif
    translations (seconds on a 40x40 tiled world): the exact group alone is cheap on any map."""
    if not (tol > 0 and math.isfinite(tol)):
        raise MepfrnnError(f"symmetry tolerance must be a positive number, got {tol}")
    key = (world.fingerprint(), float(tol), bool(local))
    if key not in _CACHE:
        _CACHE[key] = _compute_symmetries(world, tol, local)
    return list(_CACHE[key])


# --- acting on poses -------------------------------------------------------------------------


def symmetry_tensors(
    symmetries: list[Symmetry], device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Matrices (S, 2, 2), translations (S, 2), determinants (S,) and the angle of each matrix's
    first column (S,): the heading maps as ``det * h + angle``."""
    mats = torch.tensor([s.matrix for s in symmetries], dtype=torch.float32, device=device)
    ts = torch.tensor([s.translation for s in symmetries], dtype=torch.float32, device=device)
    det = torch.linalg.det(mats).round()
    angle = torch.atan2(mats[:, 1, 0], mats[:, 0, 0])
    return mats.reshape(-1, 2, 2), ts.reshape(-1, 2), det, angle


def apply_symmetries(symmetries: list[Symmetry], poses: torch.Tensor) -> torch.Tensor:
    """Images (..., S, 3) of poses (..., 3) under each of the S symmetries (headings wrapped)."""
    poses = torch.as_tensor(poses, dtype=torch.float32)
    if poses.shape[-1] != 3:
        raise MepfrnnError(f"poses must have shape (..., 3), got {tuple(poses.shape)}")
    mats, ts, det, angle = symmetry_tensors(symmetries, poses.device)
    xy = torch.einsum("sij,...j->...si", mats, poses[..., :2]) + ts
    heading = wrap_angle(det * poses[..., 2, None] + angle)
    return torch.cat([xy, heading[..., None]], -1)


def twin_poses(
    world: World,
    poses: torch.Tensor,
    symmetries: list[Symmetry] | None = None,
    *,
    min_distance: float = 1e-3,
    num_beacons: int = 5,
    max_gap: float | None = None,
    unique: bool = False,
) -> Twins:
    """Twins (..., S, 3) of poses (..., 3) under the non-identity symmetries of ``world``.

    A twin is valid when it lies in free space and its position is at least ``min_distance``
    from the pose's; with ``max_gap`` also when its noise-free measurements over the
    ``num_beacons`` nearest beacons differ from the pose's by at most ``max_gap``. With
    ``unique`` a twin whose position coincides with an earlier valid twin of the same pose is
    marked invalid too (costs (..., S, S); meant for a few poses, e.g. the app's ghosts)."""
    symmetries = world_symmetries(world) if symmetries is None else symmetries
    others = [s for s in symmetries if not s.is_identity]
    poses = torch.as_tensor(poses, dtype=torch.float32)
    if not 0 < num_beacons <= len(world.beacons):
        raise MepfrnnError(
            f"num_beacons must be between 1 and the world's {len(world.beacons)} beacons, "
            f"got {num_beacons}"
        )
    if not others:
        shape = (*poses.shape[:-1], 0)
        empty = poses.new_zeros(shape)
        return Twins(empty[..., None].expand(*shape, 3), empty.bool(), empty, [], [])
    tensors = world.tensors(poses.device)
    images = apply_symmetries(others, poses)
    free = tensors.is_free(images[..., :2])
    apart = torch.linalg.vector_norm(images[..., :2] - poses[..., None, :2], dim=-1)
    gap = (
        (
            tensors.beacon_distances(images[..., :2], num_beacons)
            - tensors.beacon_distances(poses[..., None, :2], num_beacons)
        )
        .abs()
        .amax(-1)
    )
    valid = free & (apart >= min_distance)
    if max_gap is not None:
        valid = valid & (gap <= max_gap)
    if unique:
        pair = torch.cdist(images[..., :2], images[..., :2]) < min_distance  # (..., S, S)
        n = len(others)
        earlier = torch.ones(n, n, dtype=torch.bool, device=poses.device).tril(-1)
        dup = (pair & earlier & valid[..., None, :]).any(-1)  # same as a valid earlier twin
        valid = valid & ~dup
    nan = torch.tensor(float("nan"), device=poses.device)
    images = torch.where(valid[..., None], images, nan)
    gap = torch.where(valid, gap, nan)
    return Twins(images, valid, gap, [s.name for s in others], [s.kind for s in others])


__all__ = [
    "Symmetry",
    "Twins",
    "world_symmetries",
    "apply_symmetries",
    "symmetry_tensors",
    "twin_poses",
]
