"""Which range-likelihood sigma makes the PF the best yardstick, per particle count.

The true range noise is uniform on [-0.1, 0.1] (std 0.058) and the PF weights with a Gaussian
of std ``measurement_std`` (0.3 by default). Few particles need a wide likelihood (none lands
close enough to the truth for a narrow one); many particles can afford the narrow one. This
prints MSE_c on validation trajectories (split ``val``, never the test split) for each particle
count and sigma, and the best sigma per row.

    .venv/bin/python benchmarks/pf_sigma_sweep.py --worlds world10 labyrinth --trajectories 200
"""

from __future__ import annotations

import argparse

import torch

from mepfrnn.data import load_or_simulate
from mepfrnn.evaluate import filter_errors
from mepfrnn.filters.pf import ParticleFilter, PFConfig
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", nargs="+", default=["world10", "labyrinth"])
    parser.add_argument("--particles", nargs="+", type=int, default=[200, 1000, 10000])
    parser.add_argument("--sigmas", nargs="+", type=float, default=[0.06, 0.1, 0.15, 0.2, 0.3])
    parser.add_argument("--trajectories", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sim = SimConfig()
    print("| world | particles | " + " | ".join(f"sigma {s:g}" for s in args.sigmas) + " | best |")
    print("| --- | ---: | " + " | ".join("---:" for _ in args.sigmas) + " | ---: |")
    for name in args.worlds:
        world = get_world(name)
        data = load_or_simulate(world, "val", args.trajectories, sim)
        for k in args.particles:
            scores = []
            for sigma in args.sigmas:
                pf = ParticleFilter(world, sim, k, PFConfig(measurement_std=sigma))
                mse, _, _ = filter_errors(pf, data, batch_size=max(1, 2_000_000 // k), seed=0)
                scores.append(float(mse.mean()))
            best = args.sigmas[min(range(len(scores)), key=scores.__getitem__)]
            cells = " | ".join(f"{s:.3f}" for s in scores)
            print(f"| {name} | {k} | {cells} | {best:g} |", flush=True)


if __name__ == "__main__":
    main()
