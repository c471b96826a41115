"""The reproduction tables of every shipped world, as data (no plotting, no Markdown).

:func:`evaluate_world` runs, for one world, everything that ``docs/results.md`` reports:

* **Table 1** on the first ``test_size`` trajectories of the test split (default 10 000, as in
  the paper): the shipped checkpoint ``<checkpoints>/<world>/<kind>/`` of every kind in
  :data:`TABLE1_MODELS` and the classical PF (200) and MKF (50); MSE_c mean (std), FSE mean
  (std), trainable parameters, particles, parameter memory, ms per step (all from
  :func:`mepfrnn.evaluate.evaluate_filter`), the mean xy error at every step (for the plot),
  and on the first ``sweep_test_size`` of its runs the MSE_c (for the ratio to PF (10 000)) and
  the mid-trajectory ESS.
* **Table 2** on the first ``sweep_test_size`` of the *same* trajectories (10 000 particles are
  slow on a CPU): PF and MKF at 200/50 and at 10 000 particles, accuracy and time. The mePFRNN
  variants are evaluated on that subset too (``table2_reference``: Table 2's "(for comparison)"
  rows, and the ratio of result files older than the subset figure).
* the shipped checkpoints' training summary (manifest and metrics log).

:func:`check_goals` turns a :class:`WorldResults` into the accuracy goals of issue 11 with
met / missed and the numbers. :data:`PAPER_FIGURES` holds the paper's own figures where we have
them (see :data:`PAPER_NOTE`). Results are pydantic models, saved as JSON per world so that the
document can be re-rendered, or one world re-evaluated, without running everything again.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import torch
from pydantic import BaseModel, Field, ValidationError

from mepfrnn.checkpoint import (
    CHECKPOINTS_DIR,
    MANIFEST_NAME,
    WEIGHTS_NAME,
    git_commit,
    now_iso,
    read_manifest,
)
from mepfrnn.data import DATA_DIR, load_or_simulate
from mepfrnn.devices import machine_name
from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.evaluate import (
    DEFAULT_BATCH_SIZE,
    DEFAULT_TIMING_TRAJECTORIES,
    FilterEvaluation,
    ResultRow,
    evaluate_filter,
)
from mepfrnn.filters import Filter
from mepfrnn.kinds import NEURAL_KINDS, display_name, title
from mepfrnn.simulate import Trajectories
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.train import read_metrics, recipe_of
from mepfrnn.world import World

#: Neural filters of Table 1, in row order (shipped: ``checkpoints/equal-budget/<world>/<kind>/``).
TABLE1_MODELS = NEURAL_KINDS
#: Classical filters of Table 1.
TABLE1_CLASSICAL = ("pf:200", "mkf:50")
#: Table 2: PF and MKF at the paper's small counts and at 10 000 particles.
TABLE2_SPECS = ("pf:200", "pf:10000", "mkf:50", "mkf:10000")
#: The mePFRNN variants whose goals are checked (the paper's and the per-particle-weight one).
MEPFRNN_KINDS = ("mepfrnn", "mepfrnn-w")
#: "Beaten by >= 3x" (issue 11): MSE_c at most this fraction of PF (200)'s and MKF (50)'s.
WIDE_MARGIN = 1 / 3
#: mePFRNN-S, whose weights should carry the measurement: mean ESS after step T // 2 below
#: this fraction of its particles, and MSE_c at most this fraction of PF (200)'s.
SENSOR_ESS_FRACTION = 0.7
SENSOR_MARGIN = 1 / 5
DEFAULT_TEST_SIZE = 10_000
DEFAULT_SWEEP_TEST_SIZE = 1_000

Log = Callable[[str], None]


# --- the paper's figures -------------------------------------------------------------------


class PaperFigures(BaseModel):
    """The paper's own figures for one row; None where we do not have them."""

    mse_c: str | None = Field(None, description="as printed, e.g. '0.12 (0.34)'")
    fse: str | None = None
    num_parameters: int | None = None
    ms_per_step: float | None = None


