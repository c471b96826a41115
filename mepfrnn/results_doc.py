"""``docs/results.md`` and its files under ``docs/results/``, from :mod:`mepfrnn.results`.

:func:`generate` evaluates the requested worlds (``<world>.json`` is saved right after each, so
an interrupted run keeps the finished worlds), then renders the document from the saved results
of every shipped world. Generated text goes between ``<!-- generated:start -->`` and
``<!-- generated:end -->``; anything outside the markers (the hand-written "What the tables
show") is kept untouched. Files per world: ``<world>-table1.csv``, ``<world>-table2.csv``,
``<world>-per-step.csv``, ``<world>-error.png`` (unless plotting is off) and ``<world>.json``;
``goals.csv`` for all worlds. Every file is written atomically.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Sequence
from pathlib import Path

from mepfrnn.atomic import atomic_write_text
from mepfrnn.errors import MepfrnnError
from mepfrnn.evaluate import (
    FilterEvaluation,
    ResultRow,
    format_ms,
    markdown_table,
    per_step_csv,
)
from mepfrnn.kinds import COLORS
from mepfrnn.results import (
    PAPER_NOTE,
    SENSOR_ESS_FRACTION,
    SENSOR_MARGIN,
    CheckpointSummary,
    GoalCheck,
    Log,
    ResultsConfig,
    WorldResults,
    check_goals,
    check_only,
    evaluate_world,
    load_results,
    paper_figures,
    paper_ratio,
    pf10000_ratio,
    results_json,
)
from mepfrnn.world import get_world, world_paths

START = "<!-- generated:start -->"
END = "<!-- generated:end -->"
DOCS_DIR = Path("docs")
RESULTS_NAME = "results.md"
FILES_DIR = "results"

NEW_HEAD = """# Results

The paper's Table 1 and Table 2 reproduced on every shipped world, the accuracy goals of
issue 11, and the mean error against time of every filter. Everything between the
`generated` markers below is written by `mepfrnn evaluate --all`; text outside them is written
by hand and kept when the tables are regenerated.

"""

NEW_TAIL = """
## What the tables show

_Placeholder, to be written by hand from the numbers above. This section is outside the
generated markers, so regenerating the tables keeps it._
"""


# --- files ---------------------------------------------------------------------------------


def splice(existing: str | None, block: str) -> str:
    """The document with ``block`` between the markers; text outside them is kept. A new
    document gets a head and a placeholder section; one without markers gets the block
    appended (nothing is lost); broken markers are an error."""
    body = f"{START}\n{block.strip()}\n{END}"
    if existing is None:
        return NEW_HEAD + body + "\n" + NEW_TAIL
    starts, ends = existing.count(START), existing.count(END)
    if starts == 0 and ends == 0:
        return existing.rstrip() + "\n\n" + body + "\n"
    if starts != 1 or ends != 1 or existing.index(START) > existing.index(END):
        raise MepfrnnError(
            f"the document has {starts} '{START}' and {ends} '{END}' markers (need one of each, "
            "start first); fix them by hand, nothing was written"
        )
    before, rest = existing.split(START, 1)
    after = rest.split(END, 1)[1]
    return before + body + after


# --- formatting ----------------------------------------------------------------------------


def _num(value: float) -> str:
    return f"{value:.4g}"


def _mean_std(mean: float, std: float) -> str:
    return f"{_num(mean)} ({_num(std)})"


def _int(value: int) -> str:
    return f"{value:,}".replace(",", " ")


def _na(value: object) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int):
        return _int(value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _paper_key(row: ResultRow) -> str:
    return row.kind if row.kind not in ("pf", "mkf") else f"{row.kind}:{row.num_particles}"


def _ratio_text(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"


def table1_markdown(results: WorldResults) -> str:
    """Table 1 with the paper's figures beside ours, each filter's MSE_c / PF (10 000)'s (ours
    on the Table 2 trajectories, the paper's from its two tables) and its mid-trajectory ESS."""
    lines = []
    for evaluation in results.table1:
        r = evaluation.row
        key = _paper_key(r)
        paper = paper_figures(results.world, key)
        lines.append(
            [
                r.filter,
                _mean_std(r.mse_c_mean, r.mse_c_std),
                _ratio_text(pf10000_ratio(results, key)),
                _ratio_text(paper_ratio(results.world, key)),
                "n/a" if r.mid_ess_fraction is None else f"{r.mid_ess_fraction:.2f}",
                _mean_std(r.fse_mean, r.fse_std),
                _int(r.num_parameters),
                _int(r.num_particles),
                f"{r.parameter_memory_mb:.3f}",
                format_ms(r.ms_per_step),
                _na(paper.mse_c),
                _na(paper.fse),
                _na(paper.num_parameters),
                _na(paper.ms_per_step),
            ]
        )
    header = [
        "Filter",
        "MSE_c",
        "vs PF 10k",
        "Paper vs PF 10k",
        "ESS / K at T/2",
        "FSE",
        "Trainable parameters",
        "Particles",
        "Parameter memory (MB)",
        "Time (ms/step)",
        "Paper MSE_c",
        "Paper FSE",
        "Paper parameters",
        "Paper time (ms/step)",
    ]
    return markdown_table(header, lines)


