"""``mepfrnn train``: train a neural filter, or every run of a recipe file, into checkpoints.

One run: ``mepfrnn train --world world10 --model mepfrnn [--epochs N] [--minutes M] ...`` writes
``metrics.jsonl``, the best checkpoint (``manifest.json`` + ``weights.pt``) and ``last.pt`` into
``--out`` (default ``checkpoints/<world>/<model>/``). Every :class:`TrainConfig` field has a flag
(``--train-size``, ``--lr``, ``--grad-clip none``...), every SimConfig field too (``--steps``);
``--model-args '{"hidden": 32}'`` sets the model's config.

An existing run directory is never overwritten without ``--force``; ``--resume`` continues it
(its saved config, with the flags given now on top). SIGTERM / SIGINT stop at the next optimizer
step, keep the directory as after the last finished epoch and exit 0; a second signal aborts
(the files stay valid: every write is atomic). Failures print one line on stderr, exit non-zero.

``--recipe FILE`` trains the runs of a JSON recipe one after another (see docs/training.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mepfrnn.checkpoint import CHECKPOINTS_DIR, MANIFEST_NAME, model_class
from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.models.base import bfloat16_pays
from mepfrnn.paths import shipped
from mepfrnn.progress import Bars
from mepfrnn.ssm import SimConfig
from mepfrnn.text import counted
from mepfrnn.train import (
    FAST_RECIPE,
    LAST_NAME,
    METRICS_NAME,
    EpochMetrics,
    RunBusy,
    TrainConfig,
    TrainResult,
    has_run,
    read_metrics,
    read_run,
    train,
)
from mepfrnn.world import World, get_world

SPECIAL_FIELDS = {"model_args", "sim"}  # set by --model-args and the SimConfig flags


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train", help="train a neural filter into a checkpoint", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--world", help="shipped world name or world file path")
    parser.add_argument("--model", dest="kind", metavar="KIND", help="model kind, e.g. mepfrnn")
    parser.add_argument(
        "--out",
        type=Path,
        help=f"run directory (default {CHECKPOINTS_DIR}/<world>/<model>/; with --recipe: the "
        "root of the recipe's runs)",
    )
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--force", action="store_true", help="replace an existing run in --out")
    parser.add_argument("--half", action="store_true", help="store weights as float16 (--dtype)")
    parser.add_argument(
        "--fast",
        action="store_true",
        help="the fast recipe option (bfloat16, Adam, cosine lr with warm-up; see "
        "docs/training.md); explicit flags still win",
    )
    parser.add_argument("--recipe", type=Path, metavar="FILE", help="train every run of a recipe")
    parser.add_argument(
        "--recipe-world",
        action="append",
        metavar="WORLD",
        help="with --recipe: only the runs on this world (repeatable)",
    )
    parser.add_argument(
        "--model-args", metavar="JSON", help="model config overrides as a JSON object"
    )
    parser.add_argument("--quiet", action="store_true", help="no per-epoch lines on stdout")
    parser.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="with --recipe: run every run as a Ray task (a local Ray, or the cluster at "
        "ADDRESS); needs pip install 'mepfrnn[cluster]'",
    )
    group = parser.add_argument_group("training config (TrainConfig; defaults are the paper's)")
    for name, field in TrainConfig.model_fields.items():
        if name in SPECIAL_FIELDS:
            continue
        group.add_argument(
            "--" + name.replace("_", "-"),
            dest=f"cfg_{name}",
            metavar=name.upper(),
            help=f"{field.description} (default {field.default})",
        )
    sim = parser.add_argument_group("simulation config (SimConfig; defaults are the paper's)")
    for name, field in SimConfig.model_fields.items():
        sim.add_argument(
            "--" + name.replace("_", "-"),
            dest=f"sim_{name}",
            metavar=name.upper(),
            help=f"{field.description} (default {field.default})",
        )
    parser.set_defaults(func=run)


# --- options -> config ----------------------------------------------------------------------


def cli_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The TrainConfig fields given on the command line (strings; pydantic converts them)."""
    overrides: dict[str, Any] = dict(FAST_RECIPE) if args.fast else {}
    for name in TrainConfig.model_fields:
        value = getattr(args, f"cfg_{name}", None)
        if value is not None:
            overrides[name] = None if value.lower() in ("none", "null") else value
    if args.half:
        overrides["dtype"] = "float16"
    if args.model_args is not None:
        try:
            model_args = json.loads(args.model_args)
        except json.JSONDecodeError as error:
            raise MepfrnnError(f"--model-args is not valid JSON: {error}") from None
        if not isinstance(model_args, dict):
            raise MepfrnnError("--model-args must be a JSON object, e.g. '{\"hidden\": 32}'")
        overrides["model_args"] = model_args
    sim = {
        name: getattr(args, f"sim_{name}")
        for name in SimConfig.model_fields
        if getattr(args, f"sim_{name}", None) is not None
    }
    if sim:
        overrides["sim"] = sim
    return overrides


def merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``top`` on top; the ``sim`` sub-object is merged field by field."""
    merged = {**base, **top}
    if isinstance(base.get("sim"), dict) and isinstance(top.get("sim"), dict):
        merged["sim"] = {**base["sim"], **top["sim"]}
    return merged


def make_config(values: dict[str, Any], source: str) -> TrainConfig:
    try:
        return TrainConfig.model_validate(values)
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, source)) from None


# --- jobs -----------------------------------------------------------------------------------


class Job(BaseModel):
    """One training run, fully resolved."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    world: World
    kind: str
    config: TrainConfig
    out: Path
    resume: bool = False


def single_job(args: argparse.Namespace, overrides: dict[str, Any]) -> Job:
    """The run described by ``--world --model --out`` and the flags."""
    if args.resume:
        if args.out is None and not (args.world and args.kind):
            raise MepfrnnError("--resume needs --out, or --world and --model")
        out = args.out or CHECKPOINTS_DIR / Path(args.world).stem / args.kind
        info = read_run(out)
        kind = args.kind or info.kind
        world = get_world(args.world) if args.world else info.world_model()
        saved = info.train_config
        config = make_config(merge(saved, overrides), "training options")
        return Job(world=world, kind=kind, config=config, out=out, resume=True)
    if not args.world or not args.kind:
        raise MepfrnnError("train needs --world and --model (or --recipe FILE)")
    world = get_world(args.world)
    model_class(args.kind)
    config = make_config(overrides, "training options")
    out = args.out or CHECKPOINTS_DIR / world.name / args.kind
    if has_run(out) and not args.force:
        raise MepfrnnError(
            f"{out} already holds a training run; use --resume to continue it or --force to "
            "replace it"
        )
    return Job(world=world, kind=args.kind, config=config, out=out)


class RecipeRun(BaseModel):
    """One entry of a recipe: world, model, optional out dir, and TrainConfig overrides."""

    model_config = ConfigDict(extra="allow", protected_namespaces=())

    world: str
    model: str
    out: str | None = None


class Recipe(BaseModel):
    """A recipe file: shared ``defaults`` and the ``runs``, trained in order."""

    model_config = ConfigDict(extra="forbid")

    description: str = ""
    defaults: dict[str, Any] = Field(default_factory=dict)
    runs: list[RecipeRun] = Field(min_length=1)


def load_recipe(path: Path) -> Recipe:
    """A recipe from JSON: an object with ``runs`` (and ``defaults``), or just the list; a
    name that is not a file here may be a shipped recipe (``equal-budget.json`` or
    ``recipes/equal-budget``)."""
    if not path.is_file() and not path.is_absolute():
        name = path.name if path.suffix else f"{path.name}.json"
        if (shipped("recipes") / name).is_file():
            path = shipped("recipes") / name
    if not path.is_file():
        raise MepfrnnError(f"recipe file not found: {path}")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MepfrnnError(f"cannot read recipe {path}: {error}") from None
    if isinstance(raw, list):
        raw = {"runs": raw}
    try:
        return Recipe.model_validate(raw)
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, f"recipe {path}")) from None


