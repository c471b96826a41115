"""The results generator: goals from hand-made rows, the generated markers, and a tiny run."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from conftest import REPO

from mepfrnn.cli import main
from mepfrnn.devices import machine_name
from mepfrnn.errors import MepfrnnError
from mepfrnn.evaluate import FilterEvaluation, ResultRow
from mepfrnn.kinds import NEURAL_KINDS
from mepfrnn.plots import require_matplotlib
from mepfrnn.results import (
    ResultsConfig,
    WorldResults,
    check_goals,
    load_results,
    paper_figures,
)
from mepfrnn.results_doc import END, START, _when, generate, splice


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


def evaluation(kind: str, mse: float, params: int = 0, particles: int = 30, n: int = 100):
    row = ResultRow(
        filter=f"{kind} ({particles})",
        spec=kind if kind not in ("pf", "mkf") else f"{kind}:{particles}",
        kind=kind,
        world="world10",
        trajectories=n,
        steps=100,
        mse_c_mean=mse,
        mse_c_std=1.0,
        fse_mean=mse / 2,
        fse_std=0.5,
        num_parameters=params,
        num_particles=particles,
        parameter_memory_mb=params * 4 / 2**20,
        ms_per_step=0.1,
    )
    return FilterEvaluation(row=row, per_step_error=[mse] * 100)


def world_results(world: str, table1, table2=(), reference=()) -> WorldResults:
    return WorldResults(
        world=world,
        fingerprint="x",
        test_size=100,
        sweep_test_size=50,
        steps=100,
        seed=0,
        timing_trajectories=1,
        threads=1,
        device="cpu",
        seconds=1.0,
        created="now",
        git_commit="abc",
        table1=list(table1),
        table2=list(table2),
        table2_reference=list(reference),
        checkpoints=[],
        missing=[],
    )


def by_goal(checks, variant: str) -> dict[str, str]:
    return {c.goal.split(" (")[0]: c.status for c in checks if c.goal.startswith(variant + " ")}


def test_goals_are_met_or_missed_from_the_numbers() -> None:
    sensor = evaluation("mepfrnn-s", 0.45, 28_768)
    sensor.row.mid_ess_fraction, sensor.row.subset_trajectories = 0.5, 50
    me = evaluation("mepfrnn", 0.8, 28_802)
    me.row.subset_mse_c_mean, me.row.subset_trajectories = 1.1, 50  # on Table 2's trajectories
    table1 = [
        me,
        evaluation("mepfrnn-w", 0.9, 29_122),
        sensor,
        evaluation("pfrnn", 2.0, 99_472),
        evaluation("heavygru", 2.0, 2_986_311),
        evaluation("ensemblegru", 2.0, 29_000),  # more than mePFRNN, fewer than mePFRNN-W
        evaluation("pf", 2.5, 0, 200),
        evaluation("mkf", 1.9, 0, 50),
    ]
    table2 = [evaluation("pf", 0.8, 0, 10_000, 50)]
    reference = [evaluation("mepfrnn", 9.9, 28_802, 30, 50)]  # older files: used only without
    checks = check_goals(world_results("world10", table1, table2, reference))
    assert by_goal(checks, "mePFRNN") == {
        "mePFRNN beats PF": "met",  # 0.8 / 2.5 = 0.32 <= 1/3
        "mePFRNN beats MKF": "missed",  # 0.8 / 1.9 = 0.42
        "mePFRNN has fewer parameters than PFRNN, HeavyGRU, EnsembleGRU": "met",
        "mePFRNN / PF": "met",  # 1.1 / 0.8 = 1.375 <= the paper's 0.87 / 0.58 = 1.5
    }
    w = by_goal(checks, "mePFRNN-W")
    assert w["mePFRNN-W beats PF"] == "missed"  # 0.36
    assert w["mePFRNN-W has fewer parameters than PFRNN, HeavyGRU, EnsembleGRU"] == "missed"
    assert w["mePFRNN-W at least as good as mePFRNN"] == "missed"  # 0.9 > 0.8
    s = by_goal(checks, "mePFRNN-S")
    assert s == {"mePFRNN-S beats PF": "met"}  # 0.45 / 2.5 = 0.18 <= 0.2
    weights = next(c for c in checks if c.goal.startswith("mePFRNN-S's weights"))
    assert weights.status == "met" and "15 of 30" in weights.detail  # ESS 0.5 K
    detail = next(c.detail for c in checks if c.goal.startswith("mePFRNN beats MKF"))
    assert "ratio 0.421" in detail
    ratio = next(c.detail for c in checks if c.goal.startswith("mePFRNN / PF"))
    assert "ratio 1.38" in ratio and "50 trajectories" in ratio
    # an older result file without the subset figure falls back to its reference row
    me.row.subset_mse_c_mean = None
    older = check_goals(world_results("world10", table1, table2, reference))
    assert by_goal(older, "mePFRNN")["mePFRNN / PF"] == "missed"  # 9.9 / 0.8
    sensor.row.mid_ess_fraction = 0.75
    again = check_goals(world_results("world10", table1, table2, reference))
    assert next(c for c in again if c.goal.startswith("mePFRNN-S's")).status == "missed"


def test_goals_without_rows_are_not_applicable() -> None:
    checks = check_goals(world_results("world18", [evaluation("pf", 2.0, 0, 200)]))
    assert {c.status for c in checks} == {"n/a"}
    assert [c.goal for c in checks][:2] == ["mePFRNN: all goals", "mePFRNN-W: all goals"]
    checks = check_goals(world_results("world18", [evaluation("mepfrnn", 1.0, 28_802)]))
    assert {c.status for c in checks} == {"n/a"}  # nothing to compare it with
    assert any("2.27" in c.goal for c in checks)  # the paper's world18 ratio, 6.89 / 3.04


def test_the_ratio_column_divides_by_pf10000_on_the_same_trajectories(tmp_path: Path) -> None:
    from mepfrnn.results_doc import table1_markdown

    me = evaluation("mepfrnn", 0.8, 28_802)
    me.row.subset_mse_c_mean, me.row.subset_trajectories, me.row.mid_ess_fraction = 1.2, 50, 0.98
    table = table1_markdown(
        world_results(
            "world10", [me, evaluation("pf", 2.5, 0, 200)], [evaluation("pf", 0.8, 0, 10_000)]
        )
    )
    header, _, mine, pf = table.splitlines()[:4]
    assert "| vs PF 10k | Paper vs PF 10k | ESS / K at T/2 |" in header
    assert "| 1.5 | 1.5 | 0.98 |" in mine  # ours 1.2 / 0.8; the paper's 0.87 / 0.58
    assert "| n/a | 23.6 | n/a |" in pf  # PF (200) without a subset figure; paper 13.70 / 0.58


def test_paper_figures_quote_both_tables() -> None:
    from mepfrnn.results import PAPER_FIGURES, paper_ratio

    assert paper_figures("world27", "pfrnn").num_parameters == 465_392
    assert paper_figures("labyrinth", "mepfrnn").mse_c == "1.43 (13.27)"
    assert paper_figures("world18", "mkf:10000").fse == "0.21 (0.11)"
    assert paper_figures("world10", "pf:1000").mse_c is None  # the paper has no such row
    for world, rows in PAPER_FIGURES.items():  # every row of Table 1 and Table 2, every world
        assert set(rows) == {"mepfrnn", "pfrnn", "heavygru", "ensemblegru"} | {
            "pf:200",
            "mkf:50",
            "pf:10000",
            "mkf:10000",
        }, world
    # the paper's mePFRNN / PF (10 000) ratios: the targets of issue 11
    expected = {"world10": 1.5, "world18": 2.27, "world27": 0.83, "labyrinth": 0.93}
    for world, ratio in expected.items():
        assert paper_ratio(world, "mepfrnn") == pytest.approx(ratio, abs=0.01)
    assert paper_ratio("world10", "pf:1000") is None


def test_splice_keeps_hand_written_text() -> None:
    new = splice(None, "TABLES 1")
    assert new.index(START) < new.index("TABLES 1") < new.index(END)
    assert "What the tables show" in new.split(END)[1]
    edited = new.replace("_Placeholder", "Our reading: mePFRNN wins. _Placeholder")
    again = splice(edited, "TABLES 2")
    assert "TABLES 1" not in again and "TABLES 2" in again
    assert again.split(START)[0] == edited.split(START)[0]
    assert again.split(END)[1] == edited.split(END)[1]
    assert "Our reading: mePFRNN wins." in again
    plain = "# My notes\n\nkeep me\n"
    appended = splice(plain, "T")
    assert appended.startswith(plain.rstrip()) and appended.rstrip().endswith(END)
    for broken in (f"{START} a", f"{END} a {START}", f"{START}{START}{END}"):
        with pytest.raises(MepfrnnError, match="markers"):
            splice(broken, "T")


def tiny_config(tmp_path: Path, **fields: object) -> ResultsConfig:
    """A results run small enough for a test: 12 / 5 test trajectories, no checkpoints, one PF."""
    defaults: dict[str, object] = {
        "test_size": 12,
        "sweep_test_size": 5,
        "timing_trajectories": 1,
        "checkpoints": tmp_path / "no-checkpoints",
        "data_dir": tmp_path / "data",
        "classical": ("pf:50",),
        "sweep": ("pf:50",),
    }
    return ResultsConfig(**(defaults | fields))


def test_generate_writes_the_document_and_keeps_other_worlds(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    config = tiny_config(tmp_path, classical=("pf:50", "mkf:10"), sweep=("pf:50", "pf:300"))
    written = generate(["world10"], config, docs, plot=False)
    names = {p.name for p in written}
    assert {"results.md", "world10-table1.csv", "world10-table2.csv", "goals.csv"} <= names
    saved = load_results(docs / "results" / "world10.json")
    assert saved.test_size == 12 and saved.sweep_test_size == 5
    assert saved.missing == list(NEURAL_KINDS)  # no checkpoints at all
    assert [e.row.filter for e in saved.table1] == ["PF (50)", "MKF (10)"]
    assert [e.row.trajectories for e in saved.table2] == [5, 5]
    assert len(saved.table1[0].per_step_error) == 100
    text = (docs / "results.md").read_text()
    assert "### Table 1: world10, 12 test trajectories" in text
    assert "the first 5 of the same test trajectories" in text
    assert "Not shipped, so not in the table" in text
    csv_lines = (docs / "results" / "world10-table1.csv").read_text().splitlines()
    assert len(csv_lines) == 3 and csv_lines[0].endswith("paper_ms_per_step")

    # Hand-written text survives; another world is added without re-running world10.
    (docs / "results.md").write_text(text.replace("_Placeholder", "HAND WRITTEN _Placeholder"))
    generate(["labyrinth"], config.model_copy(update={"sweep": ()}), docs, plot=False)
    again = (docs / "results.md").read_text()
    assert "HAND WRITTEN" in again
    assert "## world10" in again and "## labyrinth" in again
    assert again.index("## labyrinth") > again.index("## world10")  # shipped-world order


def test_missing_matplotlib_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MepfrnnError, match=r"pip install -e '\.\[docs\]'"):
        require_matplotlib()


def test_plot_is_a_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from mepfrnn.plots import Curve, plot_error_curves

    path = tmp_path / "e.png"
    plot_error_curves([Curve("a", [3.0, 2.0, 1.0], (10, 20, 30), dashed=True)], path, "t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["evaluate", "--all", "--filter", "pf"], "--filter"),
        (["evaluate", "--all", "--sweep-test-size", "0"], "--sweep-test-size"),
        (["evaluate", "--filter", "pf"], "--world"),
        (["evaluate", "--all", "--world", "no-such-world", "--no-plot"], "unknown world"),
    ],
)
def test_command_errors(argv, words, capsys, tmp_path: Path) -> None:
    assert main([*argv, "--docs", str(tmp_path / "docs")]) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "docs").exists()


def test_a_broken_checkpoint_fails_before_anything_is_written(tmp_path: Path) -> None:
    broken = tmp_path / "ckpt" / "world10" / "pfrnn"
    broken.mkdir(parents=True)
    (broken / "manifest.json").write_text("{not json")
    (broken / "weights.pt").write_bytes(b"junk")
    config = ResultsConfig(
        test_size=5, sweep_test_size=2, checkpoints=tmp_path / "ckpt", data_dir=tmp_path / "d"
    )
    with pytest.raises(MepfrnnError, match="corrupt checkpoint manifest"):
        generate(["world10"], config, tmp_path / "docs", plot=False)
    assert not (tmp_path / "docs").exists() and not (tmp_path / "d").exists()


def test_checkpoint_table_shows_cpu_minutes_of_the_budget_and_machines(tmp_path: Path) -> None:
    """The checkpoint table reports the CPU time spent of the run's CPU budget and its thread
    count (not one invocation's wall-clock --minutes), and how many machines its epochs saw."""
    import json
    import shutil

    from mepfrnn.results import summarize_checkpoint
    from mepfrnn.results_doc import training_time

    run = tmp_path / "mepfrnn"
    shutil.copytree(REPO / "checkpoints" / "equal-budget" / "world10" / "mepfrnn", run)
    manifest = json.loads((run / "manifest.json").read_text())
    config = manifest["train_config"]
    budget, threads = config["budget_minutes"], config["threads"]
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    for line in lines[:-2]:
        line.pop("machine", None)  # logged before the field existed
    lines[-2]["machine"], lines[-1]["machine"] = "CPU A, 2 cores", "CPU B, 2 cores"
    lines[-1]["cpu_seconds"] = 3456.0
    (run / "metrics.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    summary = summarize_checkpoint(run)
    assert summary.cpu_minutes == pytest.approx(57.6)
    assert summary.cpu_budget_minutes == budget > 57.6 and summary.threads == threads == 1
    assert summary.machines == ["not recorded", "CPU A, 2 cores", "CPU B, 2 cores"]
    assert training_time(summary) == f"57.6 of {budget:g} CPU-min, 1 thread, 3 machines"


def test_a_checkpoint_says_which_recipe_it_was_trained_with() -> None:
    from mepfrnn.train import FAST_RECIPE, TrainConfig, recipe_of

    paper = TrainConfig().model_dump()
    assert recipe_of(paper) == "paper"
    # older manifests have no schedule fields: the defaults, the paper's
    older = {k: v for k, v in paper.items() if k not in ("lr_schedule", "warmup_steps")}
    assert recipe_of(older) == "paper"
    fast = {**paper, **FAST_RECIPE}
    assert recipe_of(fast) == "fast"
    assert recipe_of({**fast, "precision": "float32"}) == "fast"  # where bfloat16 does not pay
    assert recipe_of({**fast, "lr": 1e-3}) == "fast, lr 0.001"  # a model's own peak rate
    assert recipe_of({**fast, "optimizer": "rmsprop"}) == "custom"
    assert recipe_of({**paper, "warmup_steps": 5}) == "custom"


def test_only_re_evaluates_the_named_rows_and_keeps_the_others(tmp_path: Path) -> None:
    """``--only KIND`` after retraining one model: its rows are evaluated again, every other row
    comes from the saved JSON (here tampered with, so a kept row is seen to be kept), marked
    with the run that made it, and the document says which rows come from which run. Saved
    rows that no longer match refuse, naming why."""
    import json
    import shutil

    root = tmp_path / "ckpt" / "world10"
    for kind in ("mepfrnn", "pfrnn"):
        shutil.copytree(REPO / "checkpoints" / "equal-budget" / "world10" / kind, root / kind)
    docs = tmp_path / "docs"
    config = tiny_config(
        tmp_path,
        timing_trajectories=0,
        checkpoints=tmp_path / "ckpt",
        models=("mepfrnn", "pfrnn"),
        sweep=("pf:50", "mkf:20"),
    )
    only = config.model_copy(update={"only": ("pfrnn",)})
    with pytest.raises(MepfrnnError, match="evaluate the whole world first"):
        generate(["world10"], only, docs, plot=False)
    generate(["world10"], config, docs, plot=False)
    path = docs / "results" / "world10.json"
    first = load_results(path)
    assert [e.row.filter for e in first.table1] == ["mePFRNN", "PFRNN", "PF (50)"]
    assert [e.row.filter for e in first.table2_reference] == ["mePFRNN"]

    saved = json.loads(path.read_text())
    saved["table1"][1]["row"]["mse_c_mean"] = 999.0  # PFRNN: to be evaluated again
    saved["table1"][2]["row"]["mse_c_mean"] = 777.0  # PF (50): to be kept
    saved["table2"][1]["row"]["mse_c_mean"] = 555.0  # MKF (20): to be kept
    path.write_text(json.dumps(saved))
    generate(["world10"], only, docs, plot=False)
    again = load_results(path)
    assert [e.row.filter for e in again.table1] == ["mePFRNN", "PFRNN", "PF (50)"]
    assert again.table1[1].row.mse_c_mean == pytest.approx(first.table1[1].row.mse_c_mean)
    kept = again.table1[0].model_copy(update={"evaluated": None})
    assert kept == first.table1[0]  # mePFRNN: kept as it was, marked with its run
    assert again.table2_reference[0].row == first.table2_reference[0].row
    assert again.table1[2].row.mse_c_mean == 777.0 and again.table2[1].row.mse_c_mean == 555.0
    assert first.machine == machine_name()  # the Time column depends on it
    first_run = first.stamp
    assert first_run == f"{first.created} {first.git_commit} {first.machine}"
    assert [e.evaluated for e in again.table1] == [first_run, None, first_run]
    assert [e.evaluated for e in again.table2] == [first_run, first_run]
    text = (docs / "results.md").read_text()
    when = (
        f"{first.created[:16].replace('T', ' ')} UTC (commit `{first.git_commit[:10]}`, "
        f"{first.machine})"
    )
    assert f"mePFRNN, PF (50), MKF (20) on {when}; PFRNN on " in text
    assert f"| `{again.git_commit[:10]}` | {machine_name()} |" in text  # the settings table

    # A classical kind re-evaluates all its counts, in both tables; a row kept twice keeps
    # the time of the run that made it.
    generate(["world10"], config.model_copy(update={"only": ("pf",)}), docs, plot=False)
    third = load_results(path)
    assert third.table1[2].row.mse_c_mean == pytest.approx(first.table1[2].row.mse_c_mean)
    assert third.table2[1].row.mse_c_mean == 555.0  # MKF kept still
    second_run = again.stamp
    assert [e.evaluated for e in third.table1] == [first_run, second_run, None]
    assert [e.evaluated for e in third.table2] == [None, first_run]

    manifest = json.loads((root / "mepfrnn" / "manifest.json").read_text())
    manifest["created"] = "2030-01-01T00:00:00+00:00"  # another mePFRNN than the saved row's
    (root / "mepfrnn" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(MepfrnnError, match=r"re-evaluate it too \(--only mepfrnn\)"):
        generate(["world10"], only, docs, plot=False)
    bigger = only.model_copy(update={"test_size": 13})
    with pytest.raises(MepfrnnError, match="test trajectories 12, this run 13"):
        generate(["world10"], bigger, docs, plot=False)
    with pytest.raises(MepfrnnError, match="--only heavy: not a filter of the tables"):
        generate(["world10"], config.model_copy(update={"only": ("heavy",)}), docs, plot=False)
    assert load_results(path) == third  # nothing written by a refused run


def test_a_row_says_when_and_where_it_was_made() -> None:
    """Rows kept from runs made before machines were recorded say when and at which commit;
    newer ones also name the machine, which their Time column depends on."""
    assert _when("2026-12-22T06:26:40+00:00 c58b402919ab") == (
        "2026-12-22 06:26 UTC (commit `c58b402919`)"
    )
    assert _when("2026-12-24T18:57:54+00:00 8c654e615f00 AMD EPYC, 2 cores, AVX-512 BF16") == (
        "2026-12-24 18:57 UTC (commit `8c654e615f`, AMD EPYC, 2 cores, AVX-512 BF16)"
    )


def test_only_needs_all(capsys) -> None:
    assert main(["evaluate", "--world", "world10", "--filter", "pf", "--only", "pf"]) == 2
    assert "--only keeps rows of the saved --all results" in capsys.readouterr().err