#: Where the paper's figures come from, stated in the document.
PAPER_NOTE = (
    "The paper's figures are quoted from its LaTeX source (Table 1: every filter on the four "
    "worlds, 10 000 test runs; Table 2: PF and MKF against the particle count), mean with the "
    "standard deviation in brackets, ms per step as printed. Its PFRNN counts on 27x27 and the "
    "labyrinth include 15 712 parameters of two convolutions that the PF-RNN reference builds "
    "for maps wider than 18 but never uses (ours leaves them out). The paper's worlds have the "
    "same sizes as ours but are not the same maps, so compare ratios (the 'vs PF 10k' column), "
    "not raw MSE_c."
)


def _figures(mse: str, fse: str, parameters: int | None, ms: float) -> PaperFigures:
    return PaperFigures(mse_c=mse, fse=fse, num_parameters=parameters, ms_per_step=ms)


#: ``PAPER_FIGURES[world][key]``, key = a neural kind or a classical spec (``pf:200``): the
#: paper's Table 1 (neural models, PF 200, MKF 50) and Table 2 (PF and MKF with 10 000).
PAPER_FIGURES: dict[str, dict[str, PaperFigures]] = {
    "world10": {
        "mepfrnn": _figures("0.87 (4.68)", "0.13 (0.16)", 28_802, 1.0),
        "pfrnn": _figures("1.30 (5.70)", "0.05 (0.18)", 99_472, 1.1),
        "heavygru": _figures("1.01 (5.31)", "0.07 (0.13)", 2_453_239, 0.4),
        "ensemblegru": _figures("1.24 (4.49)", "0.04 (0.13)", 95_283, 4.4),
        "pf:200": _figures("13.70 (25.47)", "1.73 (2.81)", None, 2.0),
        "mkf:50": _figures("10.77 (23.87)", "1.37 (2.60)", None, 4.7),
        "pf:10000": _figures("0.58 (3.67)", "0.20 (0.09)", None, 45),
        "mkf:10000": _figures("0.82 (3.75)", "0.20 (0.03)", None, 58),
    },
    "world18": {
        "mepfrnn": _figures("6.89 (23.86)", "0.51 (0.63)", 28_802, 1.0),
        "pfrnn": _figures("10.74 (29.57)", "0.30 (0.71)", 214_160, 1.1),
        "heavygru": _figures("6.83 (26.13)", "0.22 (0.49)", 2_682_615, 0.4),
        "ensemblegru": _figures("9.79 (22.04)", "0.24 (0.54)", 209_971, 4.3),
        "pf:200": _figures("74.17 (91.80)", "5.73 (5.37)", None, 2.4),
        "mkf:50": _figures("96.13 (114.14)", "7.08 (6.57)", None, 4.6),
        "pf:10000": _figures("3.04 (18.24)", "0.22 (0.51)", None, 48),
        "mkf:10000": _figures("3.25 (13.89)", "0.21 (0.11)", None, 66),
    },
    "world27": {
        "mepfrnn": _figures("61.94 (55.47)", "5.69 (3.79)", 28_802, 1.0),
        "pfrnn": _figures("68.28 (64.16)", "5.86 (3.96)", 465_392, 1.1),
        "heavygru": _figures("73.36 (67.87)", "6.22 (3.99)", 3_169_367, 0.4),
        "ensemblegru": _figures("67.41 (59.13)", "5.86 (3.67)", 461_203, 4.3),
        "pf:200": _figures("181.75 (171.81)", "11.09 (6.76)", None, 2.8),
        "mkf:50": _figures("200.36 (201.07)", "12.02 (7.60)", None, 6.8),
        "pf:10000": _figures("74.86 (79.48)", "5.94 (5.06)", None, 37),
        "mkf:10000": _figures("55.83 (52.68)", "5.16 (3.93)", None, 50),
    },
    "labyrinth": {
        "mepfrnn": _figures("1.43 (13.27)", "0.30 (0.24)", 28_802, 1.0),
        "pfrnn": _figures("6.26 (29.28)", "0.18 (0.11)", 307_696, 1.1),
        "heavygru": _figures("1.78 (13.80)", "0.12 (0.11)", 2_838_263, 0.4),
        "ensemblegru": _figures("5.57 (5.66)", "0.12 (0.08)", 303_507, 4.4),
        "pf:200": _figures("87.23 (163.00)", "4.74 (6.92)", None, 1.8),
        "mkf:50": _figures("77.90 (169.20)", "4.19 (7.40)", None, 4.4),
        "pf:10000": _figures("1.53 (15.06)", "0.50 (0.02)", None, 40),
        "mkf:10000": _figures("1.50 (14.81)", "0.50 (0.03)", None, 90),
    },
}


