"""Training of the neural filters with the paper's recipe, a live metrics log and checkpoints.

One run lives in one directory ``out_dir``:

* ``metrics.jsonl`` - one JSON object per finished epoch (:class:`EpochMetrics`), flushed as it
  is written, so the app can plot it live;
* ``manifest.json`` + ``weights.pt`` - the best model so far (by validation MSE_c), rewritten
  atomically whenever it improves (see :mod:`mepfrnn.checkpoint`);
* ``last.pt`` - the full training state after the last finished epoch (model, optimizer, RNG,
  epoch, elapsed seconds), written atomically; ``resume=True`` continues from it.

A run stops at ``epochs`` (total, counting resumed epochs), at the ``minutes`` budget of this
invocation (the epoch in progress is cut short, validated and logged), or when ``stop`` is set
(a signal: the epoch in progress is dropped and the directory stays as after the last finished
epoch).
"""

from __future__ import annotations

import json
import math
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from filelock import FileLock, Timeout
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mepfrnn.atomic import atomic_write_text
from mepfrnn.checkpoint import (
    MANIFEST_NAME,
    WEIGHTS_NAME,
    BestMetrics,
    DataSizes,
    Manifest,
    WeightsDtype,
    atomic_torch_save,
    git_commit,
    model_class,
    read_manifest,
    safe_torch_load,
    save_checkpoint,
)
from mepfrnn.data import load_or_simulate
from mepfrnn.devices import machine_name, resolve_device
from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.memory import check_fits
from mepfrnn.metrics import LOSSES, fse, mse_c
from mepfrnn.models.base import NeuralModel, Precision
from mepfrnn.progress import ProgressCallback
from mepfrnn.simulate import Trajectories
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, world_from_json

METRICS_NAME = "metrics.jsonl"
LOCK_NAME = ".lock"  # held by the run writing the folder (filelock: released even on a kill)
LAST_NAME = "last.pt"
RUN_FILES = (MANIFEST_NAME, WEIGHTS_NAME, LAST_NAME, METRICS_NAME)
LAST_FORMAT = 1


class RunBusy(MepfrnnError):
    """The run folder is locked by another training process."""


StopReason = Literal["epochs", "budget", "signal"]
# Changing one of these would make a resumed run a different experiment.
RESUME_FIXED = ("train_size", "val_size", "seed", "model_args", "sim")