def table2_markdown(results: WorldResults) -> str:
    """Table 2 (PF and MKF against the particle count) and the mePFRNN reference rows."""
    lines = []
    for evaluation in results.table2:
        r = evaluation.row
        paper = paper_figures(results.world, _paper_key(r))
        lines.append(
            [
                r.filter,
                _int(r.num_particles),
                _na(r.likelihood_sigma),
                _mean_std(r.mse_c_mean, r.mse_c_std),
                _mean_std(r.fse_mean, r.fse_std),
                format_ms(r.ms_per_step),
                _na(paper.mse_c),
                _na(paper.ms_per_step),
            ]
        )
    for evaluation in results.table2_reference:
        r = evaluation.row
        lines.append(
            [
                f"{r.filter} (for comparison)",
                _int(r.num_particles),
                "",
                _mean_std(r.mse_c_mean, r.mse_c_std),
                _mean_std(r.fse_mean, r.fse_std),
                "see Table 1",
                "",
                "",
            ]
        )
    header = [
        "Filter",
        "Particles",
        "Sigma",
        "MSE_c",
        "FSE",
        "Time (ms/step)",
        "Paper MSE_c",
        "Paper time",
    ]
    return markdown_table(header, lines)


def training_time(c: CheckpointSummary) -> str:
    """'57.6 of 60 CPU-min, 1 thread' (or the wall minutes of an older run without a CPU
    log); a run whose epochs ran on several machines says on how many."""
    if c.cpu_minutes is None:
        return "-" if c.train_seconds is None else f"{c.train_seconds / 60:.1f} wall-min"
    spent = f"{c.cpu_minutes:.1f}"
    if c.cpu_budget_minutes is not None:
        spent += f" of {c.cpu_budget_minutes:g}"
    threads = "default threads" if c.threads is None else f"{c.threads} thread"
    threads += "" if c.threads == 1 else "s"
    where = f", {len(c.machines)} machines" if len(c.machines) > 1 else ""
    return f"{spent} CPU-min, {threads}{where}"


def checkpoints_markdown(results: WorldResults) -> str:
    """How each shipped checkpoint of the world was trained."""
    lines = []
    for c in results.checkpoints:
        epochs = "-" if c.epochs_run is None else str(c.epochs_run)
        lines.append(
            [
                f"`{c.path}`",
                str(c.best_epoch),
                epochs,
                training_time(c),
                c.recipe or "-",
                f"{_int(c.train_size)} / {_int(c.val_size)}",
                _num(c.val_mse_c),
                c.dtype,
                f"{c.weights_mb:.2f}",
            ]
        )
    header = [
        "Checkpoint",
        "Best epoch",
        "Epochs run",
        "Training: CPU-min of budget, threads",
        "Recipe",
        "Train / val trajectories",
        "Val MSE_c (manifest)",
        "Stored as",
        "weights.pt (MB)",
    ]
    return markdown_table(header, lines)