def recipe_jobs(args: argparse.Namespace, overrides: dict[str, Any]) -> list[Job]:
    """Every run of ``--recipe``, validated before anything trains. Flags given on the command
    line override the recipe (e.g. ``--device cuda``)."""
    if args.world or args.kind:
        raise MepfrnnError(
            "--recipe takes the worlds and models from the file, not --world/--model"
        )
    recipe = load_recipe(args.recipe)
    if args.recipe_world:

        def names(run: RecipeRun) -> set[str]:  # a world is named, or given as a file
            return {run.world, Path(run.world).stem}

        unknown = set(args.recipe_world) - set().union(*(names(run) for run in recipe.runs))
        if unknown:
            raise MepfrnnError(f"recipe {args.recipe} has no runs on {', '.join(sorted(unknown))}")
        recipe.runs = [run for run in recipe.runs if names(run) & set(args.recipe_world)]
    root = args.out or CHECKPOINTS_DIR
    jobs: list[Job] = []
    seen: set[Path] = set()
    for number, entry in enumerate(recipe.runs, 1):
        source = f"recipe {args.recipe} run {number} ({entry.world}/{entry.model})"
        world = get_world(entry.world)
        model_class(entry.model)
        values = merge(merge(recipe.defaults, entry.model_extra or {}), overrides)
        config = make_config(values, source)
        out = Path(entry.out) if entry.out else root / world.name / entry.model
        if out in seen:
            raise MepfrnnError(f"{source}: output directory {out} is used twice")
        seen.add(out)
        if has_run(out) and not (args.force or args.resume):
            raise MepfrnnError(
                f"{source}: {out} already holds a training run; use --resume to continue the "
                "recipe or --force to retrain everything"
            )
        # whether it resumes is decided when a queue reaches it (resumable_now)
        jobs.append(Job(world=world, kind=entry.model, config=config, out=out))
    return jobs


