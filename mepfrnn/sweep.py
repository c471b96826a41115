"""Hyper-parameter sweeps on Ray Tune (``mepfrnn sweep``), with early stopping of bad trials.

Each trial is one ordinary :func:`mepfrnn.train.train` run with some training options changed
(a grid over e.g. ``lr``, ``batch_size``, ``curriculum_steps``); every epoch reports its
validation MSE_c to Tune, and the ASHA scheduler stops trials that fall behind after
``grace_epochs``. Each improvement is saved as a Tune checkpoint (the run folder's files); the
best trial's best checkpoint is written to ``out`` as a normal checkpoint folder (manifest,
weights, metrics, last.pt), through the atomic writer. Tune keeps its trial logs under
``storage`` (on a cluster that must be a folder every machine sees, or cloud storage: Ray's
rule for Tune checkpoints). Needs the ``cluster`` extra (Ray).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from mepfrnn.cluster import connect_ray, pack, unpack, worker_folder
from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.train import EpochMetrics, TrainConfig, train
from mepfrnn.world import World


@dataclass(frozen=True)
class SweepResult:
    """The best trial's options and score, and every trial's (options, best score, epochs)."""

    best_options: dict[str, Any]
    best_val_mse_c: float
    trials: list[tuple[dict[str, Any], float, int]]


def trial_config(base: TrainConfig, options: dict[str, Any]) -> TrainConfig:
    """``base`` with a trial's options, validated like any training config."""
    try:
        return TrainConfig.model_validate({**base.model_dump(), **options})
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, "sweep options")) from None


def sweep(
    world: World,
    kind: str,
    base: TrainConfig,
    grid: dict[str, list[Any]],
    out: Path,
    storage: Path,
    address: str | None = None,
    grace_epochs: int = 1,
) -> SweepResult:
    """Train one trial per point of ``grid`` on Ray Tune; the best checkpoint into ``out``."""
    if not grid:
        raise MepfrnnError("a sweep needs at least one option with values to try")
    for values in _points(grid):
        trial_config(base, values)  # every point is valid before anything trains
    connect_ray(address, log_to_driver=False)
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler

    def trainable(options: dict[str, Any]) -> None:
        config = trial_config(base, options)
        with worker_folder(config, "mepfrnn-trial-") as (tmp, config):
            run = tmp / "run"

            def on_epoch(line: EpochMetrics) -> None:
                score = line.val_mse_c if line.val_mse_c is not None else math.inf
                checkpoint = tune.Checkpoint.from_directory(str(run)) if line.best else None
                tune.report({"val_mse_c": score, "epoch": line.epoch}, checkpoint=checkpoint)

            train(world, kind, config, run, on_epoch=on_epoch)

    tuner = tune.Tuner(
        tune.with_resources(trainable, {"cpu": base.threads or 1}),
        param_space={name: tune.grid_search(values) for name, values in grid.items()},
        tune_config=tune.TuneConfig(
            metric="val_mse_c",
            mode="min",
            scheduler=ASHAScheduler(
                time_attr="epoch", max_t=base.epochs, grace_period=max(1, grace_epochs)
            ),
        ),
        run_config=tune.RunConfig(
            name=f"sweep-{kind}-{world.name}",
            storage_path=str(Path(storage).resolve()),
            failure_config=tune.FailureConfig(max_failures=1),
            verbose=0,
        ),
    )
    results = tuner.fit()
    trials = []
    for result in results:
        frame = result.metrics_dataframe
        best = float(frame["val_mse_c"].min()) if frame is not None and len(frame) else math.inf
        epochs = int(frame["epoch"].max()) if frame is not None and len(frame) else 0
        trials.append(({k: result.config[k] for k in grid}, best, epochs))
    best = results.get_best_result(metric="val_mse_c", mode="min", scope="all")
    if best.checkpoint is None:
        raise MepfrnnError("no trial of the sweep finished an epoch with a finite score")
    with best.checkpoint.as_directory() as folder:
        files = pack(Path(folder))
    unpack(files, Path(out))
    options = {k: best.config[k] for k in grid}
    return SweepResult(options, min(t[1] for t in trials if t[0] == options), trials)


def _points(grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    points: list[dict[str, Any]] = [{}]
    for name, values in grid.items():
        if not values:
            raise MepfrnnError(f"sweep option '{name}' has no values")
        points = [{**p, name: v} for p in points for v in values]
    return points
