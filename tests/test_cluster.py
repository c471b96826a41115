"""Recipes on Ray (mepfrnn.cluster): a local Ray runs a two-run recipe of tiny budgets end to
end; every finished run's files come back into its own folder, loadable, and a resume of the
same recipe on Ray continues each run instead of starting over."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mepfrnn.checkpoint import load_checkpoint
from mepfrnn.cli import main
from mepfrnn.train import read_run

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def recipe(tmp_path: Path, epochs: int) -> Path:
    defaults = {
        "train_size": 16,
        "val_size": 8,
        "batch_size": 8,
        "threads": 1,
        "epochs": epochs,
        "sim": {"steps": 8},
        "data_dir": str(tmp_path / "data"),
    }
    runs = [
        {"world": "world10", "model": "mepfrnn", "out": str(tmp_path / "a")},
        {"world": "labyrinth", "model": "mepfrnn", "out": str(tmp_path / "b")},
    ]
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps({"defaults": defaults, "runs": runs}))
    return path


def test_a_recipe_runs_on_ray_and_its_checkpoints_come_back(
    tmp_path: Path, local_ray: None, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["train", "--recipe", str(recipe(tmp_path, 1)), "--ray"]) == 0
    out = capsys.readouterr().out
    assert "Ray: 2 runs done, 0 failed" in out
    for name, world in (("a", "world10"), ("b", "labyrinth")):
        model, manifest = load_checkpoint(tmp_path / name)
        assert manifest.world_name == world and manifest.epochs == 1
        assert read_run(tmp_path / name).epoch == 1
    # --resume with more epochs continues both runs on Ray from their committed state.
    args = ["train", "--recipe", str(recipe(tmp_path, 2)), "--ray", "--resume"]
    assert main(args) == 0
    assert [read_run(tmp_path / n).epoch for n in ("a", "b")] == [2, 2]
    lines = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1, 2]


def test_ray_needs_a_recipe(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--world", "world10", "--model", "mepfrnn", "--ray"]) == 2
    assert "--ray runs the runs of a recipe" in capsys.readouterr().err


def test_a_two_trial_sweep_writes_the_best_trial_as_a_checkpoint(
    tmp_path: Path, local_ray: None, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["sweep", "--world", "world10", "--model", "mepfrnn", "--grid", "lr=1e-4,3e-3"]
    args += ["--set", "epochs=2", "--set", "train_size=16", "--set", "val_size=8"]
    args += ["--set", "batch_size=8", "--set", 'sim={"steps": 8}']
    args += ["--out", str(tmp_path / "best"), "--storage", str(tmp_path / "tune")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert out.count("best val MSE_c") == 2 and "best: {'lr':" in out
    model, manifest = load_checkpoint(tmp_path / "best")
    best_lr = float(out.split("best: {'lr': ")[1].split("}")[0])
    assert manifest.train_config["lr"] == best_lr
    assert (tmp_path / "best" / "metrics.jsonl").is_file()


def test_sweep_options_are_checked_before_anything_runs(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["sweep", "--world", "world10", "--model", "mepfrnn", "--grid", "learning=1,2"]
    assert main([*args, "--out", "x"]) == 2
    assert "'learning' is not a training option" in capsys.readouterr().err
    args = ["sweep", "--world", "world10", "--model", "mepfrnn", "--grid", "lr=-1,2"]
    assert main([*args, "--out", "x"]) == 2
    assert "sweep options" in capsys.readouterr().err


def test_evaluate_all_on_ray_writes_every_world(tmp_path: Path, local_ray: None) -> None:
    """Two worlds evaluated as Ray tasks end in the same results files and document as a
    local run writes."""
    from mepfrnn.results import ResultsConfig, load_results
    from mepfrnn.results_doc import generate

    config = ResultsConfig(
        test_size=6,
        sweep_test_size=3,
        timing_trajectories=1,
        checkpoints=tmp_path / "no-checkpoints",
        data_dir=tmp_path / "data",
        classical=("pf:50",),
        sweep=("pf:50",),
    )
    docs = tmp_path / "docs"
    generate(["world10", "labyrinth"], config, docs, plot=False, ray_address="")
    for world in ("world10", "labyrinth"):
        saved = load_results(docs / "results" / f"{world}.json")
        assert saved.world == world and saved.test_size == 6
    text = (docs / "results.md").read_text()
    assert "### Table 1: world10" in text and "### Table 1: labyrinth" in text