class TrainConfig(BaseModel):
    """Every training setting; the defaults are the paper's recipe."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=(), allow_inf_nan=False)

    epochs: int = Field(5000, gt=0, description="total epochs of the run (resume counts on)")
    minutes: float | None = Field(
        None, gt=0, description="wall-clock budget of this invocation in minutes (None: none)"
    )
    train_size: int = Field(8000, gt=0, description="training trajectories")
    val_size: int = Field(1000, gt=0, description="validation trajectories")
    batch_size: int = Field(150, gt=0, description="trajectories per optimizer step")
    val_batch_size: int = Field(500, gt=0, description="trajectories per validation forward")
    optimizer: Literal["rmsprop", "adam"] = Field("rmsprop", description="optimizer")
    lr: float = Field(5e-4, gt=0, description="learning rate")
    grad_clip: float | None = Field(
        1.0, gt=0, description="max global gradient norm (None: no clipping)"
    )
    beta: float = Field(0.1, ge=0, description="heading weight in the loss")
    loss: Literal["wmse", "wmse_wrapped", "loss_l"] | None = Field(
        None,
        description="training loss (None: the model's own, as the paper: loss_l for mePFRNN, "
        "the unwrapped wmse for the baselines)",
    )
    seed: int = Field(
        0, ge=0, lt=2**63, description="model initialisation, shuffling and validation sampling"
    )
    device: str = Field("cpu", description="torch device, e.g. cpu or cuda")
    threads: int | None = Field(None, gt=0, description="torch CPU threads (None: torch default)")
    dtype: WeightsDtype = Field("float32", description="storage dtype of checkpoint parameters")
    precision: Precision = Field(
        "float32", description="matmul precision: float32, or bfloat16 autocast (float32 state)"
    )
    budget_minutes: float | None = Field(
        None,
        gt=0,
        description="total CPU-minutes (process time) of the run over all resumes (None: none)",
    )
    lr_schedule: Literal["constant", "cosine"] = Field(
        "constant", description="cosine: decay to lr/20 over budget_minutes (or minutes)"
    )
    warmup_steps: int = Field(0, ge=0, description="optimizer steps of linear lr warm-up")
    curriculum_steps: int | None = Field(
        None,
        gt=0,
        description="train on the first N steps of each trajectory, growing to all of them "
        "over the first half of the schedule (None: always all)",
    )
    data_dir: str = Field("data", description="cache directory of simulated data sets")
    model_args: dict[str, Any] = Field(
        default_factory=dict, description="model Config overrides (JSON object)"
    )
    sim: SimConfig = Field(default_factory=SimConfig, description="simulation (JSON object)")


# The ``fast`` recipe option (``mepfrnn train --fast``): every change that won the ablation of
# docs/training.md, as TrainConfig overrides on top of the paper's recipe.
FAST_RECIPE: dict[str, Any] = {
    "precision": "bfloat16",
    "optimizer": "adam",
    "lr": 2e-3,
    "lr_schedule": "cosine",
    "warmup_steps": 20,
    "curriculum_steps": 20,
}


def recipe_of(train_config: dict[str, Any]) -> str:
    """Which recipe a run's saved TrainConfig used: ``fast`` (every setting of
    :data:`FAST_RECIPE` but the precision, which falls back to float32 where bfloat16 does not
    pay), ``fast, lr X`` (the same at another peak learning rate), ``paper`` (those settings at
    TrainConfig's defaults, the paper's), else ``custom``."""

    def uses(settings: dict[str, Any]) -> bool:
        defaults = {key: TrainConfig.model_fields[key].default for key in settings}
        return all(
            train_config.get(key, defaults[key]) == value
            for key, value in settings.items()
            if key != "precision"
        )

    if uses(FAST_RECIPE):
        return "fast"
    if uses({key: value for key, value in FAST_RECIPE.items() if key != "lr"}):
        return f"fast, lr {train_config.get('lr', TrainConfig.model_fields['lr'].default):g}"
    if uses({key: TrainConfig.model_fields[key].default for key in FAST_RECIPE}):
        return "paper"
    return "custom"


def schedule_fraction(config: TrainConfig, seconds: float) -> float:
    """How far through its schedule a run is, 0..1: CPU seconds against ``budget_minutes``, or
    wall seconds against ``minutes`` (no horizon: 0)."""
    horizon = config.budget_minutes or config.minutes
    return min(1.0, seconds / (horizon * 60.0)) if horizon else 0.0


def learning_rate(config: TrainConfig, step: int, seconds: float) -> float:
    """The learning rate of optimizer step ``step`` (0-based) after ``seconds`` of training."""
    lr = config.lr
    if config.lr_schedule == "cosine":
        floor, fraction = 0.05, schedule_fraction(config, seconds)
        lr *= floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * fraction))
    if config.warmup_steps and step < config.warmup_steps:
        lr *= (step + 1) / config.warmup_steps
    return lr


def sequence_steps(config: TrainConfig, total: int, seconds: float) -> int:
    """Trajectory steps to train on now: the curriculum grows from ``curriculum_steps`` to all
    ``total`` over the first half of the schedule."""
    if config.curriculum_steps is None or config.curriculum_steps >= total:
        return total
    grown = min(1.0, 2.0 * schedule_fraction(config, seconds))
    start = config.curriculum_steps
    return min(total, math.ceil(start + grown * (total - start)))


class EpochMetrics(BaseModel):
    """One line of ``metrics.jsonl``. Non-finite values are written as null."""

    epoch: int  # epochs finished, 1-based
    train_loss: float | None  # mean training loss over the epoch's batches
    val_mse_c: float | None
    val_fse: float | None
    seconds: float  # elapsed training time of the run (all invocations)
    best: bool  # this epoch wrote a new best checkpoint
    best_val_mse_c: float | None  # the best validation MSE_c so far
    lr: float
    partial: bool = False  # cut short by the time budget
    cpu_seconds: float | None = None  # process CPU time of the run (all invocations)
    warmup_seconds: float | None = None  # first step's extra time in this invocation (compile)
    sequence_steps: int | None = None  # trajectory steps trained on (curriculum)
    matmul_precision: Precision | None = None  # what the matmuls really ran in (bfloat16_pays)
    machine: str | None = None  # where this epoch ran (devices.machine_name)


def read_metrics(path: Path) -> list[EpochMetrics]:
    """The epochs logged in a ``metrics.jsonl`` (a missing file: none; a torn or foreign line,
    e.g. the last one after a kill, is skipped)."""
    path = Path(path)
    if not path.is_file():
        return []
    lines: list[EpochMetrics] = []
    for text in path.read_text(errors="replace").splitlines():
        try:
            lines.append(EpochMetrics.model_validate_json(text))
        except ValidationError:
            continue
    return lines


@dataclass
class TrainResult:
    """How a run ended."""

    out_dir: Path
    epochs: int
    best: BestMetrics | None
    stop_reason: StopReason
    seconds: float


class _Stopped(Exception):
    """Raised inside data simulation when a stop was requested."""


# --- small pieces ---------------------------------------------------------------------------


def normalization_stats(data: Trajectories) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of [motion, measurement] over every step of every training trajectory."""
    inputs = torch.cat([data.motions, data.measurements], -1).reshape(
        -1, 3 + data.measurements.shape[-1]
    )
    return inputs.mean(0), inputs.std(0)