def paper_ratio(world: str, key: str) -> float | None:
    """The paper's MSE_c of a row divided by its PF (10 000)'s on the same world: the figure
    that travels between maps (ours are not the paper's)."""
    row, reference = paper_figures(world, key).mse_c, paper_figures(world, "pf:10000").mse_c
    if row is None or reference is None:
        return None
    return float(row.split()[0]) / float(reference.split()[0])


def paper_figures(world: str, key: str) -> PaperFigures:
    """The paper's figures for a row of ``world`` (all None when it has none)."""
    return PAPER_FIGURES.get(world, {}).get(key, PaperFigures())


# --- results -------------------------------------------------------------------------------


NOT_RECORDED = "not recorded"


class CheckpointSummary(BaseModel):
    """How a shipped checkpoint was trained (manifest and metrics log)."""

    kind: str
    path: str
    best_epoch: int
    epochs_run: int | None = Field(description="lines in metrics.jsonl; None without a log")
    train_seconds: float | None = Field(description="elapsed training time of the last epoch")
    minutes_budget: float | None = Field(
        description="wall-clock limit of one invocation (--minutes), not a budget: kept for "
        "older result files; the budget is cpu_budget_minutes"
    )
    cpu_minutes: float | None = Field(
        None, description="process CPU-minutes of the run at its last logged epoch"
    )
    cpu_budget_minutes: float | None = Field(
        None, description="the run's CPU budget (budget_minutes), over all resumes"
    )
    threads: int | None = Field(None, description="torch threads it trained on (None: default)")
    recipe: str | None = Field(
        None,
        description="fast, fast with another lr, paper or custom (mepfrnn.train.recipe_of); "
        "None: older files",
    )
    machines: list[str] = Field(
        default_factory=list,
        description=f"the machines its epochs ran on, in order ('{NOT_RECORDED}' for epochs "
        "logged before the field existed)",
    )
    train_size: int
    val_size: int
    val_mse_c: float
    val_fse: float
    dtype: str
    weights_mb: float = Field(description="size of weights.pt on disk, MB (2**20 bytes)")
    git_commit: str
    created: str


class WorldResults(BaseModel):
    """Everything ``docs/results.md`` shows for one world."""

    world: str
    fingerprint: str
    test_size: int = Field(description="trajectories of Table 1 (first N of the test split)")
    sweep_test_size: int = Field(description="trajectories of Table 2 (first M of the same)")
    steps: int
    seed: int
    timing_trajectories: int
    threads: int
    device: str
    load_average: tuple[float, float] | None = Field(
        None, description="1-minute load average before and after the run (None if unknown)"
    )
    seconds: float = Field(description="wall time of the whole evaluation")
    created: str
    git_commit: str
    machine: str | None = Field(
        None,
        description="machine_name() of the machine it ran on, which the Time column depends "
        "on (None: not recorded, results made before 2026-12-24)",
    )
    table1: list[FilterEvaluation]
    table2: list[FilterEvaluation]
    table2_reference: list[FilterEvaluation] = Field(
        description="the mePFRNN variants on the Table 2 trajectories"
    )
    checkpoints: list[CheckpointSummary]
    missing: list[str] = Field(description="Table 1 kinds without a shipped checkpoint")
    notes: list[str] = Field(default_factory=list)

    @property
    def stamp(self) -> str:
        """'<UTC time> <commit>[ <machine>]': what a row kept by ``--only`` carries."""
        return " ".join(part for part in (self.created, self.git_commit, self.machine) if part)

    def row(self, kind: str, table: Literal[1, 2, "reference"] = 1) -> ResultRow | None:
        """The row of ``kind`` (a neural kind, or ``pf``/``mkf`` with ``:N`` for a count)."""
        rows = {1: self.table1, 2: self.table2, "reference": self.table2_reference}[table]
        for evaluation in rows:
            row = evaluation.row
            key = row.kind if ":" not in kind else f"{row.kind}:{row.num_particles}"
            if key == kind:
                return row
        return None


