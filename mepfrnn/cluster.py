"""Training runs as Ray tasks, when one machine is not enough (``mepfrnn train --recipe R --ray``).

Ray is an optional extra (``pip install 'mepfrnn[cluster]'``); without ``--ray`` nothing here is
imported. Each run of a recipe becomes one Ray task with the run's resources (its CPU threads,
or a GPU for a CUDA device). A task gets the run folder's files (so ``--resume`` continues on
any worker) and trains in a temporary folder of its own; the files it ends with come back to the
driver and are written into the run's ``out`` folder through the same atomic writer as local
runs, so no shared file system is needed. A task that fails or whose worker dies is retried once
(Ray's ``max_retries``/``retry_exceptions``); a run that still fails is reported and the others go
on. ``mepfrnn evaluate --all --ray`` spreads the worlds the same way (one task per world). Each
run's per-epoch lines are printed by its worker and forwarded by Ray, prefixed with the
run; the driver prints every run as it finishes.

Point it at a cluster with ``--ray ADDRESS`` (``ray start --head`` on one machine,
``ray start --address HEAD:6379`` on the others); ``--ray`` alone starts a local Ray.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from filelock import FileLock, Timeout

from mepfrnn.atomic import atomic_write
from mepfrnn.errors import MepfrnnError
from mepfrnn.text import counted
from mepfrnn.train import LOCK_NAME, RUN_FILES, TrainConfig, train
from mepfrnn.world import World, world_from_json


def require_ray() -> Any:
    """The ``ray`` module, or a one-line error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise MepfrnnError("--ray needs Ray: pip install 'mepfrnn[cluster]'") from None
    return ray


def connect_ray(address: str | None, log_to_driver: bool = True) -> Any:
    """The ``ray`` module, started (``address`` None: a local Ray) or joined to the cluster at
    ``address`` unless this process already did."""
    ray = require_ray()
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=log_to_driver)
    return ray


@contextmanager
def worker_folder(config: TrainConfig, prefix: str) -> Iterator[tuple[Path, TrainConfig]]:
    """A temporary folder for one run on a Ray worker, and ``config`` with a relative
    ``data_dir`` moved into it (relative to the driver's folder, it means nothing on a worker)."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        if not Path(config.data_dir).is_absolute():
            config = config.model_copy(update={"data_dir": str(Path(tmp) / "data")})
        yield Path(tmp), config


@dataclass(frozen=True)
class RayRun:
    """One recipe run as the driver hands it to Ray."""

    world: World
    kind: str
    config: TrainConfig
    out: Path
    resume: bool


@dataclass(frozen=True)
class RayOutcome:
    """How a run on Ray ended: its summary, or the error that ended it after the retry."""

    run: RayRun
    epochs: int = 0
    best_val_mse_c: float | None = None
    stop_reason: str | None = None
    error: str | None = None


def pack(folder: Path) -> dict[str, bytes]:
    """The run files of ``folder`` (those that exist), by name."""
    return {name: (folder / name).read_bytes() for name in RUN_FILES if (folder / name).is_file()}


def unpack(files: dict[str, bytes], folder: Path) -> None:
    """Write run files into ``folder``, each atomically (metrics last: it names the epochs)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in sorted(files, key=lambda n: n == "metrics.jsonl"):
        if name not in RUN_FILES:
            raise MepfrnnError(f"a Ray task returned an unexpected file '{name}'")
        data = files[name]
        atomic_write(folder / name, lambda handle, data=data: handle.write(data))


def train_task(
    world_json: str, kind: str, config_json: str, files: dict[str, bytes], resume: bool
) -> tuple[dict[str, bytes], dict[str, Any]]:
    """What a Ray worker runs: the run in a temporary folder, its files and summary back."""
    world = world_from_json(world_json, "Ray task (world)")
    config = TrainConfig.model_validate_json(config_json)
    label = f"{kind} on {world.name}"
    with worker_folder(config, "mepfrnn-ray-") as (tmp, config):
        out = tmp / "run"
        if files:
            unpack(files, out)

        def on_epoch(line: Any) -> None:
            print(f"{label}: epoch {line.epoch}  val MSE_c {line.val_mse_c}", flush=True)

        result = train(
            world, kind, config, out, resume=resume, on_epoch=on_epoch, overwrite=not resume
        )
        summary = {
            "epochs": result.epochs,
            "best": result.best.val_mse_c if result.best else None,
            "stop_reason": result.stop_reason,
        }
        return pack(out), summary