def build_model(kind: str, world: World, config: TrainConfig) -> NeuralModel:
    """A fresh model of ``kind`` with ``config.model_args`` (one-line error on bad args)."""
    cls = model_class(kind)
    try:
        model_config = cls.Config(**config.model_args)  # type: ignore[attr-defined]
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, f"{kind} model config")) from None
    except TypeError as error:
        raise MepfrnnError(f"{kind} model config: {error}") from None
    with torch.device("meta"):  # the size first, without allocating a byte
        size = sum(p.numel() for p in cls(model_config, world, config.sim).parameters())
    # Training holds each parameter four times in float32 (weight, gradient, two Adam moments).
    check_fits(
        TRAINING_BYTES_PER_PARAMETER * size,
        f"training a {size:,}-parameter {kind}",
        "use a smaller world or model",
    )
    return cls(model_config, world, config.sim)


#: float32 weight, gradient and the optimizer's two moments.
TRAINING_BYTES_PER_PARAMETER = 16


def make_optimizer(model: NeuralModel, config: TrainConfig) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    if config.optimizer == "adam":
        return torch.optim.Adam(params, lr=config.lr)
    return torch.optim.RMSprop(params, lr=config.lr)


def _warmup(step_times: list[float]) -> float | None:
    """The first step's time beyond the median step's: compile and warm-up, in seconds."""
    if len(step_times) < 2:
        return None
    rest = sorted(step_times[1:])
    return round(max(0.0, step_times[0] - rest[len(rest) // 2]), 3)


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


@torch.no_grad()
def validate(
    model: NeuralModel, data: Trajectories, batch_size: int, seed: int
) -> tuple[float, float]:
    """Mean validation MSE_c and FSE, in eval mode, with the model's sampling seeded so that
    epochs are compared on the same noise."""
    was_training = model.training
    previous = model.generator
    device = model.input_mean.device
    model.eval()
    model.generator = torch.Generator(device=device).manual_seed(seed)
    total_mse = total_fse = 0.0
    try:
        for start in range(0, len(data), batch_size):
            chunk = data.subset(slice(start, start + batch_size))
            estimates = model(chunk.motions, chunk.measurements).estimates
            total_mse += float(mse_c(estimates, chunk.states).sum())
            total_fse += float(fse(estimates, chunk.states).sum())
    finally:
        model.generator = previous
        model.train(was_training)
    return total_mse / len(data), total_fse / len(data)


def has_run(out_dir: Path) -> bool:
    """Whether ``out_dir`` already holds files of a training run (an empty metrics log, left by
    a run that stopped before its first epoch, does not count)."""
    out_dir = Path(out_dir)
    metrics = out_dir / METRICS_NAME
    if metrics.is_file() and metrics.stat().st_size > 0:
        return True
    return any((out_dir / name).exists() for name in RUN_FILES if name != METRICS_NAME)


def clear_run(out_dir: Path) -> None:
    """Delete a run's files, the manifest first so the directory never looks half valid."""
    for name in RUN_FILES:
        (Path(out_dir) / name).unlink(missing_ok=True)


# --- the training state (last.pt) -----------------------------------------------------------


class RunInfo(BaseModel):
    """What ``last.pt`` says about a run, without its tensors."""

    kind: str
    world: dict[str, Any]
    world_fingerprint: str
    train_config: dict[str, Any]
    epoch: int
    seconds: float
    cpu_seconds: float | None = None
    stop_reason: str | None = None

    def world_model(self) -> World:
        return world_from_json(json.dumps(self.world), "training state (world)")


def _load_last(out_dir: Path) -> dict[str, Any]:
    path = Path(out_dir) / LAST_NAME
    if not path.is_file():
        raise MepfrnnError(f"nothing to resume in {out_dir}: no {LAST_NAME}")
    state = safe_torch_load(path, "training state")
    if not isinstance(state, dict) or state.get("format_version") != LAST_FORMAT:
        raise MepfrnnError(f"corrupt training state {path}: unknown layout")
    return state


def _run_info(state: dict[str, Any], out_dir: Path) -> RunInfo:
    try:
        return RunInfo.model_validate(state)
    except ValidationError as error:
        raise MepfrnnError(
            describe_validation_error(error, f"corrupt training state {out_dir / LAST_NAME}")
        ) from None


def read_run(out_dir: Path) -> RunInfo:
    """The run recorded in ``out_dir/last.pt`` (kind, world, config, epochs, how it ended)."""
    return _run_info(_load_last(out_dir), Path(out_dir))


def _check_resume(
    info: RunInfo, kind: str, world: World, config: TrainConfig, out_dir: Path
) -> None:
    if info.kind != kind:
        raise MepfrnnError(f"cannot resume {out_dir}: it trains '{info.kind}', not '{kind}'")
    if info.world_fingerprint != world.fingerprint():
        raise MepfrnnError(
            f"cannot resume {out_dir}: it was trained on world '{info.world.get('name')}' "
            f"(fingerprint {info.world_fingerprint}), not on '{world.name}' "
            f"(fingerprint {world.fingerprint()})"
        )
    saved = TrainConfig.model_validate(info.train_config).model_dump()
    given = config.model_dump()
    for name in RESUME_FIXED:
        if saved[name] != given[name]:
            raise MepfrnnError(
                f"cannot resume {out_dir}: {name} differs from the run's "
                f"({saved[name]} there, {given[name]} now); start a new run instead"
            )


def _resume_best(out_dir: Path, kind: str, state_best: dict[str, Any] | None) -> BestMetrics | None:
    """The best metrics of the checkpoint on disk (it may be one epoch newer than last.pt)."""
    try:
        manifest = read_manifest(out_dir)
        if manifest.kind == kind:
            return manifest.best
    except MepfrnnError:
        pass
    return BestMetrics.model_validate(state_best) if state_best else None


def _rewrite_metrics(path: Path, keep_epochs: int) -> None:
    """Keep the metrics lines of the epochs up to ``keep_epochs`` (after a resume)."""
    lines: list[str] = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                if int(json.loads(line)["epoch"]) <= keep_epochs:
                    lines.append(line)
            except (ValueError, KeyError, TypeError):
                continue  # a torn last line after a kill
    text = "".join(f"{line}\n" for line in lines)
    atomic_write_text(path, text)


# --- the loop -------------------------------------------------------------------------------


class _Clock:
    """The run's time: wall seconds (all invocations), CPU seconds of training (process time,
    data loading excluded) and the optimizer step count, continued from ``last.pt``."""

    def __init__(self, state: dict[str, Any] | None) -> None:
        self.wall0 = float(state["seconds"]) if state else 0.0
        self.cpu0 = float(state.get("cpu_seconds", self.wall0)) if state else 0.0
        self.step = int(state.get("step", 0)) if state else 0
        self.started = time.perf_counter()
        self.cpu_started = time.process_time()

    def start_training(self) -> None:
        self.cpu_started = time.process_time()

    def wall(self) -> float:
        return self.wall0 + time.perf_counter() - self.started

    def invocation(self) -> float:
        return time.perf_counter() - self.started

    def cpu(self) -> float:
        return self.cpu0 + time.process_time() - self.cpu_started


def _open_run(
    out_dir: Path, kind: str, world: World, config: TrainConfig, resume: bool, overwrite: bool
) -> dict[str, Any] | None:
    """The run-folder policy: the saved state when resuming; refuse to overwrite a run unless
    asked. Nothing on disk changes here."""
    if resume:
        state = _load_last(out_dir)
        _check_resume(_run_info(state, out_dir), kind, world, config, out_dir)
        return state
    if has_run(out_dir) and not overwrite:
        raise MepfrnnError(
            f"{out_dir} already holds a training run; resume it or choose to overwrite it"
        )
    return None


def _load_data(
    world: World, config: TrainConfig, device: torch.device, stopping: Callable[[], bool]
) -> tuple[Trajectories, Trajectories]:
    """The training and validation splits (cached, else simulated) on ``device``; raises
    ``_Stopped`` when a stop is asked for while simulating."""

    def data_progress(done: int, total: int) -> None:
        if stopping():
            raise _Stopped

    data_dir = Path(config.data_dir)
    splits = [
        load_or_simulate(world, split, size, config.sim, data_dir, data_progress).to(device)
        for split, size in (("train", config.train_size), ("val", config.val_size))
    ]
    return splits[0], splits[1]


def _restore(
    model: NeuralModel, optimizer: torch.optim.Optimizer, state: dict[str, Any], out_dir: Path
) -> None:
    try:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, ValueError, KeyError) as error:
        raise MepfrnnError(
            f"cannot resume {out_dir}: its {LAST_NAME} does not fit the model ({error})"
        ) from None
    torch.set_rng_state(state["rng"])


@dataclass
class _EpochResult:
    loss_sum: float = 0.0
    loss_count: int = 0
    cut: bool = False  # ended early by a time budget
    stopped: bool = False  # ended by the stop event
    sequence_steps: int = 0


def _train_epoch(
    model: NeuralModel,
    optimizer: torch.optim.Optimizer,
    loss_fn: Callable[..., torch.Tensor],
    data: Trajectories,
    config: TrainConfig,
    epoch: int,
    clock: _Clock,
    out_of_time: Callable[[], bool],
    stopping: Callable[[], bool],
    step_times: list[float],
    progress: ProgressCallback | None,
) -> _EpochResult:
    """One pass over the shuffled training set (the paper's recipe plus the schedule,
    curriculum and precision options); stops early on a budget or the stop event."""
    n, total_steps = len(data), data.states.shape[1]
    num_batches = math.ceil(n / config.batch_size)
    shuffle = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
    order = torch.randperm(n, generator=shuffle).to(data.states.device)
    params = [p for p in model.parameters() if p.requires_grad]
    model.train()
    result = _EpochResult(sequence_steps=total_steps)
    for index in range(num_batches):
        if stopping():
            result.stopped = True
            return result
        step_started = time.perf_counter()
        elapsed = clock.cpu() if config.budget_minutes is not None else clock.wall()
        steps = result.sequence_steps = sequence_steps(config, total_steps, elapsed)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, clock.step, elapsed)
        batch = data.subset(order[index * config.batch_size : (index + 1) * config.batch_size])
        estimates = model(batch.motions[:, :steps], batch.measurements[:, :steps]).estimates
        loss = loss_fn(estimates, batch.states[:, :steps], beta=config.beta)
        optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            optimizer.step()
            clock.step += 1
            result.loss_sum += float(loss.detach()) * len(batch)
            result.loss_count += len(batch)
        step_times.append(time.perf_counter() - step_started)
        running = result.loss_sum / result.loss_count if result.loss_count else float("nan")
        if progress is not None:
            progress(index + 1, num_batches, f"loss {running:.4g}")
        if out_of_time():
            result.cut = index + 1 < num_batches
            break
    if result.loss_count == 0:
        raise MepfrnnError(
            f"training diverged: every batch of epoch {epoch + 1} had a non-finite loss "
            "(try a smaller --lr or --grad-clip)"
        )
    return result


def _save_last(
    out_dir: Path,
    kind: str,
    world: World,
    config: TrainConfig,
    epoch: int,
    clock: _Clock,
    reason: StopReason | None,
    best: BestMetrics | None,
    model: NeuralModel,
    optimizer: torch.optim.Optimizer,
) -> None:
    """``last.pt``: everything ``--resume`` needs, written atomically."""
    atomic_torch_save(
        {
            "format_version": LAST_FORMAT,
            "kind": kind,
            "world": json.loads(world.to_json()),
            "world_fingerprint": world.fingerprint(),
            "train_config": config.model_dump(mode="json"),
            "epoch": epoch,
            "seconds": clock.wall(),
            "cpu_seconds": clock.cpu(),
            "step": clock.step,
            "stop_reason": reason or ("epochs" if epoch >= config.epochs else None),
            "best": best.model_dump() if best else None,
            "model": model.state_dict(),
            "optimizer": compact_optimizer_state(optimizer.state_dict()),
            "rng": torch.get_rng_state(),
        },
        out_dir / LAST_NAME,
    )


def compact_optimizer_state(state: dict[str, Any]) -> dict[str, Any]:
    """The optimizer's per-parameter moments in bfloat16 (same exponent range as float32, half
    the bytes): ``last.pt`` of runs in progress is committed, and ``load_state_dict`` casts the
    moments back to the parameters' float32. Weights and the step counts stay exact."""
    compact = {}
    for index, values in state["state"].items():
        compact[index] = {
            name: value.to(torch.bfloat16)
            if isinstance(value, torch.Tensor) and value.is_floating_point() and value.numel() > 1
            else value
            for name, value in values.items()
        }
    return {**state, "state": compact}


def train(
    world: World,
    kind: str,
    config: TrainConfig,
    out_dir: Path,
    resume: bool = False,
    progress: ProgressCallback | None = None,
    on_epoch: Callable[[EpochMetrics], None] | None = None,
    stop: threading.Event | None = None,
    overwrite: bool = False,
) -> TrainResult:
    """Train a ``kind`` model on ``world`` into ``out_dir`` (see the module docstring).

    ``resume`` continues from ``out_dir/last.pt``; otherwise ``out_dir`` must not hold a run
    unless ``overwrite``. ``progress(batch, batches, note)`` is called after every optimizer
    step (the command draws it as a bar); ``on_epoch`` gets every
    metrics line; setting ``stop`` ends the run at the next optimizer step.
    """
    out_dir = Path(out_dir)
    cls = model_class(kind)
    device = resolve_device(config.device)
    if out_dir.exists() and not out_dir.is_dir():
        raise MepfrnnError(f"output {out_dir} exists and is not a directory")
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise MepfrnnError(f"cannot create the run folder {out_dir}: {error.strerror}") from None
    # One writer per run folder: a second `train` into the same --out is refused at once.
    lock = FileLock(out_dir / LOCK_NAME)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise RunBusy(
            f"{out_dir} is being written by another training run; wait for it or pick another --out"
        ) from None
    try:
        return _train_locked(
            world, kind, cls, device, config, out_dir, resume, progress, on_epoch, stop, overwrite
        )
    finally:
        lock.release()
        if created and [p.name for p in out_dir.iterdir()] == [LOCK_NAME]:
            shutil.rmtree(out_dir, ignore_errors=True)  # refused before writing: leave no trace


def _train_locked(
    world: World,
    kind: str,
    cls: type[NeuralModel],
    device: torch.device,
    config: TrainConfig,
    out_dir: Path,
    resume: bool,
    progress: ProgressCallback | None,
    on_epoch: Callable[[EpochMetrics], None] | None,
    stop: threading.Event | None,
    overwrite: bool,
) -> TrainResult:
    """:func:`train` once the run folder is locked."""
    if config.threads:
        torch.set_num_threads(config.threads)
    state = _open_run(out_dir, kind, world, config, resume, overwrite)
    clock = _Clock(state)
    epoch = int(state["epoch"]) if state else 0
    torch.manual_seed(config.seed)
    model = build_model(kind, world, config)  # before touching files: a bad config fails here
    model.precision = config.precision
    commit = git_commit()
    machine = machine_name()
    if state is None:
        clear_run(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics_path = out_dir / METRICS_NAME
    _rewrite_metrics(metrics_path, epoch)

    def stopping() -> bool:
        return stop is not None and stop.is_set()

    previous_best = _resume_best(out_dir, kind, state.get("best")) if state else None
    try:
        train_data, val_data = _load_data(world, config, device, stopping)
    except _Stopped:
        return TrainResult(out_dir, epoch, previous_best, "signal", clock.wall0)

    clock.start_training()  # the CPU budget counts training, not data loading
    model.set_normalization(*normalization_stats(train_data))
    model.to(device)
    optimizer = make_optimizer(model, config)
    best = previous_best
    if state is not None:
        _restore(model, optimizer, state, out_dir)
    else:
        # An epoch-0 last.pt before any checkpoint: a kill after the first best checkpoint but
        # before the first epoch's last.pt still leaves a run that --resume continues (and
        # _resume_best keeps that checkpoint unless the rerun epoch beats it).
        _save_last(out_dir, kind, world, config, epoch, clock, None, best, model, optimizer)

    loss_fn = LOSSES[config.loss or cls.loss_name]
    wall_budget = config.minutes * 60.0 if config.minutes is not None else None
    cpu_budget = config.budget_minutes * 60.0 if config.budget_minutes is not None else None

    def out_of_time() -> bool:
        """This invocation's wall-clock ``minutes`` or the run's CPU ``budget_minutes`` spent."""
        wall = wall_budget is not None and clock.invocation() >= wall_budget
        return wall or (cpu_budget is not None and clock.cpu() >= cpu_budget)

    spent_before = cpu_budget is not None and clock.cpu0 >= cpu_budget
    stopped = False
    step_times: list[float] = []  # this invocation's optimizer steps (warm-up report)
    first_epoch = True
    while epoch < config.epochs and not spent_before:
        done = _train_epoch(
            model,
            optimizer,
            loss_fn,
            train_data,
            config,
            epoch,
            clock,
            out_of_time,
            stopping,
            step_times,
            progress,
        )
        if done.stopped:
            stopped = True
            break
        val_mse, val_fse = validate(model, val_data, config.val_batch_size, config.seed)
        epoch += 1
        improved = math.isfinite(val_mse) and (best is None or val_mse < best.val_mse_c)
        if improved:
            best = BestMetrics(val_mse_c=val_mse, val_fse=val_fse, epoch=epoch)
            manifest = Manifest.for_model(
                model,
                world,
                config.sim,
                data=DataSizes(train=config.train_size, val=config.val_size),
                epochs=epoch,
                best=best,
                train_config=config.model_dump(mode="json"),
                dtype=config.dtype,
                commit=commit,
            )
            save_checkpoint(out_dir, model, manifest)
        reason: StopReason | None = "budget" if out_of_time() and epoch < config.epochs else None
        _save_last(out_dir, kind, world, config, epoch, clock, reason, best, model, optimizer)
        line = EpochMetrics(
            epoch=epoch,
            train_loss=_finite(done.loss_sum / done.loss_count),
            val_mse_c=_finite(val_mse),
            val_fse=_finite(val_fse),
            seconds=round(clock.wall(), 3),
            best=improved,
            best_val_mse_c=best.val_mse_c if best else None,
            lr=optimizer.param_groups[0]["lr"],
            partial=done.cut,
            cpu_seconds=round(clock.cpu(), 3),
            warmup_seconds=_warmup(step_times) if first_epoch else None,
            sequence_steps=done.sequence_steps,
            matmul_precision=model.matmul_precision(config.batch_size),
            machine=machine,
        )
        first_epoch = False
        with metrics_path.open("a") as handle:
            handle.write(line.model_dump_json() + "\n")
            handle.flush()
        if on_epoch is not None:
            on_epoch(line)
        if reason == "budget":
            break
    # Why the loop ended: a signal, all epochs run (also when a budget was given but not
    # spent), or else the budget.
    stop_reason: StopReason = (
        "signal" if stopped else "epochs" if epoch >= config.epochs else "budget"
    )
    return TrainResult(out_dir, epoch, best, stop_reason, clock.wall())


__all__ = [
    "EpochMetrics",
    "read_metrics",
    "RunInfo",
    "TrainConfig",
    "TrainResult",
    "clear_run",
    "has_run",
    "normalization_stats",
    "read_run",
    "train",
    "validate",
]