class ResultsConfig(BaseModel):
    """Settings of one results run."""

    test_size: int = Field(DEFAULT_TEST_SIZE, gt=0)
    sweep_test_size: int = Field(DEFAULT_SWEEP_TEST_SIZE, gt=0)
    batch_size: int = Field(DEFAULT_BATCH_SIZE, gt=0)
    timing_trajectories: int = Field(DEFAULT_TIMING_TRAJECTORIES, ge=0)
    seed: int = 0
    checkpoints: Path = CHECKPOINTS_DIR
    data_dir: Path = DATA_DIR
    device: str = "cpu"
    models: tuple[str, ...] = TABLE1_MODELS
    classical: tuple[str, ...] = TABLE1_CLASSICAL
    sweep: tuple[str, ...] = TABLE2_SPECS
    only: tuple[str, ...] = Field(
        (),
        description="re-evaluate only these (neural kinds, pf/mkf, or specs such as pf:200) "
        "and keep every other row from the world's saved results; empty: evaluate everything",
    )


def shipped_checkpoint(root: Path, world: World, kind: str) -> Path | None:
    """``root/<world>/<kind>`` when it holds a checkpoint (a manifest and weights)."""
    path = Path(root) / world.name / kind
    if (path / MANIFEST_NAME).is_file() and (path / WEIGHTS_NAME).is_file():
        return path
    return None


def summarize_checkpoint(path: Path) -> CheckpointSummary:
    """Training summary of the checkpoint in ``path`` (its manifest, metrics log, file size)."""
    manifest = read_manifest(path)
    lines = read_metrics(path / "metrics.jsonl") if (path / "metrics.jsonl").is_file() else None
    last = lines[-1] if lines else None
    minutes = manifest.train_config.get("minutes")
    budget = manifest.train_config.get("budget_minutes")
    threads = manifest.train_config.get("threads")
    cpu = last.cpu_seconds if last else None
    return CheckpointSummary(
        kind=manifest.kind,
        path=str(path),
        best_epoch=manifest.best.epoch,
        epochs_run=None if lines is None else len(lines),
        train_seconds=last.seconds if last else None,
        minutes_budget=float(minutes) if isinstance(minutes, int | float) else None,
        cpu_minutes=None if cpu is None else cpu / 60.0,
        cpu_budget_minutes=float(budget) if isinstance(budget, int | float) else None,
        threads=threads if isinstance(threads, int) else None,
        recipe=recipe_of(manifest.train_config),
        machines=list(dict.fromkeys(line.machine or NOT_RECORDED for line in lines or [])),
        train_size=manifest.data.train,
        val_size=manifest.data.val,
        val_mse_c=manifest.best.val_mse_c,
        val_fse=manifest.best.val_fse,
        dtype=manifest.dtype,
        weights_mb=(path / WEIGHTS_NAME).stat().st_size / 2**20,
        git_commit=manifest.git_commit,
        created=manifest.created,
    )


def _load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def _selects(only: Sequence[str], kind: str, spec: str) -> bool:
    """Whether a row of ``kind`` built from ``spec`` is one ``only`` names (all rows if empty)."""
    return not only or kind in only or spec in only


def check_only(config: ResultsConfig) -> None:
    """``config.only`` names nothing but the configured kinds and specs (a typo would
    otherwise keep every row and evaluate nothing)."""
    known = set(config.models) | set(config.classical) | set(config.sweep)
    known |= {spec.split(":")[0] for spec in (*config.classical, *config.sweep)}
    unknown = [name for name in config.only if name not in known]
    if unknown:
        raise MepfrnnError(
            f"--only {', '.join(unknown)}: not a filter of the tables; "
            f"choose from {', '.join(sorted(known))}"
        )