def goals_markdown(checks: Sequence[GoalCheck]) -> str:
    lines = [[c.world, c.goal, f"**{c.status}**", c.detail] for c in checks]
    return markdown_table(["World", "Goal", "Status", "Numbers"], lines)


def settings_markdown(worlds: Sequence[WorldResults]) -> str:
    lines = []
    for r in worlds:
        load = (
            "-" if r.load_average is None else f"{r.load_average[0]:.1f} / {r.load_average[1]:.1f}"
        )
        lines.append(
            [
                r.world,
                _int(r.test_size),
                _int(r.sweep_test_size),
                str(r.steps),
                str(r.threads),
                r.device,
                load,
                f"{r.seconds / 60:.1f}",
                r.created,
                f"`{r.git_commit[:10]}`",
                r.machine or "not recorded",
            ]
        )
    header = [
        "World",
        "Table 1 test trajectories",
        "Table 2 test trajectories",
        "Steps",
        "Torch threads",
        "Device",
        "Load average before / after",
        "Run (min)",
        "Created (UTC)",
        "Commit",
        "Machine",
    ]
    return markdown_table(header, lines)


def world_markdown(results: WorldResults, files: Path, plotted: bool) -> str:
    """The section of one world. ``files`` is the folder of the CSV/PNG files, relative to the
    document."""
    world = results.world
    parts = [f"## {world}\n"]
    try:
        description = get_world(world).description
    except MepfrnnError:
        description = ""
    if description:
        parts.append(f"{description}.\n")
    parts.append(
        f"### Table 1: {world}, {_int(results.test_size)} test trajectories\n\n"
        + table1_markdown(results)
    )
    if results.missing:
        parts.append(
            "Not shipped, so not in the table: "
            + ", ".join(f"`{kind}`" for kind in results.missing)
            + ".\n"
        )
    if results.table2:
        parts.append(
            f"### Table 2: {world}, the first {_int(results.sweep_test_size)} of the same test "
            "trajectories\n\n" + table2_markdown(results)
        )
    curves = f"{files.as_posix()}/{world}-error.png"
    if plotted:
        parts.append(
            f"### Mean xy error against the time step\n\n![{world}: mean xy error against the "
            f"time step]({curves})\n\nSolid: Table 1 filters on {_int(results.test_size)} "
            f"trajectories; dashed: the 10 000-particle filters of Table 2 on "
            f"{_int(results.sweep_test_size)}.\n"
        )
    base = f"{files.as_posix()}/{world}"
    parts.append(
        f"Data: [Table 1]({base}-table1.csv), [Table 2]({base}-table2.csv), "
        f"[error per step]({base}-per-step.csv), [everything]({base}.json).\n"
    )
    if results.checkpoints:
        parts.append("### Checkpoints\n\n" + checkpoints_markdown(results))
    for note in [*results.notes, *provenance_notes(results)]:
        parts.append(f"Note: {note}.\n")
    return "\n".join(parts)


def _when(stamp: str) -> str:
    """'2026-12-22 06:26 UTC (commit `c58b402919`, AMD EPYC, 2 cores, AVX2)' from
    '<ISO time> <commit>[ <machine>]' (:attr:`WorldResults.stamp`)."""
    created, commit, *machine = stamp.split(" ", 2)
    where = "".join(f", {name}" for name in machine)
    return f"{created[:16].replace('T', ' ')} UTC (commit `{commit[:10]}`{where})"


