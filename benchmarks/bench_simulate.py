"""Benchmark: seconds to simulate 10000 trajectories x 100 steps on world27 (target < 5 s).

Run: ``.venv/bin/python benchmarks/bench_simulate.py`` (best of 3 runs, 2 torch threads).
Options change the world, batch, steps, repeats and threads.
"""

from __future__ import annotations

import argparse
import time

import torch

from mepfrnn.simulate import simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world

TARGET_SECONDS = 5.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world27")
    parser.add_argument("--trajectories", type=int, default=10000)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    world = get_world(args.world)
    config = SimConfig(steps=args.steps)
    times = []
    for repeat in range(args.repeats):
        start = time.perf_counter()
        trajectories = simulate(world, args.trajectories, config, seed=repeat)
        times.append(time.perf_counter() - start)
    best = min(times)
    rate = float(trajectories.collided.float().mean())
    print(
        f"simulate {args.trajectories} x {args.steps} on {world.name} "
        f"({args.threads} threads): best {best:.2f} s of {args.repeats} "
        f"[{', '.join(f'{t:.2f}' for t in times)}], collision rate {rate:.1%}"
    )
    verdict = "meets" if best < TARGET_SECONDS else "MISSES"
    print(f"{best:.2f} s {verdict} the {TARGET_SECONDS:.0f} s target")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
