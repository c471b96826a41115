"""Small computations that explain a filter step to a person (used by the lab's teaching views):
which beacons a measurement came from, how much each particle weighs (effective sample size,
weight histogram), and the likelihood of one measurement over the map.

Nothing here is needed to run a filter; it only reads the same state-space model
(:mod:`mepfrnn.ssm`) and world geometry the simulator and filters use.
"""

from __future__ import annotations

import numpy as np
import torch

from mepfrnn.filters.resampling import effective_sample_size
from mepfrnn.geometry import wrap_angle
from mepfrnn.ssm import LocalizationModel, RangeLikelihood, SimConfig
from mepfrnn.world import World


def measured_beacons(world: World, xy: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The beacons a measurement at position ``xy`` (2,) came from: their indices (k,) into
    ``world.beacons``, nearest first, and their true distances (k,). The simulator's i-th
    range is the i-th nearest beacon's distance plus noise, so the i-th measured range
    belongs to the i-th index returned."""
    tensors = world.tensors()
    point = torch.as_tensor(np.asarray(xy, dtype=np.float32)[:2])[None]
    distances, index = tensors.nearest_beacons(point, k)
    return index[0].numpy().astype(np.int64), distances[0].numpy().astype(np.float64)


def ess(weights: np.ndarray) -> float:
    """The effective sample size 1 / sum(w^2) of one cloud's normalised weights (K,): K for a
    uniform cloud, 1 when one particle holds all the weight."""
    w = torch.as_tensor(np.asarray(weights, dtype=np.float64))[None]
    return float(effective_sample_size(w / w.sum())[0])


#: Edges of the weight histogram in units of the uniform weight 1/K (log-spaced, plus 0).
WEIGHT_BINS = np.array([0.0, 0.01, 0.1, 0.5, 0.9, 1.1, 2.0, 5.0, 20.0, np.inf])


def weight_histogram(weights: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """How many particles (K,) weigh how much against uniform: counts per bin of ``K * w``
    (:data:`WEIGHT_BINS`) and the bins' labels ("<0.01", "0.9-1.1", ">20", ... in units of
    1/K). A uniform cloud is one bar at 1; a converged one has most particles near 0 and a
    few far above 1."""
    w = np.asarray(weights, dtype=np.float64)
    total = w.sum()
    relative = len(w) * w / total if total > 0 else np.ones_like(w)
    counts, _ = np.histogram(relative, bins=WEIGHT_BINS)
    labels = []
    for low, high in zip(WEIGHT_BINS[:-1], WEIGHT_BINS[1:], strict=True):
        if low == 0:
            labels.append(f"<{high:g}")
        elif np.isinf(high):
            labels.append(f">{low:g}")
        else:
            labels.append(f"{low:g}-{high:g}")
    return counts, labels


def likelihood_map(
    world: World, measurement: np.ndarray, likelihood: RangeLikelihood, per_cell: int = 4
) -> np.ndarray:
    """The likelihood of one measurement (k,) at the centres of a fine grid over the map,
    ``per_cell`` points per unit cell each way: an array (H * per_cell, W * per_cell), row 0
    at y = 0, scaled so its maximum is 1, and 0 in obstacles. A bright spot is where a
    particle would get a large weight from this measurement alone (twins of a symmetric map
    light up together)."""
    step = 1.0 / per_cell
    xs = (np.arange(world.width * per_cell) + 0.5) * step
    ys = (np.arange(world.height * per_cell) + 0.5) * step
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    tensors = world.tensors()
    points = torch.as_tensor(grid, dtype=torch.float32)
    y = torch.as_tensor(np.asarray(measurement, dtype=np.float32))
    predicted = tensors.beacon_distances(points, len(y))
    log = likelihood.log_weight_((predicted - y).square().sum(-1))
    log = torch.where(tensors.is_free(points), log, torch.tensor(-torch.inf))
    value = torch.exp(log - log.max()).numpy()
    return value.reshape(len(ys), len(xs))


def kidnap_pose(
    world: World, seed: int, away_from: np.ndarray, min_distance: float = 3.0
) -> np.ndarray:
    """Where a kidnapped object is put: a pose (3,) uniform over free space with uniform
    heading, reproducible from ``seed``, at least ``min_distance`` from ``away_from`` (2,)
    when the map allows it (else the farthest of the candidates drawn)."""
    tensors = world.tensors()
    generator = torch.Generator().manual_seed(int(seed))
    xy = tensors.sample_free(64, generator).numpy().astype(np.float64)
    heading = float(torch.rand((), generator=generator)) * 2 * np.pi - np.pi
    distance = np.linalg.norm(xy - np.asarray(away_from, dtype=np.float64)[:2], axis=1)
    far = np.nonzero(distance >= min_distance)[0]
    pick = int(far[0]) if len(far) else int(np.argmax(distance))
    return np.array([xy[pick, 0], xy[pick, 1], heading])


def commanded_step(
    world: World, sim: SimConfig, pose: np.ndarray, turn: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step driven by hand: the object turns by ``turn`` (radians) and moves ``sim.speed``
    along its new heading, or stays put when that move would end in an obstacle or outside
    the world (it bumps, and its heading still turns). Returns the new pose (3,), the motion
    the filters get (dx, dy, dheading) (3,) and the measurement there (k,), whose noise is
    drawn from ``seed`` as the simulator draws it."""
    tensors = world.tensors()
    model = LocalizationModel(tensors, sim)
    x, y, heading = (float(v) for v in pose[:3])
    new_heading = float(wrap_angle(torch.tensor(heading + float(turn))))
    target = torch.tensor(
        [[x + sim.speed * np.cos(new_heading), y + sim.speed * np.sin(new_heading)]],
        dtype=torch.float32,
    )
    if not bool(tensors.is_free(target)[0]):
        target = torch.tensor([[x, y]], dtype=torch.float32)
    generator = torch.Generator().manual_seed(int(seed))
    measurement = model.observe(model.ranges(target), generator)[0].numpy()
    new_xy = target[0].numpy().astype(np.float64)
    motion = np.array(
        [new_xy[0] - x, new_xy[1] - y, float(wrap_angle(torch.tensor(new_heading - heading)))]
    )
    return np.array([new_xy[0], new_xy[1], new_heading]), motion, measurement.astype(np.float64)


__all__ = [
    "WEIGHT_BINS",
    "commanded_step",
    "ess",
    "kidnap_pose",
    "likelihood_map",
    "measured_beacons",
    "weight_histogram",
]