def provenance_notes(results: WorldResults) -> list[str]:
    """When rows kept by ``--only`` were made: one note for the whole world, naming the rows
    of each earlier run and saying the rest are from the results' own run."""
    earlier: dict[str, list[str]] = {}
    rows = (*results.table1, *results.table2, *results.table2_reference)
    for evaluation in rows:
        if evaluation.evaluated:
            names = earlier.setdefault(evaluation.evaluated, [])
            if evaluation.row.filter not in names:
                names.append(evaluation.row.filter)
    if not earlier:
        return []
    newer = [e.row.filter for e in rows if not e.evaluated]
    runs = "; ".join(
        f"{', '.join(names)} on {_when(stamp)}" for stamp, names in sorted(earlier.items())
    )
    return [
        f"the rows come from more than one run (`mepfrnn evaluate --all --only` re-evaluates a "
        f"retrained model's rows and keeps the others): {runs}; "
        f"{', '.join(dict.fromkeys(newer))} on {_when(results.stamp)}"
    ]


def document_block(worlds: Sequence[WorldResults], files: Path, plotted: set[str]) -> str:
    """Everything between the markers."""
    sizes = sorted({(r.test_size, r.sweep_test_size) for r in worlds})
    command = " / ".join(
        f"`mepfrnn evaluate --all --test-size {n} --sweep-test-size {m}`" for n, m in sizes
    )
    checks = [check for r in worlds for check in check_goals(r)]
    parts = [
        "<!-- Written by `mepfrnn evaluate --all`: do not edit between these markers. -->\n",
        "## How these numbers were made\n",
        f"Made with {command or '`mepfrnn evaluate --all`'} (see `docs/filters.md` for the "
        "evaluator). Every filter starts with an unknown pose (global localization, the "
        "paper's setting) on the test split (seed 3); Table 1 uses the first N test "
        "trajectories and Table 2 the first M of the same ones (10 000 particles are slow on "
        "a CPU). MSE_c is the mean over the steps of the squared xy error, FSE the xy error at "
        "the last step, both reported as mean (std) over trajectories. Time is milliseconds "
        "per step filtering ONE trajectory streaming, as in the paper, averaged over a few "
        "trajectories after a warm-up; it depends on the machine and its load (recorded "
        "below). Parameter memory is that of the trainable parameters at float32 (HeavyGRU is "
        "stored in float16 on disk: see its `weights.pt` size). Sigma in Table 2 is the "
        "width of the Gaussian range likelihood the filter weights with: the PF's follows its "
        "particle count (0.3 up to 1 000, 0.15 at 10 000: the validation sweep in "
        "`docs/filters.md`), the MKF's r is 0.3.\n",
        settings_markdown(worlds),
        f"The paper's figures. {PAPER_NOTE}\n",
        "## The ratio to PF (10 000), and the weights\n",
        "Our maps are not the paper's, so the column that travels between them is *vs PF "
        "10k*: a filter's MSE_c divided by PF (10 000)'s on the same trajectories (the first M "
        "of Table 1's runs, those of Table 2), beside the paper's own ratio (its Table 1 row "
        "over its Table 2 PF (10 000) row). *ESS / K at T/2* is the mean effective sample "
        "size of a filter's weights after the middle step, over the same M trajectories, as a "
        "fraction of its particles: 1 means equal weights (the weights carry nothing), a PF's "
        "is far below 1 after a measurement.\n",
        "## Accuracy goals\n",
        "From issue 11 (targets, not tests): each mePFRNN variant beats PF (200) and MKF (50) "
        "by at least 3x in MSE_c (Table 1) with fewer trainable parameters than PFRNN, "
        "HeavyGRU and EnsembleGRU; mePFRNN's MSE_c / PF (10 000)'s is at most the paper's "
        "ratio on the same world (on the Table 2 trajectories); mePFRNN-W is at least as good "
        "as mePFRNN; mePFRNN-S has a mean ESS after the middle step below "
        f"{SENSOR_ESS_FRACTION:g} K and an MSE_c at most {SENSOR_MARGIN:g} x PF (200)'s.\n",
        goals_markdown(checks),
    ]
    parts.extend(world_markdown(r, files, r.world in plotted) for r in worlds)
    return "\n".join(parts)


