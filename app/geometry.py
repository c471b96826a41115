"""Meshes and transforms for drawing (numpy only): obstacle blocks, glyphs, headings.

Pure drawing geometry, vectorised; no localisation maths lives here.
"""

from __future__ import annotations

import numpy as np

# A flat arrowhead pointing along +x, unit length, centred on its centroid-ish point.
ARROW_VERTICES = np.array(
    [[0.55, 0.0, 0.0], [-0.45, 0.38, 0.0], [-0.2, 0.0, 0.0], [-0.45, -0.38, 0.0]],
    dtype=np.float32,
)
ARROW_FACES = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)

# An octahedron ("diamond") of unit radius, for beacons.
DIAMOND_VERTICES = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float32
)
DIAMOND_FACES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
    dtype=np.uint32,
)


def yaw_wxyz(heading: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) of rotations by ``heading`` about +z."""
    half = np.asarray(heading, dtype=np.float64) / 2.0
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def polyline_segments(xy: np.ndarray, z: float) -> np.ndarray:
    """Line segments (N - 1, 2, 3) joining consecutive points (N, 2) at height z; a single
    point gives one zero-length segment (viser needs at least one)."""
    xy = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
    if len(xy) == 1:
        xy = np.concatenate([xy, xy])
    points = np.concatenate([xy, np.full((len(xy), 1), z, dtype=np.float32)], axis=1)
    return np.stack([points[:-1], points[1:]], axis=1)


def rectangle_outline(width: float, height: float, z: float) -> np.ndarray:
    """The four border segments (4, 2, 3) of [0, width] x [0, height]."""
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height], [0, 0]], np.float32)
    return polyline_segments(corners, z)


def quad(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of quads (Q, 4, 3) with corners in counter-clockwise order."""
    n = len(vertices)
    base = (np.arange(n, dtype=np.uint32) * 4)[:, None]
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=0)
    return vertices.reshape(-1, 3).astype(np.float32), faces.astype(np.uint32)


def block_mesh(blocked: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of all obstacle cells as blocks of the given height: the top of every blocked
    cell and only the side walls that face free space or the outside (``blocked[iy, ix]``
    with ``iy`` from the bottom)."""
    iy, ix = np.nonzero(blocked)
    if len(ix) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    x0, y0 = ix.astype(np.float32), iy.astype(np.float32)
    x1, y1 = x0 + 1, y0 + 1
    h = np.full_like(x0, height)
    zero = np.zeros_like(x0)
    top = [(x0, y0, h), (x1, y0, h), (x1, y1, h), (x0, y1, h)]
    quads = [np.stack([np.stack(c, -1) for c in top], axis=1)]
    padded = np.pad(blocked, 1, constant_values=False)
    rows, cols = iy + 1, ix + 1
    # Each wall: where its neighbour is free, and its corners counter-clockwise seen from
    # outside (so the face normal points into the free cell).
    walls = [
        (~padded[rows - 1, cols], [(x0, y0), (x1, y0)]),  # south
        (~padded[rows + 1, cols], [(x1, y1), (x0, y1)]),  # north
        (~padded[rows, cols - 1], [(x0, y1), (x0, y0)]),  # west
        (~padded[rows, cols + 1], [(x1, y0), (x1, y1)]),  # east
    ]
    for is_open, ((ax, ay), (bx, by)) in walls:
        if is_open.any():
            corners = [(ax, ay, zero), (bx, by, zero), (bx, by, h), (ax, ay, h)]
            quads.append(np.stack([np.stack(c, -1)[is_open] for c in corners], axis=1))
    return quad(np.concatenate(quads, axis=0))


def grid_lines(width: int, height: int, z: float = 0.0) -> np.ndarray:
    """The unit grid of a ``width`` x ``height`` floor as line segments (N, 2, 3): one per
    integer x from 0 to ``width`` and one per integer y from 0 to ``height``."""
    xs = np.arange(width + 1, dtype=np.float32)
    ys = np.arange(height + 1, dtype=np.float32)
    vertical = np.stack(
        [np.stack([xs, np.zeros_like(xs)], 1), np.stack([xs, np.full_like(xs, height)], 1)], 1
    )
    horizontal = np.stack(
        [np.stack([np.zeros_like(ys), ys], 1), np.stack([np.full_like(ys, width), ys], 1)], 1
    )
    flat = np.concatenate([vertical, horizontal])
    return np.concatenate([flat, np.full((*flat.shape[:2], 1), z, np.float32)], -1)


def floor_mesh(width: float, height: float, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[[0, 0, z], [width, 0, z], [width, height, z], [0, height, z]]])
    return quad(corners.astype(np.float32))
