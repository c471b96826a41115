"""Benchmark: milliseconds per step of PF and MKF on world27 (2 torch threads by default).

Run: ``.venv/bin/python benchmarks/bench_filters.py`` (about a minute). Cases: PF at K = 200,
10 000 and 100 000 on one trajectory and 150 trajectories x 200; MKF at K = 50 and 10 000 on one
trajectory and 150 x 50. Each case streams steps (``step`` + ``estimate``) of simulated
trajectories after warm-up steps and reports the best of ``--repeats`` timed blocks (the least
disturbed by other load). ``--baseline`` also times a plain vectorised torch PF (``cdist`` +
``topk`` + ``torch.multinomial``, the textbook implementation) on the same machine, which puts
the figures in proportion when the machine is shared.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import torch

from mepfrnn.filters.base import Filter
from mepfrnn.filters.mkf import MultiparticleKalmanFilter
from mepfrnn.filters.pf import ParticleFilter
from mepfrnn.simulate import simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, get_world

#: (filter, particles, trajectories, target ms per step or None)
CASES: list[tuple[str, int, int, float | None]] = [
    ("pf", 200, 1, None),
    ("pf", 10_000, 1, 1.0),
    ("pf", 100_000, 1, 10.0),
    ("pf", 200, 150, 3.0),
    ("mkf", 50, 1, None),
    ("mkf", 10_000, 1, 10.0),
    ("mkf", 50, 150, None),
]


def time_steps(step: Callable[[int], None], steps: int, repeats: int, warmup: int = 5) -> float:
    """Best mean milliseconds per call of ``step(t)`` over ``repeats`` blocks of ``steps``."""
    for t in range(warmup):
        step(t)
    best = math.inf
    for r in range(repeats):
        start = time.perf_counter()
        for t in range(steps):
            step(warmup + (r * steps + t) % (100 - warmup))
        best = min(best, (time.perf_counter() - start) / steps)
    return best * 1e3


def bench_filter(
    filt: Filter, motions: torch.Tensor, measurements: torch.Tensor, steps: int, repeats: int
) -> float:
    filt.reset(motions.shape[0], seed=0)

    def step(t: int) -> None:
        filt.step(motions[:, t], measurements[:, t])
        filt.estimate()

    return time_steps(step, steps, repeats)


class PlainPF:
    """The textbook vectorised torch PF, for comparison only (same model as ParticleFilter)."""

    def __init__(self, world: World, k: int, batch: int, sim: SimConfig) -> None:
        self.t = world.tensors()
        self.k, self.batch, self.n = k, batch, sim.num_beacons
        self.xy = self.t.sample_free(batch * k).view(batch, k, 2)
        self.logw = torch.full((batch, k), -math.log(k))

    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> torch.Tensor:
        w = self.logw.softmax(-1)
        index = torch.multinomial(w, self.k, replacement=True)
        self.xy = torch.gather(self.xy, 1, index[..., None].expand(-1, -1, 2))
        self.xy = self.xy + motion[:, None, :2] + 0.02 * torch.randn_like(self.xy)
        dist = torch.cdist(self.xy.reshape(-1, 2), self.t.beacons).view(self.batch, self.k, -1)
        near = torch.topk(dist, self.n, dim=-1, largest=False).values
        loglik = -0.5 * ((near - measurement[:, None]) ** 2).sum(-1) / 0.3**2
        free = self.t.is_free(self.xy)
        self.logw = torch.where(free, loglik, -1e30)  # finite: never all -inf
        self.logw = self.logw - self.logw.logsumexp(-1, keepdim=True)
        return (self.logw.exp()[..., None] * self.xy).sum(1)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world27")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20, help="steps per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks (best is kept)")
    parser.add_argument("--baseline", action="store_true", help="also time a plain torch PF")
    parser.add_argument("--only", choices=["pf", "mkf"], help="time one filter only")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    world = get_world(args.world)
    sim = SimConfig()
    trajectories = simulate(world, 150, sim, seed=0)
    print(
        f"world {world.name}, {args.threads} torch threads, best of {args.repeats} x "
        f"{args.steps} steps, torch {torch.__version__}"
    )
    for kind, k, batch, target in CASES:
        if args.only and kind != args.only:
            continue
        cls = ParticleFilter if kind == "pf" else MultiparticleKalmanFilter
        filt = cls(world, sim, k)
        motions = trajectories.motions[:batch]
        measurements = trajectories.measurements[:batch]
        ms = bench_filter(filt, motions, measurements, args.steps, args.repeats)
        verdict = (
            ""
            if target is None
            else (f"  target < {target:g} ms: {'meets' if ms < target else 'MISSES'}")
        )
        print(f"{kind.upper():4s} K={k:<7d} batch={batch:<4d} {ms:8.3f} ms/step{verdict}")
        if args.baseline and kind == "pf":
            plain = PlainPF(world, k, batch, sim)
            base = time_steps(
                lambda t, p=plain, m=motions, z=measurements: p.step(m[:, t], z[:, t]),
                args.steps,
                args.repeats,
            )
            print(f"     plain torch PF, same case   {base:8.3f} ms/step ({base / ms:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
