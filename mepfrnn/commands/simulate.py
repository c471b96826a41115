"""``mepfrnn simulate``: simulate trajectories and write them as .npz data files.

* ``--split paper`` writes the paper's train / val / test splits (8000 / 1000 / 10000 by default,
  ``--train --val --test`` to change) under ``--data-dir`` through :func:`load_or_simulate`, so
  an existing file made for the same world and config is reused, not simulated again. Each split
  has its own fixed seed (train 1, val 2, test 3) so every command sees the same data.
* ``--num N`` simulates one batch with ``--seed`` and writes it to ``-o`` (or the data dir).

Every :class:`SimConfig` field can be overridden (``--steps``, ``--speed``, ``--speed-noise``...).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from mepfrnn.commands.options import seed_value
from mepfrnn.data import DATA_DIR, SPLIT_SEEDS, save_trajectories, split_path
from mepfrnn.data import load_or_simulate as _load_or_simulate
from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.progress import Progress
from mepfrnn.simulate import Trajectories, simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, get_world

SPLIT_DEFAULTS = {"train": 8000, "val": 1000, "test": 10000}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate", help="simulate trajectories to .npz files", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--world", required=True, help="shipped world name or world file path")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--split", choices=["paper"], help="write the train/val/test splits")
    what.add_argument("--num", type=int, metavar="N", help="simulate one batch of N trajectories")
    for split, size in SPLIT_DEFAULTS.items():
        parser.add_argument(
            f"--{split}", type=int, default=size, metavar="N", help=f"{split} size ({size})"
        )
    parser.add_argument(
        "--data-dir", type=Path, default=DATA_DIR, help=f"data directory ({DATA_DIR}/)"
    )
    parser.add_argument("--seed", type=seed_value, help="seed of a --num batch (default 0)")
    parser.add_argument("-o", "--output", type=Path, help="output file of a --num batch")
    parser.add_argument("--force", action="store_true", help="replace an existing --output file")
    parser.add_argument("--progress", action="store_true", help="draw the bar even when piped")
    group = parser.add_argument_group("simulation config (SimConfig; defaults are the paper's)")
    for name, field in SimConfig.model_fields.items():
        kind = int if field.annotation is int else float
        group.add_argument(
            "--" + name.replace("_", "-"),
            dest=f"sim_{name}",
            type=kind,
            metavar=kind.__name__.upper(),
            help=f"{field.description} (default {field.default})",
        )
    parser.set_defaults(func=run)


@dataclass
class Written:
    """One data file and how it came about, for the summary."""

    label: str
    path: Path
    trajectories: Trajectories
    seconds: float
    simulated: bool


def sim_config(args: argparse.Namespace) -> SimConfig:
    overrides = {
        name: getattr(args, f"sim_{name}")
        for name in SimConfig.model_fields
        if getattr(args, f"sim_{name}") is not None
    }
    try:
        return SimConfig(**overrides)
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, "simulation config")) from None


def run(args: argparse.Namespace) -> int:
    world = get_world(args.world)
    config = sim_config(args)
    start = time.perf_counter()
    try:
        if args.split:
            written = write_splits(world, config, args)
        else:
            written = [write_batch(world, config, args)]
    except OSError as error:
        raise MepfrnnError(f"cannot write data: {error}") from None
    print_summary(world, config, written, time.perf_counter() - start)
    return 0


def write_splits(world: World, config: SimConfig, args: argparse.Namespace) -> list[Written]:
    if args.seed is not None:
        raise MepfrnnError("--seed applies to --num only: the paper split uses fixed split seeds")
    if args.output is not None:
        raise MepfrnnError("--output applies to --num only: splits go to --data-dir")
    written = []
    for split in SPLIT_SEEDS:
        size = getattr(args, split)
        if size < 0:
            raise MepfrnnError(f"--{split} must be >= 0, got {size}")
        if size == 0:
            continue
        path = split_path(args.data_dir, world, split, size, config)
        label = f"{split} ({size})"
        began = time.perf_counter()
        with Progress(config.steps, label, force=args.progress) as bar:
            calls: list[int] = []

            def progress(done: int, total: int, calls: list[int] = calls) -> None:
                calls.append(done)
                bar.update(done)

            trajectories = _load_or_simulate(
                world, split, size, config, data_dir=args.data_dir, progress=progress
            )
            if not calls:
                bar.update(config.steps, "cached")
        written.append(Written(split, path, trajectories, time.perf_counter() - began, bool(calls)))
    if not written:
        raise MepfrnnError("every split size is 0: nothing to simulate")
    return written


def write_batch(world: World, config: SimConfig, args: argparse.Namespace) -> Written:
    if args.num <= 0:
        raise MepfrnnError(f"--num must be positive, got {args.num}")
    seed = 0 if args.seed is None else args.seed
    if args.output is not None:
        path = args.output
        if path.exists() and not args.force:
            raise MepfrnnError(f"{path} already exists (use --force to replace it)")
        if path.suffix != ".npz":
            raise MepfrnnError(f"output file must end in .npz, got {path}")
    else:
        path = split_path(args.data_dir, world, f"batch-seed{seed}", args.num, config)
    began = time.perf_counter()
    with Progress(config.steps, f"batch ({args.num})", force=args.progress) as bar:
        trajectories = simulate(
            world, args.num, config, seed=seed, progress=lambda done, _: bar.update(done)
        )
    save_trajectories(path, trajectories, world, config, seed)
    return Written("batch", path, trajectories, time.perf_counter() - began, True)


def print_summary(world: World, config: SimConfig, written: list[Written], seconds: float) -> None:
    total = sum(len(w.trajectories) for w in written)
    collided = sum(int(w.trajectories.collided.sum()) for w in written)
    steps = total * config.steps
    print(
        f"world {world.name}: {world.width}x{world.height}, free area {world.free_area}, "
        f"{len(world.beacons)} beacons"
    )
    print(f"trajectories {total} x {config.steps} steps ({steps} steps)")
    print(f"collision rate {collided / max(steps, 1):.2%} of steps")
    for w in written:
        how = f"simulated in {w.seconds:.2f} s" if w.simulated else "cached (already on disk)"
        print(f"  {w.label:<6} {len(w.trajectories):>6}  {how}  {w.path}")
    print(f"time {seconds:.2f} s")
