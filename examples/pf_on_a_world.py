"""Run a classical particle filter on a shipped world and plot its error over time.

The simulator draws trajectories (unknown start, motion and 5 noisy beacon ranges per step);
the PF, built from a spec string like every filter, filters all of them at once. The plot
(matplotlib, ``pip install -e '.[docs]'``) shows the mean position error per step.

    python examples/pf_on_a_world.py --world world10 --particles 1000 --out pf.png
"""

from __future__ import annotations

import argparse

from mepfrnn.metrics import mse_c
from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world10")
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--trajectories", type=int, default=50)
    parser.add_argument("--out", default="pf-error.png", help="the plot (PNG)")
    args = parser.parse_args()

    world = get_world(args.world)
    sim = SimConfig()  # the paper's: 100 steps, speed 0.2, 5 beacons, noise +-0.1
    data = simulate(world, args.trajectories, sim, seed=0)

    pf = build_filter(f"pf:{args.particles}", world, sim)  # the same Filter interface as all six
    out = pf.run(data.motions, data.measurements, seed=0)  # (B, T, 3) estimates
    error = (out.estimates[..., :2] - data.states[..., :2]).norm(dim=-1)  # (B, T)
    print(f"{pf.name} on {world.name}: MSE_c {float(mse_c(out.estimates, data.states).mean()):.3f}")

    from matplotlib.figure import Figure  # only the plot needs matplotlib

    figure = Figure(figsize=(6, 3.5))
    axes = figure.subplots()
    axes.plot(range(1, sim.steps + 1), error.mean(0).tolist(), label=pf.name)
    axes.set_xlabel("time step")
    axes.set_ylabel("mean position error")
    axes.set_yscale("log")
    axes.legend()
    figure.savefig(args.out)
    print(f"plot written to {args.out}")


if __name__ == "__main__":
    main()
