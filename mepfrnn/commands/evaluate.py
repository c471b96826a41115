"""``mepfrnn evaluate``: filters on the test split -> the paper's Table 1 (and Table 2).

``mepfrnn evaluate --world world10 --filter pf:200 --filter mkf:50 [--filter CHECKPOINT_DIR]
[--sweep pf:200,1000,10000] [--test-size 10000] [--data-dir data] [--out results]``

* ``--filter SPEC`` (repeatable): a row of Table 1; any :func:`build_filter` spec.
* ``--sweep KIND:N1,N2,...`` (repeatable): Table 2, one row per particle count.
* The test split comes from :func:`mepfrnn.data.load_or_simulate` (simulated and cached when
  missing). Every spec is built before anything runs, so a bad one fails at once.
* Writes ``<out>/<world>/table1.md``, ``table1.csv``, ``per_step.csv`` (mean xy error per step of
  every filter), ``table2.md`` and ``table2.csv`` with ``--sweep``, and ``results.json`` (every
  row and per-step curve), each atomically, only after every filter has run.
* ``--all`` instead regenerates ``docs/results.md`` and ``docs/results/`` for every shipped world
  (or only ``--world``) from the shipped checkpoints: see :mod:`mepfrnn.results_doc`. With
  ``--only KIND`` it re-evaluates only that filter's rows (after retraining one model) and keeps
  the others from the saved ``docs/results/<world>.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from mepfrnn.atomic import atomic_write_text
from mepfrnn.commands.options import seed_value
from mepfrnn.data import DATA_DIR, load_or_simulate
from mepfrnn.devices import resolve_device
from mepfrnn.errors import MepfrnnError
from mepfrnn.evaluate import (
    DEFAULT_BATCH_SIZE,
    DEFAULT_TIMING_TRAJECTORIES,
    FilterEvaluation,
    build_filters,
    evaluate_filter,
    per_step_csv,
    rows_csv,
    sweep_specs,
    table1_markdown,
    table2_markdown,
)
from mepfrnn.paths import user_or_shipped
from mepfrnn.progress import Progress
from mepfrnn.results import DEFAULT_SWEEP_TEST_SIZE, ResultsConfig
from mepfrnn.results_doc import DOCS_DIR, generate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world

RESULTS_DIR = Path("results")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="evaluate filters on the test split (Table 1 / Table 2)",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument(
        "--world", help="shipped world name or world file path (required without --all)"
    )
    parser.add_argument(
        "--filter",
        action="append",
        default=[],
        metavar="SPEC",
        dest="filters",
        help="filter spec: pf[:N], mkf[:N] or a checkpoint directory (repeatable)",
    )
    parser.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KIND:N1,N2,...",
        help="particle-count sweep for Table 2, e.g. pf:200,1000,10000 (repeatable)",
    )
    parser.add_argument("--test-size", type=int, default=10000, help="test trajectories (10000)")
    parser.add_argument("--data-dir", type=Path, default=DATA_DIR, help=f"data ({DATA_DIR}/)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help=f"output ({RESULTS_DIR}/)")
    parser.add_argument(
        "--batch-size",
        type=int,
        default=DEFAULT_BATCH_SIZE,
        help=f"trajectories filtered at once ({DEFAULT_BATCH_SIZE}; fewer for many particles)",
    )
    parser.add_argument(
        "--timing-trajectories",
        type=int,
        default=DEFAULT_TIMING_TRAJECTORIES,
        help="trajectories timed one at a time for ms/step (0: no timing)",
    )
    parser.add_argument(
        "--seed", type=seed_value, default=0, help="seed of the filters' randomness"
    )
    parser.add_argument("--device", default="cpu", help="torch device (cpu)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    parser.add_argument("--progress", action="store_true", help="draw bars even when piped")
    group = parser.add_argument_group("--all: the reproduction tables in docs/results.md")
    group.add_argument(
        "--all",
        action="store_true",
        help="regenerate docs/results.md (+ CSVs, plots) for every shipped world, or --world",
    )
    group.add_argument(
        "--sweep-test-size",
        type=int,
        default=DEFAULT_SWEEP_TEST_SIZE,
        help=f"test trajectories of Table 2 ({DEFAULT_SWEEP_TEST_SIZE}; first of --test-size)",
    )
    group.add_argument(
        "--checkpoints",
        type=Path,
        default=None,
        help="checkpoints root (default ./checkpoints, else the shipped ones)",
    )
    group.add_argument("--docs", type=Path, default=DOCS_DIR, help=f"docs folder ({DOCS_DIR}/)")
    group.add_argument("--no-plot", action="store_true", help="skip the PNG plots")
    group.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="FILTER",
        help="re-evaluate only this filter (a model kind such as heavygru, pf, mkf, or a spec "
        "such as pf:10000; repeatable) and keep the other rows of the saved results",
    )
    group.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="evaluate the worlds as Ray tasks (a local Ray, or the cluster at ADDRESS); "
        "needs pip install 'mepfrnn[cluster]'",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.all:
        return run_all(args)
    if args.ray is not None:
        raise MepfrnnError("--ray spreads the worlds of --all: give --all")
    if args.only:
        raise MepfrnnError("--only keeps rows of the saved --all results: give --all")
    if args.world is None:
        raise MepfrnnError("give --world WORLD (or --all for the tables of every shipped world)")
    if not args.filters and not args.sweep:
        raise MepfrnnError("nothing to evaluate: give --filter SPEC and/or --sweep KIND:N1,N2")
    if args.test_size <= 0:
        raise MepfrnnError(f"--test-size must be positive, got {args.test_size}")
    _check_shared_options(args)
    device = resolve_device(args.device)
    if args.out.exists() and not args.out.is_dir():
        raise MepfrnnError(f"--out {args.out} exists and is not a directory")

    world = get_world(args.world)
    out_dir = args.out / world.name
    sim = SimConfig()
    table1_specs = list(args.filters)
    table2_specs = [spec for sweep in args.sweep for spec in sweep_specs(sweep)]
    filters = build_filters(table1_specs + table2_specs, world, sim, device)
    for spec, filt in zip(table1_specs + table2_specs, filters, strict=True):
        if filt.sim != sim:
            print(f"mepfrnn: warning: {spec} was built for another SimConfig", file=sys.stderr)

    with Progress(sim.steps, f"test split ({args.test_size})", force=args.progress) as bar:
        trajectories = load_or_simulate(
            world,
            "test",
            args.test_size,
            sim,
            data_dir=args.data_dir,
            progress=lambda done, _: bar.update(done),
        )
    evaluations: list[FilterEvaluation] = []
    for spec, filt in zip(table1_specs + table2_specs, filters, strict=True):
        with Progress(1, f"{filt.name}", force=args.progress, unit="batch") as bar:
            evaluations.append(
                evaluate_filter(
                    filt,
                    trajectories,
                    spec=spec,
                    batch_size=args.batch_size,
                    seed=args.seed,
                    timing_trajectories=args.timing_trajectories,
                    progress=bar,
                )
            )
    first = evaluations[: len(table1_specs)]
    second = evaluations[len(table1_specs) :]
    files = _outputs(world.name, first, second)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        for name, text in files.items():
            atomic_write_text(out_dir / name, text)
    except OSError as error:
        raise MepfrnnError(f"cannot write results to {out_dir}: {error}") from None

    where = f"world {world.name}, {len(trajectories)} test trajectories"
    if first:
        print(f"Table 1 ({where})\n\n{table1_markdown([e.row for e in first])}")
    if second:
        print(f"Table 2 ({where})\n\n{table2_markdown([e.row for e in second])}")
    print(f"written: {', '.join(str(out_dir / name) for name in files)}")
    return 0


def run_all(args: argparse.Namespace) -> int:
    """``--all``: Table 1, Table 2, goals and plots of every shipped world into ``--docs``."""
    if args.filters or args.sweep:
        raise MepfrnnError("--all evaluates the shipped checkpoints: leave out --filter/--sweep")
    for flag, value in (
        ("--test-size", args.test_size),
        ("--sweep-test-size", args.sweep_test_size),
    ):
        if value <= 0:
            raise MepfrnnError(f"{flag} must be positive, got {value}")
    _check_shared_options(args)
    config = ResultsConfig(
        test_size=args.test_size,
        sweep_test_size=args.sweep_test_size,
        batch_size=args.batch_size,
        timing_trajectories=args.timing_trajectories,
        seed=args.seed,
        checkpoints=args.checkpoints or user_or_shipped("checkpoints"),
        data_dir=args.data_dir,
        device=str(resolve_device(args.device)),
        only=tuple(args.only),
    )
    written = generate(
        [args.world] if args.world else None,
        config,
        args.docs,
        plot=not args.no_plot,
        log=lambda line: print(line, flush=True),
        ray_address=args.ray,
    )
    print(f"written: {', '.join(str(path) for path in written)}")
    return 0


def _check_shared_options(args: argparse.Namespace) -> None:
    """Options both modes take (single-world and ``--all``); applies ``--threads``."""
    if args.batch_size <= 0:
        raise MepfrnnError(f"--batch-size must be positive, got {args.batch_size}")
    if args.timing_trajectories < 0:
        raise MepfrnnError(f"--timing-trajectories must be >= 0, got {args.timing_trajectories}")
    if args.threads is not None:
        if args.threads <= 0:
            raise MepfrnnError(f"--threads must be positive, got {args.threads}")
        torch.set_num_threads(args.threads)


def _outputs(
    world: str, first: list[FilterEvaluation], second: list[FilterEvaluation]
) -> dict[str, str]:
    files: dict[str, str] = {}
    if first:
        files["table1.md"] = table1_markdown([e.row for e in first])
        files["table1.csv"] = rows_csv([e.row for e in first])
    if second:
        files["table2.md"] = table2_markdown([e.row for e in second])
        files["table2.csv"] = rows_csv([e.row for e in second])
    files["per_step.csv"] = per_step_csv(first + second)
    payload = {
        "world": world,
        "table1": [e.model_dump() for e in first],
        "table2": [e.model_dump() for e in second],
    }
    files["results.json"] = json.dumps(payload, indent=2) + "\n"
    return files
