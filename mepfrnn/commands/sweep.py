"""``mepfrnn sweep``: a grid of training options on Ray Tune, bad trials stopped early, the
best trial written as a normal checkpoint (see :mod:`mepfrnn.sweep`).

    mepfrnn sweep --world world10 --model mepfrnn --grid lr=1e-3,2e-3,5e-3 \\
        --grid batch_size=50,150 --set epochs=20 --out checkpoints/sweeps/world10-mepfrnn
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from mepfrnn.checkpoint import model_class
from mepfrnn.errors import MepfrnnError
from mepfrnn.train import TrainConfig
from mepfrnn.world import get_world


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sweep", help="sweep training options on Ray Tune", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--world", required=True, help="shipped world name or world file")
    parser.add_argument("--model", required=True, dest="kind", help="model kind")
    parser.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=V1,V2,...",
        help="a training option and the values to try (repeatable: the grid is their product)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a training option fixed for every trial (repeatable), e.g. epochs=20",
    )
    parser.add_argument("--out", type=Path, required=True, help="where the best checkpoint goes")
    parser.add_argument(
        "--storage", type=Path, default=Path("runs") / "sweeps", help="Tune's trial logs"
    )
    parser.add_argument("--grace-epochs", type=int, default=1, help="epochs before stopping")
    parser.add_argument(
        "--ray", default=None, metavar="ADDRESS", help="a Ray cluster (default: a local Ray)"
    )
    parser.set_defaults(func=run)


def parse_value(text: str) -> Any:
    """A JSON value (numbers, true/false, null) or else the text itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_pairs(items: list[str], flag: str) -> dict[str, str]:
    pairs: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name or not value:
            raise MepfrnnError(f"{flag} {item!r}: write NAME=VALUE")
        if name not in TrainConfig.model_fields:
            raise MepfrnnError(f"{flag} {item!r}: '{name}' is not a training option")
        pairs[name] = value
    return pairs


def run(args: argparse.Namespace) -> int:
    from mepfrnn.sweep import sweep, trial_config

    world = get_world(args.world)
    model_class(args.kind)
    fixed = {k: parse_value(v) for k, v in parse_pairs(args.set, "--set").items()}
    grid = {
        k: [parse_value(x) for x in v.split(",") if x.strip()]
        for k, v in parse_pairs(args.grid, "--grid").items()
    }
    base = trial_config(TrainConfig(threads=1), fixed)
    result = sweep(
        world, args.kind, base, grid, args.out, args.storage, args.ray, args.grace_epochs
    )
    for options, score, epochs in sorted(result.trials, key=lambda t: t[1]):
        print(f"  {options}: best val MSE_c {score:.4g} after {epochs} epochs")
    print(
        f"best: {result.best_options} (val MSE_c {result.best_val_mse_c:.4g}), "
        f"checkpoint in {args.out}"
    )
    return 0
