"""The paper's trajectory simulator, vectorised over trajectories: it draws from the one
state-space model of :mod:`mepfrnn.ssm` (which the PF and MKF weight with too).

Each step the heading is perturbed by 2*pi*U[-0.01, 0.01], the object moves with speed
u + U[-0.02, 0.02] along it, and when the new position would be blocked (obstacle or outside the
world) a fresh uniform heading is drawn for the still-blocked trajectories, up to
``max_retries`` times. A trajectory that finds no free step in that many tries stays where it is
for that step (zero displacement, heading set to the last one drawn), so positions are never
blocked. The measurement after each step is the sorted distances to the k nearest beacons plus
U[-noise, noise] each; the motion input is the true displacement (dx, dy, dheading) with the
heading change wrapped to (-pi, pi].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.geometry import TWO_PI, wrap_angle
from mepfrnn.memory import check_fits
from mepfrnn.ssm import LocalizationModel, SimConfig
from mepfrnn.world import World


@dataclass
class Trajectories:
    """A batch of simulated trajectories, batch-first.

    ``states[:, t]`` is the pose after step t (t = 0..T-1); ``motions[:, t]`` is the displacement
    that led to it from the previous pose (``starts`` for t = 0); ``measurements[:, t]`` is taken
    at ``states[:, t]``. ``collided[:, t]`` marks steps where a fresh heading was drawn.
    """

    starts: torch.Tensor  # (B, 3)
    states: torch.Tensor  # (B, T, 3)
    motions: torch.Tensor  # (B, T, 3)
    measurements: torch.Tensor  # (B, T, k)
    collided: torch.Tensor  # (B, T) bool

    def __len__(self) -> int:
        return self.states.shape[0]

    def subset(self, index: slice | torch.Tensor) -> Trajectories:
        return Trajectories(
            self.starts[index],
            self.states[index],
            self.motions[index],
            self.measurements[index],
            self.collided[index],
        )

    def to(self, device: torch.device | str) -> Trajectories:
        return Trajectories(
            self.starts.to(device),
            self.states.to(device),
            self.motions.to(device),
            self.measurements.to(device),
            self.collided.to(device),
        )


def _check_world(world: World, config: SimConfig) -> None:
    if len(world.beacons) < config.num_beacons:
        raise MepfrnnError(
            f"world '{world.name}' has {len(world.beacons)} beacons, fewer than the "
            f"{config.num_beacons} nearest ones the measurement needs"
        )


def simulate(
    world: World,
    num_trajectories: int,
    config: SimConfig | None = None,
    seed: int = 0,
    start: torch.Tensor | None = None,
    device: torch.device | str = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> Trajectories:
    """Simulate ``num_trajectories`` trajectories of ``config.steps`` steps, reproducibly.

    ``start`` (B, 3) or (3,) fixes the initial poses (they must be free); by default they are
    uniform over free space with uniform heading. ``progress(done, total)`` is called per step.
    """
    config = config or SimConfig()
    _check_world(world, config)
    if num_trajectories <= 0:
        raise MepfrnnError(f"number of trajectories must be positive, got {num_trajectories}")
    k, beacons = config.num_beacons, len(world.beacons)
    # the outputs (states, motions, measurements, distances, collided) and one step's distances
    per_step = 4.0 * (3 + 3 + 2 * k + 1) + 4.0 * 3 * beacons / config.steps
    check_fits(per_step * num_trajectories * config.steps, f"{num_trajectories} trajectories")
    tensors = world.tensors(device)
    model = LocalizationModel(tensors, config)
    generator = torch.Generator(device=device).manual_seed(seed)
    batch, steps, k = num_trajectories, config.steps, config.num_beacons

    if start is None:
        xy = tensors.sample_free(batch, generator)
        heading = torch.rand(batch, generator=generator, device=device) * TWO_PI
    else:
        start = torch.as_tensor(start, dtype=torch.float32, device=device)
        if start.shape not in ((3,), (1, 3), (batch, 3)):
            raise MepfrnnError(
                f"start must have shape (3,) or ({batch}, 3), got {tuple(start.shape)}"
            )
        start = start.expand(batch, 3)
        if not bool(tensors.is_free(start[:, :2]).all()):
            raise MepfrnnError("start position lies inside an obstacle or outside the world")
        xy, heading = start[:, :2].clone(), start[:, 2].clone()
    starts = torch.cat([xy, wrap_angle(heading)[:, None]], dim=1)

    states = torch.empty(batch, steps, 3, device=device)
    motions = torch.empty(batch, steps, 3, device=device)
    collided = torch.zeros(batch, steps, dtype=torch.bool, device=device)
    # Distances are taken per step: all at once would need a (B, T, M, 2) temporary (about
    # 650 MB for 10000 x 100 on world27).
    distances = torch.empty(batch, steps, k, device=device)
    for t in range(steps):
        xy, new_heading, hit = model.transition(xy, heading, generator)
        motions[:, t, :2] = xy - states[:, t - 1, :2] if t else xy - starts[:, :2]
        motions[:, t, 2] = wrap_angle(new_heading - heading)
        heading = new_heading
        states[:, t, :2] = xy
        states[:, t, 2] = heading
        collided[:, t] = hit
        distances[:, t] = model.ranges(xy)
        if progress is not None:
            progress(t + 1, steps)

    measurements = model.observe(distances, generator)
    states[..., 2] = wrap_angle(states[..., 2])
    return Trajectories(starts, states, motions, measurements, collided)


__all__ = ["Trajectories", "simulate"]