def _check_comparable(previous: WorldResults, world: World, config: ResultsConfig) -> None:
    """``previous`` was evaluated on the test split and settings a new run would use, so its
    rows can stand beside new ones."""
    wanted = {
        "world fingerprint": (previous.fingerprint, world.fingerprint()),
        "test trajectories": (previous.test_size, config.test_size),
        "Table 2 trajectories": (
            previous.sweep_test_size,
            min(config.sweep_test_size, config.test_size),
        ),
        "seed": (previous.seed, config.seed),
        "timed trajectories": (previous.timing_trajectories, config.timing_trajectories),
        "torch threads": (previous.threads, torch.get_num_threads()),
        "device": (previous.device, config.device),
    }
    for what, (saved, now) in wanted.items():
        if saved != now:
            raise MepfrnnError(
                f"{world.name}: the saved results have {what} {saved}, this run {now}: "
                "evaluate the whole world (leave out --only)"
            )


def _kept(previous: WorldResults, rows: str, spec: str, world: str) -> FilterEvaluation:
    """The saved row of ``spec`` in ``previous``'s ``rows`` (table1, table2, table2_reference)."""
    for evaluation in getattr(previous, rows):
        if evaluation.row.spec == spec:
            return evaluation
    raise MepfrnnError(
        f"{world}: the saved results have no {rows} row for {spec}: evaluate it too (--only)"
    )


def _stamped(evaluation: FilterEvaluation, stamp: str) -> FilterEvaluation:
    """A kept row, marked with the run that made it (its own mark when it has one already)."""
    return evaluation.model_copy(update={"evaluated": evaluation.evaluated or stamp})


def _same_checkpoint(previous: WorldResults, summary: CheckpointSummary) -> None:
    """A kept neural row was evaluated on the checkpoint that is on disk now."""
    for saved in previous.checkpoints:
        if saved.path == summary.path:
            if (saved.created, saved.best_epoch, saved.val_mse_c) == (
                summary.created,
                summary.best_epoch,
                summary.val_mse_c,
            ):
                return
            break
    raise MepfrnnError(
        f"{summary.path} is not the checkpoint the saved results evaluated: "
        f"re-evaluate it too (--only {summary.kind})"
    )