# --- running --------------------------------------------------------------------------------


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """SIGTERM / SIGINT set the returned event (a clean stop); a second one aborts."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        # No printing here: a handler that writes to stdout while the main thread does raises
        # "reentrant call"; the run reports the stop itself when it ends.
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def print_epoch(line: EpochMetrics, total: int) -> None:
    def show(value: float | None) -> str:
        return "nan" if value is None else f"{value:.4g}"

    mark = " *" if line.best else ""
    print(
        f"epoch {line.epoch}/{total}  loss {show(line.train_loss)}  val MSE_c "
        f"{show(line.val_mse_c)}  FSE {show(line.val_fse)}  {line.seconds:.1f}s{mark}",
        flush=True,
    )


def run_job(job: Job, stop: threading.Event, quiet: bool, force: bool) -> TrainResult:
    action = "resuming" if job.resume else "training"
    print(f"{action} {job.kind} on {job.world.name} into {job.out}", flush=True)
    device_type = torch.device(job.config.device).type
    if job.config.precision == "bfloat16" and not bfloat16_pays(device_type):
        print(
            "bfloat16 asked for, but this CPU emulates it (no AMX, no AVX-512 BF16): the "
            "matmuls run in float32",
            flush=True,
        )
    # One bar per epoch, on a terminal (numbered within this invocation: a resumed run's
    # epoch count comes with the per-epoch lines).
    bars = Bars(lambda n: f"{job.kind} epoch {n}")
    try:
        return train(
            job.world,
            job.kind,
            job.config,
            job.out,
            resume=job.resume,
            progress=None if quiet else bars,
            on_epoch=None if quiet else lambda line: print_epoch(line, job.config.epochs),
            stop=stop,
            overwrite=force,
        )
    finally:
        bars.close()


def is_complete(job: Job) -> bool:
    """A recipe run needs no more training: it reached its epochs, or it ended by the same time
    budget it has now. A finished run may be shipped without ``last.pt`` (its weights, manifest
    and log are the result; the optimizer state of a spent schedule is of no use, and a
    HeavyGRU's is 20 MB): then its log says whether it is done."""
    if not (job.out / LAST_NAME).is_file():
        return _logged_complete(job)
    info = read_run(job.out)
    if info.epoch >= job.config.epochs:
        return True
    if job.config.budget_minutes is not None:
        return (info.cpu_seconds or info.seconds) >= job.config.budget_minutes * 60.0
    return info.stop_reason == "budget" and info.train_config.get("minutes") == job.config.minutes


def _logged_complete(job: Job) -> bool:
    """``is_complete`` from the metrics log, for a checkpoint without ``last.pt``."""
    if not (job.out / MANIFEST_NAME).is_file():
        return False
    lines = read_metrics(job.out / METRICS_NAME)
    if not lines:
        return False
    last = lines[-1]
    if last.epoch >= job.config.epochs:
        return True
    spent = last.cpu_seconds if last.cpu_seconds is not None else last.seconds
    return job.config.budget_minutes is not None and spent >= job.config.budget_minutes * 60.0


def resumable_now(job: Job, args: argparse.Namespace) -> Job:
    """A recipe job under ``--resume`` resumes if its folder holds ``last.pt`` when the job
    starts, not when the recipe was read: a second queue on the same recipe may have begun
    (and stopped) that run since, and training it from scratch would overwrite that work."""
    if args.recipe and args.resume:
        return job.model_copy(update={"resume": (job.out / LAST_NAME).is_file()})
    return job


def run_jobs(jobs: list[Job], args: argparse.Namespace) -> int:
    with stop_on_signals() as stop:
        for job in jobs:
            job = resumable_now(job, args)
            if args.recipe and args.resume and is_complete(job):
                print(f"{job.out}: already complete, skipped", flush=True)
                continue
            try:
                result = run_job(job, stop, args.quiet, args.force)
            except RunBusy:
                if not args.recipe:
                    raise
                # Two queues on one recipe (one per core) share its runs: each skips the run
                # the other is training and takes the next.
                print(f"{job.out}: being trained by another process, skipped", flush=True)
                continue
            best = result.best
            summary = f"best val MSE_c {best.val_mse_c:.4g} (epoch {best.epoch})" if best else ""
            epochs = counted(result.epochs, "epoch")
            if result.stop_reason == "signal":
                if best is None:
                    raise MepfrnnError(
                        f"stopped before the first epoch finished; no checkpoint in {job.out}"
                    )
                print(f"stopped after epoch {result.epochs}: {summary}, in {job.out}", flush=True)
                return 0
            if result.stop_reason == "budget" and not is_complete(job):
                # --minutes cut this invocation short of the run's CPU budget: not done
                print(
                    f"paused at the --minutes limit: {epochs}, {summary}, in {job.out} "
                    "(--resume continues it)",
                    flush=True,
                )
                continue
            print(
                f"done ({result.stop_reason}): {epochs}, {summary}, in {job.out}",
                flush=True,
            )
    return 0


def run_jobs_on_ray(jobs: list[Job], args: argparse.Namespace) -> int:
    """The recipe's unfinished runs as Ray tasks (mepfrnn.cluster); exit 1 if any failed."""
    from mepfrnn.cluster import RayRun, require_ray, run_on_ray

    require_ray()  # a missing extra is one line before anything else happens
    runs = []
    for job in (resumable_now(job, args) for job in jobs):
        if args.resume and is_complete(job):
            print(f"{job.out}: already complete, skipped", flush=True)
            continue
        runs.append(RayRun(job.world, job.kind, job.config, job.out, job.resume))
    outcomes = run_on_ray(runs, args.ray or None)
    failed = [o for o in outcomes if o.error is not None]
    print(f"Ray: {len(outcomes) - len(failed)} runs done, {len(failed)} failed", flush=True)
    return 1 if failed else 0


def run(args: argparse.Namespace) -> int:
    try:
        if args.resume and args.force:
            raise MepfrnnError("--resume and --force contradict each other; pick one")
        overrides = cli_overrides(args)
        if args.recipe_world and not args.recipe:
            raise MepfrnnError("--recipe-world needs --recipe")
        if args.ray is not None and not args.recipe:
            raise MepfrnnError("--ray runs the runs of a recipe: give --recipe")
        jobs = recipe_jobs(args, overrides) if args.recipe else [single_job(args, overrides)]
        if args.ray is not None:
            return run_jobs_on_ray(jobs, args)
        return run_jobs(jobs, args)
    except (MepfrnnError, KeyboardInterrupt):
        raise
    except Exception as error:  # the contract: one line on stderr, never a traceback
        if os.environ.get("MEPFRNN_DEBUG"):
            raise
        text = " ".join(str(error).split()) or "no message"
        print(f"mepfrnn: error: training failed: {type(error).__name__}: {text}", file=sys.stderr)
        return 1
