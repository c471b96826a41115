"""A trained mePFRNN-S with its sensor sigma set by hand: MSE_c and mean ESS on validation runs.

mePFRNN-S learns the sigma of its Gaussian range likelihood, and on world18 and world27 it
learned a wide one (1.47, 1.35) that leaves the weights equal (ESS 1.00 K at mid-trajectory,
issue 11's goal asks < 0.7 K). This asks, without retraining, what a narrower sigma does to the
same network: each sigma's validation MSE_c, its paired difference from the checkpoint's own
sigma's (the same runs and seeds, ``mepfrnn.evaluate.paired_difference``) and the mean ESS / K
after step T/2. The checkpoint's sigma comes first (learned, or held with
``learn_sensor_sigma: false``). A diagnostic for choosing how to train the variant.
Usage:
    .venv/bin/python scripts/sensor_sigma_probe.py --world world18 --sigma 0.1 --sigma 0.05
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch

from mepfrnn.checkpoint import load_filter
from mepfrnn.data import DATA_DIR, load_split_prefix
from mepfrnn.errors import MepfrnnError
from mepfrnn.evaluate import PairedDifference, filter_errors, mid_trajectory_ess, paired_difference
from mepfrnn.models.mepfrnn import MePFRNNS
from mepfrnn.results import ResultsConfig


@dataclass(frozen=True)
class SigmaProbe:
    """One sigma's validation figures; ``versus_own`` is None for the checkpoint's own sigma."""

    sigma: float
    mse_c: float
    ess_share: float
    versus_own: PairedDifference | None

    def line(self) -> str:
        text = (
            f"sigma {self.sigma:.3f}: MSE_c {self.mse_c:.3f}, ESS/K after T/2 {self.ess_share:.3f}"
        )
        if self.versus_own is None:
            return text + " (the checkpoint's)"
        diff = self.versus_own
        return (
            text
            + f", minus the checkpoint's {diff.mean_difference:+.3f} +- {diff.standard_error:.3f}"
        )


def probe(checkpoint: Path, sigmas: list[float], size: int, data_dir: Path) -> Iterator[SigmaProbe]:
    """The checkpoint's own sigma first, then each of ``sigmas``, on ``size`` validation runs
    (yielded as each is done: a sigma takes minutes on 1 000 runs)."""
    defaults = ResultsConfig()
    filt = load_filter(checkpoint)
    model = filt.model
    if not isinstance(model, MePFRNNS):
        raise MepfrnnError(f"{checkpoint} is a {model.kind} checkpoint, not mepfrnn-s")
    runs = load_split_prefix(filt.world, "val", size, filt.sim, data_dir)
    own_errors = None
    for sigma in [float(model.sigma.detach()), *sigmas]:
        with torch.no_grad():
            model.log_sigma.fill_(math.log(sigma))
        sigma = float(model.sigma.detach())  # as the model uses it: kept in SENSOR_SIGMA_RANGE
        mse = filter_errors(filt, runs, batch_size=defaults.batch_size, seed=defaults.seed)[0]
        ess = mid_trajectory_ess(filt, runs, batch_size=defaults.batch_size, seed=defaults.seed)
        versus = None
        if own_errors is None:
            own_errors = mse
        else:
            versus = paired_difference("probe", mse, "checkpoint", own_errors)
        yield SigmaProbe(sigma, float(mse.mean()), ess, versus)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", required=True)
    parser.add_argument("--checkpoints", type=Path, default=Path("checkpoints/equal-budget"))
    parser.add_argument("--sigma", type=float, action="append", default=[])
    parser.add_argument(
        "--size", type=int, default=1000, help="the first N of the 1000 validation runs"
    )
    parser.add_argument("--data-dir", type=Path, default=DATA_DIR)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        if any(s <= 0 for s in args.sigma):
            raise MepfrnnError("every --sigma must be positive")
        if args.size < 2:
            raise MepfrnnError(f"--size must be at least 2, got {args.size}")
        checkpoint = args.checkpoints / args.world / "mepfrnn-s"
        for row in probe(checkpoint, args.sigma, args.size, args.data_dir):
            print(row.line(), flush=True)
    except MepfrnnError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