def evaluate_world(
    world: World,
    config: ResultsConfig | None = None,
    log: Log | None = None,
    previous: WorldResults | None = None,
) -> WorldResults:
    """Table 1, Table 2 and the checkpoint summaries of ``world`` (see the module docstring).

    Every filter is built before anything runs, so a broken checkpoint fails at once (a
    one-line :class:`MepfrnnError`); a missing one is listed in ``missing`` and left out.
    With ``config.only``, only the rows it names are evaluated and every other row is taken
    from ``previous`` (the world's saved results), which must have used the same test split
    and settings, and, for a kept neural row, the checkpoint on disk now. A kept row carries
    the time and commit of the run that made it (``FilterEvaluation.evaluated``). Retraining
    one model then costs its own rows, not Table 2's 10 000 particles.
    """
    config = config or ResultsConfig()
    say = log or (lambda _: None)
    started = time.perf_counter()
    load_before = _load_average()
    sim = SimConfig()
    notes: list[str] = []
    only = config.only
    if only:
        check_only(config)
        if previous is None:
            raise MepfrnnError(
                f"{world.name}: --only keeps the other rows of the saved results, and there "
                "are none: evaluate the whole world first (leave out --only)"
            )
        _check_comparable(previous, world, config)
        notes = list(previous.notes)

    neural: list[tuple[str, Filter]] = []
    order: list[tuple[str, str]] = []  # (spec, kind) of every neural row, in model order
    summaries: list[CheckpointSummary] = []
    missing: list[str] = []
    for kind in config.models:
        path = shipped_checkpoint(config.checkpoints, world, kind)
        if path is None:
            missing.append(kind)
            say(f"{world.name}: no checkpoint {Path(config.checkpoints) / world.name / kind}")
            continue
        manifest = read_manifest(path)
        if manifest.kind != kind:
            raise MepfrnnError(f"checkpoint {path} holds a '{manifest.kind}' model, not '{kind}'")
        summary = summarize_checkpoint(path)
        summaries.append(summary)
        order.append((str(path), kind))
        if not _selects(only, kind, str(path)):
            assert previous is not None
            _same_checkpoint(previous, summary)
            continue
        filt = build_filter(str(path), world, sim, config.device)
        if filt.sim != sim:
            notes.append(f"{path} was trained with another SimConfig than the test split's")
        neural.append((str(path), filt))
    classical = [
        (spec, build_filter(spec, world, sim, config.device))
        for spec in config.classical
        if _selects(only, spec.split(":")[0], spec)
    ]
    sweep = [
        (spec, build_filter(spec, world, sim, config.device))
        for spec in config.sweep
        if _selects(only, spec.split(":")[0], spec)
    ]

    trajectories = load_or_simulate(world, "test", config.test_size, sim, config.data_dir)
    sweep_size = min(config.sweep_test_size, len(trajectories))
    subset = trajectories.subset(slice(0, sweep_size))

    def run(
        spec: str, filt: Filter, data: Trajectories, timing: int, what: str, subset_size: int = 0
    ) -> FilterEvaluation:
        start = time.perf_counter()
        evaluation = evaluate_filter(
            filt,
            data,
            spec=spec,
            batch_size=config.batch_size,
            seed=config.seed,
            timing_trajectories=timing,
            subset=subset_size,
        )
        evaluation.row.filter = display_name(filt.kind, filt.num_particles)
        row = evaluation.row
        say(
            f"{world.name}: {what} {row.filter}: MSE_c {row.mse_c_mean:.4f} on "
            f"{row.trajectories} trajectories ({time.perf_counter() - start:.1f} s)"
        )
        return evaluation

    timing = config.timing_trajectories
    fresh1 = {
        s: run(s, f, trajectories, timing, "Table 1", sweep_size) for s, f in neural + classical
    }
    fresh2 = {s: run(s, f, subset, timing, "Table 2") for s, f in sweep}
    fresh_reference = {
        s: run(s, f, subset, 0, "Table 2 reference")
        for s, f in (neural if config.sweep else [])
        if f.kind in MEPFRNN_KINDS
    }
    order1 = [spec for spec, _ in order] + list(config.classical)
    reference_specs = [spec for spec, kind in order if kind in MEPFRNN_KINDS and config.sweep]

    def pick(
        fresh: dict[str, FilterEvaluation], rows: str, specs: Sequence[str]
    ) -> list[FilterEvaluation]:
        """The fresh evaluation of each spec, else (with --only) the saved one."""
        if previous is None or not only:
            return [fresh[spec] for spec in specs]
        stamp = previous.stamp  # the saved run, for kept rows
        return [
            fresh.get(spec) or _stamped(_kept(previous, rows, spec, world.name), stamp)
            for spec in specs
        ]

    table1 = pick(fresh1, "table1", order1)
    table2 = pick(fresh2, "table2", list(config.sweep))
    reference = pick(fresh_reference, "table2_reference", reference_specs)
    load_after = _load_average()
    return WorldResults(
        world=world.name,
        fingerprint=world.fingerprint(),
        test_size=len(trajectories),
        sweep_test_size=sweep_size,
        steps=int(trajectories.states.shape[1]),
        seed=config.seed,
        timing_trajectories=timing,
        threads=torch.get_num_threads(),
        device=config.device,
        load_average=(
            (load_before, load_after)
            if load_before is not None and load_after is not None
            else None
        ),
        seconds=time.perf_counter() - started,
        created=now_iso(),
        git_commit=git_commit(),
        machine=machine_name(),
        table1=table1,
        table2=table2,
        table2_reference=reference,
        checkpoints=summaries,
        missing=missing,
        notes=list(dict.fromkeys(notes)),
    )


# --- goals ---------------------------------------------------------------------------------


class GoalCheck(BaseModel):
    """One accuracy goal of issue 11 on one world."""

    world: str
    goal: str
    status: Literal["met", "missed", "n/a"]
    detail: str