def run_on_ray(runs: Sequence[RayRun], address: str | None) -> list[RayOutcome]:
    """Train every run as a Ray task (see the module docstring); the outcomes in finishing
    order. ``address`` None starts a local Ray, else joins that cluster."""
    ray = connect_ray(address)
    task = ray.remote(train_task)
    pending: dict[Any, RayRun] = {}
    for run in runs:
        gpu = run.config.device.startswith("cuda")
        ref = task.options(
            num_cpus=run.config.threads or 1,
            num_gpus=1 if gpu else 0,
            max_retries=1,
            retry_exceptions=True,
            name=f"train {run.kind} on {run.world.name}",
        ).remote(
            run.world.to_json(),
            run.kind,
            run.config.model_dump_json(),
            pack(run.out) if run.resume else {},
            run.resume,
        )
        pending[ref] = run
        print(f"queued on Ray: {run.kind} on {run.world.name} -> {run.out}", flush=True)
    outcomes: list[RayOutcome] = []
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        run = pending.pop(done[0])
        try:
            files, summary = ray.get(done[0])
        except Exception as error:  # the task failed twice, or its worker died twice
            message = " ".join(str(error).split())[-300:] or type(error).__name__
            outcomes.append(RayOutcome(run, error=message))
            print(f"failed on Ray: {run.kind} on {run.world.name}: {message}", flush=True)
            continue
        _write_back(files, run.out)
        outcome = RayOutcome(
            run, summary["epochs"], summary["best"], summary["stop_reason"], error=None
        )
        outcomes.append(outcome)
        best = "none" if outcome.best_val_mse_c is None else f"{outcome.best_val_mse_c:.4g}"
        print(
            f"done on Ray ({outcome.stop_reason}): {run.kind} on {run.world.name}, "
            f"{counted(outcome.epochs, 'epoch')}, best val MSE_c {best}, in {run.out}",
            flush=True,
        )
    return outcomes


def _write_back(files: dict[str, bytes], out: Path) -> None:
    """The run's files into ``out``, holding the run folder's lock like a local run."""
    out.mkdir(parents=True, exist_ok=True)
    lock = FileLock(out / LOCK_NAME)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise MepfrnnError(f"{out} is being written by another training run") from None
    try:
        unpack(files, out)
    finally:
        lock.release()


def evaluate_task(world_json: str, config_json: str) -> Any:
    """What a Ray worker runs for ``evaluate --all --ray``: one world's tables."""
    from mepfrnn.results import ResultsConfig, evaluate_world

    world = world_from_json(world_json, "Ray task (world)")
    config = ResultsConfig.model_validate_json(config_json)
    return evaluate_world(world, config, lambda line: print(f"{world.name}: {line}", flush=True))


def evaluate_on_ray(worlds: Sequence[World], config: Any, address: str | None) -> Iterator[Any]:
    """:func:`mepfrnn.results.evaluate_world` of every world as a Ray task, yielding each
    world's results as it finishes (a failed world raises after the retry). Workers read the
    checkpoints at ``config.checkpoints`` (the same path on every machine, or the shipped ones
    of an installed mepfrnn)."""
    ray = connect_ray(address)
    task = ray.remote(evaluate_task).options(
        num_cpus=1, max_retries=1, retry_exceptions=True, name="evaluate world"
    )
    config_json = config.model_dump_json()
    pending = {task.remote(world.to_json(), config_json): world for world in worlds}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        world = pending.pop(done[0])
        try:
            yield ray.get(done[0])
        except Exception as error:
            message = " ".join(str(error).split())[-300:] or type(error).__name__
            raise MepfrnnError(f"evaluating {world.name} on Ray failed: {message}") from None