# --- CSV -----------------------------------------------------------------------------------


def table1_csv(results: WorldResults) -> str:
    """Every ResultRow field of Table 1, plus the paper's figures (empty where unknown)."""
    paper_fields = ["paper_mse_c", "paper_fse", "paper_num_parameters", "paper_ms_per_step"]
    buffer = io.StringIO()
    writer = csv.DictWriter(
        buffer, fieldnames=[*ResultRow.model_fields, *paper_fields], lineterminator="\n"
    )
    writer.writeheader()
    for evaluation in results.table1:
        row = evaluation.row.model_dump()
        paper = paper_figures(results.world, _paper_key(evaluation.row)).model_dump()
        row.update({f"paper_{key}": value for key, value in paper.items()})
        writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return buffer.getvalue()


def rows_csv(rows: Sequence[ResultRow], comparison: Sequence[ResultRow] = ()) -> str:
    """ResultRow fields and a ``role`` column (``table`` or ``comparison``)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(
        buffer, fieldnames=[*ResultRow.model_fields, "role"], lineterminator="\n"
    )
    writer.writeheader()
    for role, group in (("table", rows), ("comparison", comparison)):
        for row in group:
            values = {k: ("" if v is None else v) for k, v in row.model_dump().items()}
            writer.writerow({**values, "role": role})
    return buffer.getvalue()


def goals_csv(checks: Sequence[GoalCheck]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(GoalCheck.model_fields), lineterminator="\n")
    writer.writeheader()
    for check in checks:
        writer.writerow(check.model_dump())
    return buffer.getvalue()


def curve_evaluations(results: WorldResults) -> list[tuple[FilterEvaluation, bool]]:
    """The curves of the plot and the per-step CSV: Table 1, then the Table 2 filters that
    are not in Table 1 (dashed: fewer trajectories)."""
    in_table1 = {e.row.spec for e in results.table1}
    extra = [e for e in results.table2 if e.row.spec not in in_table1]
    return [(e, False) for e in results.table1] + [(e, True) for e in extra]


# --- the whole document --------------------------------------------------------------------


def _plot(results: WorldResults, path: Path) -> None:
    from mepfrnn.plots import Curve, plot_error_curves

    curves = [
        Curve(
            label=e.row.filter + (f" ({_int(e.row.trajectories)} traj.)" if dashed else ""),
            values=e.per_step_error,
            color=COLORS.get(e.row.kind, (127, 127, 127)),
            dashed=dashed,
        )
        for e, dashed in curve_evaluations(results)
    ]
    title = (
        f"{results.world}: mean xy error, unknown start ({_int(results.test_size)} trajectories)"
    )
    plot_error_curves(curves, path, title)


def write_documents(
    worlds: Sequence[WorldResults], docs_dir: Path = DOCS_DIR, plot: bool = True
) -> list[Path]:
    """Write every world's CSVs (and PNG with ``plot``), ``goals.csv`` and the generated part
    of ``results.md``; returns the paths written. A world whose PNG is not redrawn keeps the
    link when an earlier PNG exists."""
    docs_dir = Path(docs_dir)
    files_dir = docs_dir / FILES_DIR
    document = docs_dir / RESULTS_NAME
    existing = document.read_text() if document.is_file() else None
    written: list[Path] = []
    plotted: set[str] = set()
    try:
        text_files: dict[Path, str] = {}
        for r in worlds:
            text_files[files_dir / f"{r.world}-table1.csv"] = table1_csv(r)
            text_files[files_dir / f"{r.world}-table2.csv"] = rows_csv(
                [e.row for e in r.table2], [e.row for e in r.table2_reference]
            )
            text_files[files_dir / f"{r.world}-per-step.csv"] = per_step_csv(
                [e for e, _ in curve_evaluations(r)]
            )
        text_files[files_dir / "goals.csv"] = goals_csv(
            [check for r in worlds for check in check_goals(r)]
        )
        for r in worlds:
            png = files_dir / f"{r.world}-error.png"
            if plot:
                _plot(r, png)
                written.append(png)
            if png.is_file():
                plotted.add(r.world)
        text_files[document] = splice(existing, document_block(worlds, Path(FILES_DIR), plotted))
        for path, text in text_files.items():
            atomic_write_text(path, text)
            written.append(path)
    except OSError as error:
        raise MepfrnnError(f"cannot write the results under {docs_dir}: {error}") from None
    return written


#: Section order of the document (the paper's); other shipped worlds follow by name.
WORLD_ORDER = ("world10", "world18", "world27", "labyrinth")


def shipped_world_names() -> list[str]:
    """The shipped worlds in the document's order."""
    names = list(world_paths())
    rank = {name: i for i, name in enumerate(WORLD_ORDER)}
    return sorted(names, key=lambda name: (rank.get(name, len(rank)), name))


