"""Two filters' MSE_c on the same test trajectories, and whether they differ beyond test noise.

Runs both filters as ``mepfrnn evaluate --all`` does (the first N of Table 1's 10 000 test
trajectories, the evaluator's batch size and seeds, so each mean is its Table 1 figure, and
with ``--test-size 1000`` its figure on Table 2's trajectories, those of the ratio to PF
(10 000)) and prints
the mean difference with its paired standard error (``mepfrnn.evaluate.PairedDifference``).
Issue 11's goal "mePFRNN-W at least as good as mePFRNN" is read with it in docs/results.md.
Usage:
    .venv/bin/python scripts/paired_mse.py --world labyrinth \\
        checkpoints/equal-budget/labyrinth/mepfrnn-w checkpoints/equal-budget/labyrinth/mepfrnn
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from mepfrnn.data import DATA_DIR, load_split_prefix
from mepfrnn.errors import MepfrnnError
from mepfrnn.evaluate import PairedDifference, filter_errors, paired_difference
from mepfrnn.results import ResultsConfig
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world


def compare(
    world_name: str, first: str, second: str, test_size: int, data_dir: Path
) -> PairedDifference:
    """The paired difference of filter specs ``first`` and ``second`` on ``world_name``."""
    defaults = ResultsConfig()
    world, sim = get_world(world_name), SimConfig()
    filters = [build_filter(spec, world, sim) for spec in (first, second)]  # both fail early
    trajectories = load_split_prefix(world, "test", test_size, sim, data_dir)
    errors = [
        filter_errors(f, trajectories, batch_size=defaults.batch_size, seed=defaults.seed)[0]
        for f in filters
    ]
    return paired_difference(first, errors[0], second, errors[1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", required=True, help="a shipped world's name or a world file")
    parser.add_argument("first", help="filter spec (a checkpoint folder, pf:200, ...)")
    parser.add_argument("second", help="the filter spec to compare it with")
    parser.add_argument(
        "--test-size",
        type=int,
        default=ResultsConfig().test_size,
        help="the first N of Table 1's 10000 test trajectories (1000: Table 2's)",
    )
    parser.add_argument("--data-dir", type=Path, default=DATA_DIR, help=f"data ({DATA_DIR}/)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        if args.test_size < 2:
            raise MepfrnnError(f"--test-size must be at least 2, got {args.test_size}")
        result = compare(args.world, args.first, args.second, args.test_size, args.data_dir)
    except MepfrnnError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(result.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