def _ratio(
    ours: tuple[str, float, int], other: tuple[str, float, int], limit: float
) -> tuple[Literal["met", "missed"], str]:
    """Status and numbers of "ours' MSE_c <= limit x other's"; each side is (label, MSE_c,
    trajectories)."""
    ratio = ours[1] / other[1] if other[1] > 0 else float("inf")
    where = f"{ours[2]} trajectories" if ours[2] == other[2] else f"{ours[2]} / {other[2]}"
    detail = (
        f"MSE_c {ours[0]} {ours[1]:.4g} vs {other[0]} {other[1]:.4g}: ratio {ratio:.3g} "
        f"(goal <= {limit:.3g}; {where})"
    )
    return ("met" if ratio <= limit else "missed"), detail


def _table1(row: ResultRow | None) -> tuple[str, float, int] | None:
    return None if row is None else (row.filter, row.mse_c_mean, row.trajectories)


def _on_table2_trajectories(results: WorldResults, kind: str) -> tuple[str, float, int] | None:
    """A Table 1 filter's MSE_c on the Table 2 trajectories: its own runs' first ones, or in
    result files older than that field, its Table 2 reference row."""
    row = results.row(kind)
    if row is not None and row.subset_mse_c_mean is not None and row.subset_trajectories:
        return row.filter, row.subset_mse_c_mean, row.subset_trajectories
    return _table1(results.row(kind, "reference"))


def pf10000_ratio(results: WorldResults, kind: str) -> float | None:
    """MSE_c of a Table 1 filter / PF (10 000)'s, both on the Table 2 trajectories: the
    figure that travels between maps (None where either is missing)."""
    ours, reference = _on_table2_trajectories(results, kind), _table1(results.row("pf:10000", 2))
    if ours is None or reference is None or reference[1] <= 0:
        return None
    return ours[1] / reference[1]


def _goal(
    world: str,
    goal: str,
    ours: tuple[str, float, int] | None,
    other: tuple[str, float, int] | None,
    limit: float,
) -> GoalCheck:
    if ours is None or other is None:
        absent = "the filter's own row is missing" if ours is None else "no row to compare with"
        return GoalCheck(world=world, goal=goal, status="n/a", detail=absent)
    status, detail = _ratio(ours, other, limit)
    return GoalCheck(world=world, goal=goal, status=status, detail=detail)


def _fewer_parameters(world: str, name: str, ours: ResultRow, results: WorldResults) -> GoalCheck:
    goal = f"{name} has fewer parameters than PFRNN, HeavyGRU, EnsembleGRU"
    bigger = [results.row(k) for k in ("pfrnn", "heavygru", "ensemblegru")]
    present = [r for r in bigger if r is not None]
    if not present:
        return GoalCheck(world=world, goal=goal, status="n/a", detail="no baseline checkpoints")
    fewer = all(ours.num_parameters < r.num_parameters for r in present)
    absent = len(bigger) - len(present)
    status: Literal["met", "missed", "n/a"] = "met" if fewer else "missed"
    if fewer and absent:
        status = "n/a"
    numbers = ", ".join(f"{r.filter} {_spaced(r.num_parameters)}" for r in present)
    detail = f"{name} {_spaced(ours.num_parameters)} vs {numbers}"
    if absent:
        detail += f" ({absent} baseline(s) missing)"
    return GoalCheck(world=world, goal=goal, status=status, detail=detail)


def _sensor_weights(world: str, row: ResultRow | None) -> GoalCheck:
    goal = (
        "mePFRNN-S's weights carry the measurement (mean ESS after step T/2 < "
        f"{SENSOR_ESS_FRACTION:g} K)"
    )
    if row is None or row.mid_ess_fraction is None:
        detail = "no checkpoint" if row is None else "ESS not measured (an older result file)"
        return GoalCheck(world=world, goal=goal, status="n/a", detail=detail)
    met = row.mid_ess_fraction < SENSOR_ESS_FRACTION
    detail = (
        f"mean ESS {row.mid_ess_fraction * row.num_particles:.3g} of {row.num_particles} "
        f"= {row.mid_ess_fraction:.3g} K ({row.subset_trajectories} trajectories)"
    )
    return GoalCheck(world=world, goal=goal, status="met" if met else "missed", detail=detail)