def saved_results(files_dir: Path, world: str) -> WorldResults | None:
    """The world's saved results in ``files_dir`` (None when there are none)."""
    path = Path(files_dir) / f"{world}.json"
    return load_results(path) if path.is_file() else None


def generate(
    worlds: Sequence[str] | None = None,
    config: ResultsConfig | None = None,
    docs_dir: Path = DOCS_DIR,
    plot: bool = True,
    log: Log | None = None,
    ray_address: str | None = None,
) -> list[Path]:
    """Evaluate ``worlds`` (default: every shipped world), save each world's JSON as soon as
    it is done, then render the document from the saved results of every shipped world (so
    re-evaluating one world keeps the others' tables). ``ray_address`` (``""``: a local Ray)
    evaluates the worlds as Ray tasks (mepfrnn.cluster) instead of one after the other.
    ``config.only`` re-evaluates only the rows it names, keeping each world's saved ones
    (:func:`mepfrnn.results.evaluate_world`)."""
    config = config or ResultsConfig()
    docs_dir = Path(docs_dir)
    files_dir = docs_dir / FILES_DIR
    names = list(worlds) if worlds else shipped_world_names()
    world_models = [get_world(name) for name in names]  # a bad name fails before any run
    document = docs_dir / RESULTS_NAME
    if document.is_file():
        splice(document.read_text(), "")  # broken markers fail before any run
    if plot:
        from mepfrnn.plots import require_matplotlib

        require_matplotlib()
    fresh: dict[str, WorldResults] = {}
    if config.only:
        check_only(config)
        if ray_address is not None:
            raise MepfrnnError("--only re-evaluates rows of the saved results: leave out --ray")
    if ray_address is not None:
        from mepfrnn.cluster import evaluate_on_ray

        evaluations: Iterable[WorldResults] = evaluate_on_ray(
            world_models, config, ray_address or None
        )
    else:
        evaluations = (
            evaluate_world(world, config, log, saved_results(files_dir, world.name))
            for world in world_models
        )
    for results in evaluations:  # each world saved as soon as it is done
        try:
            atomic_write_text(files_dir / f"{results.world}.json", results_json(results))
        except OSError as error:
            raise MepfrnnError(f"cannot write results to {files_dir}: {error}") from None
        fresh[results.world] = results
    everything: list[WorldResults] = []
    order = shipped_world_names() + [n for n in fresh if n not in shipped_world_names()]
    for name in order:
        if name in fresh:
            everything.append(fresh[name])
        elif (files_dir / f"{name}.json").is_file():
            everything.append(load_results(files_dir / f"{name}.json"))
    return write_documents(everything, docs_dir, plot)


__all__ = [
    "END",
    "START",
    "document_block",
    "generate",
    "splice",
    "write_documents",
]
