"""``mepfrnn failures``: find the runs of a filter that end on a wrong twin of the true pose.

``mepfrnn failures --world world18 --filter pf:200 -n 200`` simulates a batch (``--seed``), runs
the filter, replays every candidate alone and prints the failures (trajectory index, final
error, twin symmetry, commit step); ``-o FILE.json`` saves the search for the app.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pydantic import ValidationError

from mepfrnn.commands.options import seed_value
from mepfrnn.devices import resolve_device
from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.failures import Criteria, FailureSearch, criteria, find_failures, save_search
from mepfrnn.progress import Progress
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "failures",
        help="find runs that end on a wrong twin (symmetric worlds)",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument("--world", required=True, help="shipped world name or world file path")
    parser.add_argument(
        "--filter", default="pf:200", help="filter spec or checkpoint dir (default pf:200)"
    )
    parser.add_argument("-n", "--num", type=int, default=200, help="trajectories (default 200)")
    parser.add_argument("--seed", type=seed_value, default=0, help="batch seed (default 0)")
    parser.add_argument("--steps", type=int, help="steps per trajectory (default: the filter's)")
    fields = Criteria.model_fields
    for option, name, kind in (
        ("--threshold", "error_threshold", float),
        ("--radius", "twin_radius", float),
        ("--min-hold", "min_hold", int),
    ):
        field = fields[name]
        parser.add_argument(
            option,
            dest=name,
            type=kind,
            default=field.default,
            help=f"{field.description} (default {field.default})",
        )
    parser.add_argument(
        "--no-verify", action="store_true", help="skip replaying each candidate alone"
    )
    parser.add_argument(
        "--max-lost",
        type=int,
        default=DEFAULT_MAX_LOST,
        help="runs lost elsewhere replayed alone and listed (default "
        f"{DEFAULT_MAX_LOST}; 0: only counted)",
    )
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("-o", "--output", type=Path, help="write the search as JSON")
    parser.add_argument("--force", action="store_true", help="replace an existing --output")
    parser.add_argument("--progress", action="store_true", help="draw the bar even when piped")
    parser.set_defaults(func=run)


#: Lost runs the command replays alone and lists by default (the Failures tab's cap too).
DEFAULT_MAX_LOST = 40


def run(args: argparse.Namespace) -> int:
    if args.output is not None:
        if args.output.suffix != ".json":
            raise MepfrnnError(f"output file must end in .json, got {args.output}")
        if args.output.exists() and not args.force:
            raise MepfrnnError(f"{args.output} already exists (use --force to replace it)")
    rule = criteria(
        error_threshold=args.error_threshold, twin_radius=args.twin_radius, min_hold=args.min_hold
    )
    world = get_world(args.world)
    sim = None
    if args.steps is not None:
        try:
            sim = SimConfig(steps=args.steps)
        except ValidationError as error:
            raise MepfrnnError(describe_validation_error(error, "--steps")) from None
    filt = build_filter(args.filter, world, sim, device=resolve_device(args.device))
    began = time.perf_counter()
    total = 2 * args.num if not args.no_verify else args.num
    with Progress(total, f"failures {filt.name}", force=args.progress) as bar:
        search = find_failures(
            filt,
            args.num,
            seed=args.seed,
            sim=sim,
            rule=rule,
            verify=not args.no_verify,
            max_lost=0 if args.no_verify else args.max_lost,
            progress=lambda done, _: bar.update(done),
        )
    print_search(search, time.perf_counter() - began)
    if args.output is not None:
        try:
            save_search(args.output, search)
        except OSError as error:
            raise MepfrnnError(f"cannot write {args.output}: {error}") from None
        print(f"wrote {args.output}")
    return 0


def print_search(search: FailureSearch, seconds: float) -> None:
    threshold = search.criteria.error_threshold
    print(
        f"{search.filter} on {search.world}: {search.n} trajectories (batch seed "
        f"{search.batch_seed}), final error > {threshold:g} in {search.num_wrong}, "
        f"on a wrong twin {len(search.failures)} ({search.failure_rate:.1%}), lost elsewhere "
        f"{len(search.lost)}, not reproduced alone {search.num_unreproduced}"
    )
    if search.failures:
        print(f"  {'index':>5}  {'error':>6}  {'commit':>6}  {'gap':>6}  twin")
    for f in search.failures:
        print(
            f"  {f.index:>5}  {f.final_error:6.2f}  {f.commit_step:>6}  {f.twin_gap:6.3f}  "
            f"{f.twin} ({f.twin_kind})"
        )
    if search.lost_runs:
        print(f"  lost elsewhere, replayed alone: {'index':>5}  {'error':>8}  lost from step")
    for run in search.lost_runs:
        error = "diverged" if run.final_error is None else f"{run.final_error:8.2f}"
        start = "never localized" if run.lost_from is None else str(run.lost_from)
        print(f"  {'':30}  {run.index:>5}  {error:>8}  {start}")
    print(f"time {seconds:.2f} s")