def check_goals(results: WorldResults) -> list[GoalCheck]:
    """The accuracy goals of issue 11 on ``results.world`` (targets, not tests):

    * each mePFRNN variant: MSE_c at most :data:`WIDE_MARGIN` x that of PF (200) and of
      MKF (50) (Table 1), and fewer trainable parameters than PFRNN, HeavyGRU and EnsembleGRU;
    * mePFRNN: MSE_c / PF (10 000)'s at most the paper's ratio on this world, both on the
      Table 2 trajectories; mePFRNN-W: MSE_c at most mePFRNN's;
    * mePFRNN-S: mean ESS after step T // 2 below :data:`SENSOR_ESS_FRACTION` K, and MSE_c at
      most :data:`SENSOR_MARGIN` x PF (200)'s.
    """
    world = results.world
    checks: list[GoalCheck] = []
    for kind in MEPFRNN_KINDS:
        name = title(kind)
        ours = results.row(kind)
        if ours is None:
            checks.append(
                GoalCheck(
                    world=world, goal=f"{name}: all goals", status="n/a", detail="no checkpoint"
                )
            )
            continue
        for spec in TABLE1_CLASSICAL:
            label = display_name(*_kind_count(spec))
            checks.append(
                _goal(
                    world,
                    f"{name} beats {label} by >= 3x (MSE_c ratio <= {WIDE_MARGIN:.3g})",
                    _table1(ours),
                    _table1(results.row(spec)),
                    WIDE_MARGIN,
                )
            )
        checks.append(_fewer_parameters(world, name, ours, results))
    paper = paper_ratio(world, "mepfrnn")
    if paper is not None:
        limit = round(paper, 2)
        checks.append(
            _goal(
                world,
                f"mePFRNN / PF (10 000) at most the paper's {limit:g} (MSE_c ratio)",
                _on_table2_trajectories(results, "mepfrnn"),
                _table1(results.row("pf:10000", 2)),
                limit,
            )
        )
    checks.append(
        _goal(
            world,
            "mePFRNN-W at least as good as mePFRNN (MSE_c ratio <= 1)",
            _table1(results.row("mepfrnn-w")),
            _table1(results.row("mepfrnn")),
            1.0,
        )
    )
    sensor = results.row("mepfrnn-s")
    checks.append(_sensor_weights(world, sensor))
    checks.append(
        _goal(
            world,
            f"mePFRNN-S beats PF (200) by >= 5x (MSE_c ratio <= {SENSOR_MARGIN:g})",
            _table1(sensor),
            _table1(results.row("pf:200")),
            SENSOR_MARGIN,
        )
    )
    return checks


def _spaced(value: int) -> str:
    """``28 802``: thousands separated by spaces, as in the paper."""
    return f"{value:,}".replace(",", " ")


def _kind_count(spec: str) -> tuple[str, int | None]:
    kind, _, count = spec.partition(":")
    return kind, int(count) if count.isdigit() else None


# --- storage -------------------------------------------------------------------------------


def results_json(results: WorldResults) -> str:
    return results.model_dump_json(indent=1) + "\n"


def load_results(path: Path) -> WorldResults:
    """A world's results saved by :func:`results_json`; a one-line error when unreadable."""
    try:
        return WorldResults.model_validate_json(Path(path).read_text())
    except OSError as error:
        raise MepfrnnError(f"cannot read results {path}: {error.strerror or error}") from None
    except ValidationError as error:
        raise MepfrnnError(
            describe_validation_error(error, f"corrupt results file {path}")
        ) from None


def table_rows(results: Sequence[FilterEvaluation]) -> list[ResultRow]:
    return [evaluation.row for evaluation in results]


__all__ = [
    "MEPFRNN_KINDS",
    "SENSOR_ESS_FRACTION",
    "SENSOR_MARGIN",
    "WIDE_MARGIN",
    "PAPER_FIGURES",
    "PAPER_NOTE",
    "TABLE1_CLASSICAL",
    "TABLE1_MODELS",
    "TABLE2_SPECS",
    "CheckpointSummary",
    "GoalCheck",
    "PaperFigures",
    "ResultsConfig",
    "WorldResults",
    "check_goals",
    "evaluate_world",
    "load_results",
    "paper_figures",
    "paper_ratio",
    "pf10000_ratio",
    "results_json",
    "shipped_checkpoint",
    "summarize_checkpoint",
]
