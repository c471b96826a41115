"""Evaluate filters on a test split: the paper's Table 1 and Table 2, and per-step errors.

Every filter comes from :func:`mepfrnn.filters.build_filter` and is used only through the
:class:`~mepfrnn.filters.Filter` interface, so classical and neural filters are treated alike.

* Accuracy: the filter runs on the whole test split in batches (at most ``batch_size``
  trajectories, and at most :data:`PARTICLE_BUDGET` particles per batch, so memory stays
  bounded); MSE_c and FSE are computed per trajectory (:mod:`mepfrnn.metrics`) and reported as
  mean (std) over trajectories. The unknown start is the paper's setting (no ``init_pose``).
* Time: like the paper, milliseconds per step when filtering ONE trajectory, streaming
  (``reset(1)`` then ``step`` + ``estimate`` per step), averaged over the steps of a few
  trajectories after one warm-up trajectory. A batched run's time per trajectory is much lower
  and says little about a filter's latency, which is what the paper compares.
* Per-step error: the mean over trajectories of the xy error at each step, for plots.
* On a ``subset`` (the first trajectories, Table 2's): the MSE_c mean of the same runs, so a
  filter can be divided by PF (10 000) on the same trajectories (the ratio that travels
  between maps), and the mean effective sample size at mid-trajectory, which says whether a
  filter's weights carry the measurement (1 K: all equal).
"""

from __future__ import annotations

import csv
import io
import time
from collections import Counter
from collections.abc import Callable, Sequence

import torch
from pydantic import BaseModel, Field, field_validator

from mepfrnn.errors import MepfrnnError
from mepfrnn.filters import Filter
from mepfrnn.filters.resampling import effective_sample_size
from mepfrnn.metrics import fse, mse_c
from mepfrnn.models.fused import wait_for_warmups
from mepfrnn.simulate import Trajectories
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

#: Most particles (trajectories x particles per trajectory) filtered at once.
PARTICLE_BUDGET = 2_000_000
DEFAULT_BATCH_SIZE = 1000
DEFAULT_TIMING_TRAJECTORIES = 3


class ResultRow(BaseModel):
    """One filter's line of Table 1 / Table 2."""

    filter: str = Field(description="display name")
    spec: str = Field(description="the build_filter spec it was built from")
    kind: str
    world: str
    trajectories: int = Field(description="test trajectories evaluated")
    steps: int
    mse_c_mean: float
    mse_c_std: float
    fse_mean: float
    fse_std: float
    num_parameters: int = Field(description="trainable parameters")
    num_particles: int
    parameter_memory_mb: float
    ms_per_step: float | None = Field(description="streaming, one trajectory; None if not timed")
    likelihood_sigma: float | None = Field(
        None, description="sigma of the range likelihood the filter weights with (PF, MKF)"
    )
    subset_trajectories: int | None = Field(
        None, description="the first trajectories the two figures below are taken on"
    )
    subset_mse_c_mean: float | None = Field(
        None, description="MSE_c mean over the first subset_trajectories (the same runs)"
    )
    mid_ess_fraction: float | None = Field(
        None,
        description="mean effective sample size / particles after step T // 2, over the first "
        "subset_trajectories; None for a filter without weights",
    )

    @field_validator(
        "ms_per_step",
        "likelihood_sigma",
        "subset_trajectories",
        "subset_mse_c_mean",
        "mid_ess_fraction",
        mode="before",
    )
    @classmethod
    def _blank_is_none(cls, value: object) -> object:
        """A CSV cell left empty (rows_csv writes None so) reads back as None."""
        return None if value == "" else value


class FilterEvaluation(BaseModel):
    """A row and the mean xy error at every step (length ``steps``)."""

    row: ResultRow
    per_step_error: list[float]
    evaluated: str | None = Field(
        None,
        description="'<UTC time> <commit>[ <machine>]' of the run that made this row when it "
        "is older than "
        "the results it sits in (kept by mepfrnn evaluate --all --only); None: made with them",
    )


Progress = Callable[[int, int], None]


# --- running ------------------------------------------------------------------------------


