"""Train a mePFRNN for a few seconds and evaluate it against a particle filter.

``train`` writes a checkpoint folder (manifest, weights, metrics log, resumable state);
``load_filter`` puts it behind the same Filter interface as the PF, so one evaluator compares
both on the same test trajectories.

    python examples/train_and_evaluate.py --minutes 0.5 --out runs/example
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mepfrnn.checkpoint import load_filter
from mepfrnn.evaluate import evaluate_filters
from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.train import TrainConfig, train
from mepfrnn.world import get_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world10")
    parser.add_argument("--minutes", type=float, default=0.5, help="training budget")
    parser.add_argument("--out", type=Path, default=Path("runs") / "example")
    args = parser.parse_args()

    world = get_world(args.world)
    config = TrainConfig(minutes=args.minutes, train_size=600, val_size=100, data_dir="runs/data")
    result = train(world, "mepfrnn", config, args.out, overwrite=True)
    assert result.best is not None
    print(f"trained {result.epochs} epochs: best validation MSE_c {result.best.val_mse_c:.2f}")

    test = simulate(world, 200, config.sim, seed=3)  # trajectories neither filter has seen
    filters = [load_filter(args.out), build_filter("pf:200", world, config.sim)]
    for evaluation in evaluate_filters(filters, test, batch_size=200, timing_trajectories=0):
        row = evaluation.row
        print(f"{row.filter:>16}: MSE_c {row.mse_c_mean:.2f}, FSE {row.fse_mean:.2f}")


if __name__ == "__main__":
    main()