def batch_size_for(filt: Filter, batch_size: int) -> int:
    """Trajectories per batch: ``batch_size`` capped so a batch holds <= PARTICLE_BUDGET
    particles."""
    return max(1, min(batch_size, PARTICLE_BUDGET // max(filt.num_particles, 1)))


def filter_errors(
    filt: Filter,
    trajectories: Trajectories,
    *,
    batch_size: int = DEFAULT_BATCH_SIZE,
    seed: int = 0,
    progress: Progress | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run ``filt`` over every trajectory (unknown start) in batches; returns MSE_c (N,),
    FSE (N,) and the mean xy error per step (T,), all on the CPU. Batch i uses seed + i."""
    size = batch_size_for(filt, batch_size)
    total = len(trajectories)
    mse_parts, fse_parts = [], []
    step_sum = torch.zeros(trajectories.states.shape[1], dtype=torch.float64)
    batches = range(0, total, size)
    for number, start in enumerate(batches):
        part = trajectories.subset(slice(start, start + size))
        out = filt.run(part.motions, part.measurements, seed=seed + number)
        estimates = out.estimates.detach().cpu().float()
        truth = part.states.cpu().float()
        mse_parts.append(mse_c(estimates, truth))
        fse_parts.append(fse(estimates, truth))
        error = torch.linalg.vector_norm(estimates[..., :2] - truth[..., :2], dim=-1)
        step_sum += error.double().sum(0)
        if progress is not None:
            progress(number + 1, len(batches))
    return torch.cat(mse_parts), torch.cat(fse_parts), (step_sum / total).float()


def per_step_errors(
    filt: Filter,
    trajectories: Trajectories,
    *,
    batch_size: int = DEFAULT_BATCH_SIZE,
    seed: int = 0,
) -> torch.Tensor:
    """Mean xy error (Euclidean distance to the truth) at every time step, (T,)."""
    return filter_errors(filt, trajectories, batch_size=batch_size, seed=seed)[2]


@torch.no_grad()
def time_per_step(
    filt: Filter,
    trajectories: Trajectories,
    num_trajectories: int = DEFAULT_TIMING_TRAJECTORIES,
    seed: int = 0,
) -> float:
    """Milliseconds per step filtering one trajectory at a time, streaming, averaged over the
    steps of ``num_trajectories`` trajectories after an untimed warm-up trajectory (and the
    background compile it starts: the figure is the steady state a lab user sees)."""
    if num_trajectories <= 0:
        raise MepfrnnError(f"timing needs at least one trajectory, got {num_trajectories}")
    count = min(num_trajectories, len(trajectories))
    device = filt.device
    motions = trajectories.motions[: count + 1].to(device)
    measurements = trajectories.measurements[: count + 1].to(device)
    steps = motions.shape[1]

    def one(index: int) -> None:
        filt.reset(1, seed=seed + index)
        for t in range(steps):
            filt.step(motions[index : index + 1, t], measurements[index : index + 1, t])
            filt.estimate()

    one(count if len(trajectories) > count else 0)  # warm-up: caches, workspaces, allocator
    wait_for_warmups()  # the neural filters' compiled stream, which compiles in the background
    _synchronize(device)
    start = time.perf_counter()
    for index in range(count):
        one(index)
    _synchronize(device)
    return (time.perf_counter() - start) * 1e3 / (count * steps)


@torch.no_grad()
def mid_trajectory_ess(
    filt: Filter, trajectories: Trajectories, *, batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0
) -> float | None:
    """Mean effective sample size / particles after step T // 2 (streaming, unknown start,
    batch i with seed + i), or None for a filter without weights (HeavyGRU)."""
    size = batch_size_for(filt, batch_size)
    middle = trajectories.states.shape[1] // 2
    total = 0.0
    for number, start in enumerate(range(0, len(trajectories), size)):
        part = trajectories.subset(slice(start, start + size))
        motions, measurements = part.motions.to(filt.device), part.measurements.to(filt.device)
        filt.reset(len(part), seed=seed + number)
        for t in range(middle):
            filt.step(motions[:, t], measurements[:, t])
        weights = filt.weights()
        if weights is None:
            return None
        total += float(effective_sample_size(weights.double()).sum())
    return total / len(trajectories) / filt.num_particles


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def evaluate_filter(
    filt: Filter,
    trajectories: Trajectories,
    *,
    spec: str = "",
    batch_size: int = DEFAULT_BATCH_SIZE,
    seed: int = 0,
    timing_trajectories: int = DEFAULT_TIMING_TRAJECTORIES,
    subset: int = 0,
    progress: Progress | None = None,
) -> FilterEvaluation:
    """Accuracy over all ``trajectories`` and streaming time (``timing_trajectories`` = 0 skips
    the timing) of one filter; with ``subset`` > 0, also the MSE_c mean and the mid-trajectory
    ESS on the first ``subset`` trajectories."""
    mse, final, per_step = filter_errors(
        filt, trajectories, batch_size=batch_size, seed=seed, progress=progress
    )
    first = min(subset, len(trajectories))
    ess = (
        mid_trajectory_ess(
            filt, trajectories.subset(slice(0, first)), batch_size=batch_size, seed=seed
        )
        if first > 0
        else None
    )
    ms = (
        time_per_step(filt, trajectories, timing_trajectories, seed=seed)
        if timing_trajectories > 0
        else None
    )
    row = ResultRow(
        filter=filt.name,
        spec=spec or filt.name,
        kind=filt.kind,
        world=filt.world.name,
        trajectories=len(trajectories),
        steps=trajectories.states.shape[1],
        mse_c_mean=float(mse.mean()),
        mse_c_std=_std(mse),
        fse_mean=float(final.mean()),
        fse_std=_std(final),
        num_parameters=filt.num_parameters,
        num_particles=filt.num_particles,
        parameter_memory_mb=filt.parameter_memory_mb,
        ms_per_step=ms,
        likelihood_sigma=getattr(getattr(filt, "likelihood", None), "sigma", None),
        subset_trajectories=first or None,
        subset_mse_c_mean=float(mse[:first].mean()) if first else None,
        mid_ess_fraction=ess,
    )
    return FilterEvaluation(row=row, per_step_error=[float(e) for e in per_step])


class PairedDifference(BaseModel):
    """MSE_c of one filter minus another's, trajectory by trajectory on the same runs.

    Both filters see the same trajectories, so most of the spread between runs (easy and hard
    starts) cancels in the difference: its standard error says whether two filters' Table 1
    means differ by more than the choice of test trajectories. It says nothing about training
    noise (another seed of the same recipe), which one checkpoint per model cannot measure.
    """

    first: str
    second: str
    trajectories: int
    first_mse_c: float
    second_mse_c: float
    standard_error: float = Field(
        description="of mean_difference: std of the differences / sqrt(n)"
    )
    first_better_share: float = Field(description="share of trajectories with first's MSE_c lower")

    @property
    def mean_difference(self) -> float:
        """Mean of first minus second (negative: first better): the difference of the means."""
        return self.first_mse_c - self.second_mse_c

    def summary(self) -> str:
        """One line: the two means, the difference with its standard error and z."""
        z = self.mean_difference / self.standard_error if self.standard_error > 0 else 0.0
        return (
            f"{self.first} {self.first_mse_c:.4g} vs {self.second} {self.second_mse_c:.4g} "
            f"on {self.trajectories} trajectories: difference {self.mean_difference:+.4g} "
            f"+- {self.standard_error:.2g} (paired standard error, z = {z:+.1f}); "
            f"{self.first} lower on {100 * self.first_better_share:.0f}% of them"
        )


def paired_difference(
    first: str, first_errors: torch.Tensor, second: str, second_errors: torch.Tensor
) -> PairedDifference:
    """:class:`PairedDifference` of two filters' per-trajectory MSE_c (``filter_errors``)."""
    if first_errors.shape != second_errors.shape or first_errors.dim() != 1:
        raise MepfrnnError(
            f"paired errors need the same trajectories: {tuple(first_errors.shape)} against "
            f"{tuple(second_errors.shape)}"
        )
    count = first_errors.numel()
    if count < 2:
        raise MepfrnnError(f"a paired standard error needs at least 2 trajectories, got {count}")
    first_errors, second_errors = first_errors.double(), second_errors.double()
    difference = first_errors - second_errors
    return PairedDifference(
        first=first,
        second=second,
        trajectories=count,
        first_mse_c=float(first_errors.mean()),
        second_mse_c=float(second_errors.mean()),
        standard_error=float(difference.std() / count**0.5),
        first_better_share=float((difference < 0).double().mean()),
    )


def evaluate_filters(
    filters: Sequence[Filter],
    trajectories: Trajectories,
    specs: Sequence[str] | None = None,
    **options: int,
) -> list[FilterEvaluation]:
    """:func:`evaluate_filter` for each filter (``options``: batch_size, seed,
    timing_trajectories); each evaluation's ``per_step_error`` is that filter's error curve."""
    names = specs if specs is not None else [""] * len(filters)
    evaluations = [
        evaluate_filter(f, trajectories, spec=spec, **options)  # type: ignore[arg-type]
        for f, spec in zip(filters, names, strict=True)
    ]
    unique_labels([e.row for e in evaluations])
    return evaluations


def unique_labels(rows: Sequence[ResultRow]) -> None:
    """Make every row's ``filter`` label unique, in place: two checkpoints of one kind (both
    "mepfrnn (30)") get their spec appended, and a spec given twice a running number, so table
    rows and per_step.csv columns can be told apart."""
    counts = Counter(row.filter for row in rows)
    for row in rows:
        if counts[row.filter] > 1:
            row.filter = f"{row.filter} [{row.spec}]"
    seen: Counter[str] = Counter()
    for row in rows:
        seen[row.filter] += 1
        if seen[row.filter] > 1:
            row.filter = f"{row.filter} #{seen[row.filter]}"


def _std(values: torch.Tensor) -> float:
    return float(values.std()) if values.numel() > 1 else 0.0


# --- specs ----------------------------------------------------------------------------------


def sweep_specs(sweep: str) -> list[str]:
    """``pf:200,1000,10000`` -> ``["pf:200", "pf:1000", "pf:10000"]``."""
    kind, sep, counts = sweep.partition(":")
    if not sep or not kind or not counts:
        raise MepfrnnError(
            f"sweep '{sweep}': expected KIND:N1,N2,... (for example pf:200,1000,10000)"
        )
    specs = []
    for count in counts.split(","):
        count = count.strip()
        if not count.isdigit() or int(count) <= 0:
            raise MepfrnnError(
                f"sweep '{sweep}': particle count '{count}' is not a positive integer"
            )
        specs.append(f"{kind}:{int(count)}")
    return specs


def build_filters(
    specs: Sequence[str],
    world: World,
    sim: SimConfig | None = None,
    device: torch.device | str = "cpu",
) -> list[Filter]:
    """Every spec's filter, built up front so that a bad spec fails before any long run."""
    return [build_filter(spec, world, sim, device) for spec in specs]


# --- tables ---------------------------------------------------------------------------------


def _mean_std(mean: float, std: float) -> str:
    return f"{mean:.4f} ({std:.4f})"


def format_ms(value: float | None) -> str:
    """Milliseconds per step for a table ("-" when not measured)."""
    return "-" if value is None else f"{value:.3f}"


def markdown_table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    """A Markdown table: header row, separator, one row per line of cells."""
    rows = [list(header), ["---"] * len(header), *map(list, lines)]
    return "\n".join("| " + " | ".join(cells) + " |" for cells in rows) + "\n"


def table1_markdown(rows: Sequence[ResultRow]) -> str:
    """The paper's Table 1: accuracy, size and time of each filter."""
    header = [
        "Filter",
        "MSE_c",
        "FSE",
        "Trainable parameters",
        "Particles",
        "Parameter memory (MB)",
        "Time (ms/step)",
    ]
    lines = [
        [
            r.filter,
            _mean_std(r.mse_c_mean, r.mse_c_std),
            _mean_std(r.fse_mean, r.fse_std),
            str(r.num_parameters),
            str(r.num_particles),
            f"{r.parameter_memory_mb:.4f}",
            format_ms(r.ms_per_step),
        ]
        for r in rows
    ]
    return markdown_table(header, lines)


def table2_markdown(rows: Sequence[ResultRow]) -> str:
    """The paper's Table 2: accuracy and time against the number of particles."""
    header = ["Filter", "Particles", "Sigma", "MSE_c", "FSE", "Time (ms/step)"]
    lines = [
        [
            r.kind,
            str(r.num_particles),
            "-" if r.likelihood_sigma is None else f"{r.likelihood_sigma:g}",
            _mean_std(r.mse_c_mean, r.mse_c_std),
            _mean_std(r.fse_mean, r.fse_std),
            format_ms(r.ms_per_step),
        ]
        for r in rows
    ]
    return markdown_table(header, lines)


def rows_csv(rows: Sequence[ResultRow]) -> str:
    """All fields of the rows as CSV (header = ResultRow's field names)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(ResultRow.model_fields), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in row.model_dump().items()})
    return buffer.getvalue()


def per_step_csv(evaluations: Sequence[FilterEvaluation]) -> str:
    """Columns ``step`` (1-based) and one mean xy error column per filter."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["step", *(e.row.filter for e in evaluations)])
    steps = max((len(e.per_step_error) for e in evaluations), default=0)
    for t in range(steps):
        cells = [
            f"{e.per_step_error[t]:.6f}" if t < len(e.per_step_error) else "" for e in evaluations
        ]
        writer.writerow([t + 1, *cells])
    return buffer.getvalue()
