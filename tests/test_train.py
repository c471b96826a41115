"""Training: metrics log, best checkpoint, resume, budgets, signals, kills, the CLI and recipes.

Uses the tiny models of tests/conftest.py on a 6x6 world with 12-step trajectories: every run takes
milliseconds. The real models, when registered, get one quick run each on world10.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import conftest as tiny
import pytest
import torch

import mepfrnn.models as models
from mepfrnn.checkpoint import MANIFEST_NAME, load_checkpoint, read_manifest
from mepfrnn.cli import main
from mepfrnn.commands.train import load_recipe, recipe_jobs
from mepfrnn.devices import machine_name
from mepfrnn.errors import MepfrnnError
from mepfrnn.ssm import SimConfig
from mepfrnn.train import LAST_NAME, METRICS_NAME, TrainConfig, has_run, read_run, train
from mepfrnn.world import get_world

ROOT = Path(__file__).resolve().parent.parent
TINY_PATH = Path(__file__).with_name("conftest.py")  # loaded by the training subprocesses
METRIC_FIELDS = {"epoch", "train_loss", "val_mse_c", "val_fse", "seconds", "best"}
# The subprocess: register the tiny models, then exactly what `python -m mepfrnn` runs.
WRAPPER = (
    "import sys, importlib.util as u; s = u.spec_from_file_location('_tiny', sys.argv[1]); "
    "m = u.module_from_spec(s); s.loader.exec_module(m); m.register_tiny(); "
    "from mepfrnn.cli import main; sys.exit(main(sys.argv[2:]))"
)


def config(tmp_path: Path, **overrides) -> TrainConfig:
    values = dict(
        epochs=2,
        train_size=24,
        val_size=8,
        batch_size=8,
        lr=3e-3,
        data_dir=str(tmp_path / "data"),
        sim=SimConfig(steps=12),
    )
    values.update(overrides)
    return TrainConfig(**values)


def metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / METRICS_NAME).read_text().splitlines()]


def world_file(tmp_path: Path) -> Path:
    path = tmp_path / "tiny6.json"
    tiny.tiny_world().save(path)
    return path


# --- the library ----------------------------------------------------------------------------


def test_tiny_run_writes_metrics_and_a_loadable_checkpoint(tmp_path: Path, tiny_kinds) -> None:
    world, out = tiny.tiny_world(), tmp_path / "run"
    seen = []
    result = train(world, "tiny", config(tmp_path), out, on_epoch=seen.append)
    lines = metrics(out)
    assert [line["epoch"] for line in lines] == [1, 2] and len(seen) == 2
    for line in lines:
        assert METRIC_FIELDS <= set(line)
        assert line["train_loss"] > 0 and line["val_mse_c"] > 0 and line["val_fse"] > 0
    assert lines[0]["best"] and lines[1]["seconds"] >= lines[0]["seconds"] > 0
    model, manifest = load_checkpoint(out, world, kind="tiny")
    best = min(lines, key=lambda line: line["val_mse_c"])
    assert manifest.best.epoch == best["epoch"] == result.best.epoch
    assert manifest.best.val_mse_c == pytest.approx(best["val_mse_c"])
    assert manifest.epochs == best["epoch"] and result.epochs == 2
    assert (manifest.data.train, manifest.data.val) == (24, 8)
    assert manifest.sim.steps == 12 and manifest.train_config["batch_size"] == 8
    assert manifest.world_fingerprint == world.fingerprint() and manifest.git_commit
    assert manifest.normalization.mean == pytest.approx(model.input_mean.tolist())
    assert model.input_std.min() > 0 and not torch.equal(model.input_std, torch.ones(8))
    assert (out / LAST_NAME).is_file() and read_run(out).epoch == 2


def test_loss_falls_on_a_tiny_set(tmp_path: Path, tiny_kinds) -> None:
    out = tmp_path / "run"
    cfg = config(tmp_path, epochs=40, train_size=8, val_size=4, batch_size=8, lr=1e-2)
    train(tiny.tiny_world(), "tiny", cfg, out)
    losses = [line["train_loss"] for line in metrics(out)]
    assert min(losses[-5:]) < 0.5 * losses[0]


def test_resume_continues_epochs_and_optimizer_state(tmp_path: Path, tiny_kinds) -> None:
    world, out = tiny.tiny_world(), tmp_path / "run"
    train(world, "tiny", config(tmp_path, epochs=2), out)
    first = torch.load(out / LAST_NAME, weights_only=True)
    result = train(world, "tiny", config(tmp_path, epochs=4), out, resume=True)
    assert result.epochs == 4
    assert [line["epoch"] for line in metrics(out)] == [1, 2, 3, 4]
    state = torch.load(out / LAST_NAME, weights_only=True)
    steps = [s["step"] for s in state["optimizer"]["state"].values()]
    first_steps = [s["step"] for s in first["optimizer"]["state"].values()]
    assert all(float(a) == 2 * float(b) for a, b in zip(steps, first_steps, strict=True))
    assert state["seconds"] > first["seconds"]
    # Changing the data of a run, its kind or its world is refused.
    with pytest.raises(MepfrnnError, match="train_size differs"):
        train(world, "tiny", config(tmp_path, epochs=5, train_size=16), out, resume=True)
    with pytest.raises(MepfrnnError, match="it trains 'tiny', not 'tinymap'"):
        train(world, "tinymap", config(tmp_path, epochs=5), out, resume=True)
    with pytest.raises(MepfrnnError, match="trained on world 'tiny6'"):
        train(tiny.tiny_world("other", 1.0), "tiny", config(tmp_path, epochs=5), out, resume=True)
    with pytest.raises(MepfrnnError, match="nothing to resume"):
        train(world, "tiny", config(tmp_path), tmp_path / "empty", resume=True)


def test_an_existing_run_is_never_overwritten_by_accident(tmp_path: Path, tiny_kinds) -> None:
    world, out = tiny.tiny_world(), tmp_path / "run"
    train(world, "tiny", config(tmp_path, epochs=1), out)
    before = (out / MANIFEST_NAME).read_text()
    with pytest.raises(MepfrnnError, match="already holds a training run"):
        train(world, "tiny", config(tmp_path, epochs=1), out)
    assert (out / MANIFEST_NAME).read_text() == before
    train(world, "tinymap", config(tmp_path, epochs=1), out, overwrite=True)
    assert read_manifest(out).kind == "tinymap" and len(metrics(out)) == 1


def test_a_run_that_reaches_its_epochs_within_its_budget_says_epochs(
    tmp_path: Path, tiny_kinds
) -> None:
    cfg = config(tmp_path, epochs=2, minutes=60.0, budget_minutes=60.0)
    result = train(tiny.tiny_world(), "tiny", cfg, tmp_path / "run")
    assert result.stop_reason == "epochs" and result.epochs == 2


def test_time_budget_cuts_the_epoch_and_finishes_it(tmp_path: Path, tiny_kinds) -> None:
    out = tmp_path / "run"
    cfg = config(tmp_path, epochs=100, minutes=1e-9)
    result = train(tiny.tiny_world(), "tiny", cfg, out)
    assert result.stop_reason == "budget" and result.epochs == 1
    (line,) = metrics(out)
    assert line["partial"] is True and line["best"] is True
    assert read_run(out).stop_reason == "budget"
    load_checkpoint(out)


def test_stop_event_ends_the_run_without_a_half_epoch(tmp_path: Path, tiny_kinds) -> None:
    world, out = tiny.tiny_world(), tmp_path / "run"
    stop = threading.Event()

    def stop_after_first(line) -> None:
        stop.set()

    result = train(
        world,
        "tiny",
        config(tmp_path, epochs=50),
        out,
        on_epoch=stop_after_first,
        stop=stop,
    )
    assert result.stop_reason == "signal" and result.epochs == 1
    assert len(metrics(out)) == 1 and read_run(out).epoch == 1
    assert read_run(out).stop_reason is None  # not complete: a resume goes on
    load_checkpoint(out)


def test_half_precision_option(tmp_path: Path, tiny_kinds) -> None:
    out = tmp_path / "run"
    train(tiny.tiny_world(), "tiny", config(tmp_path, epochs=1, dtype="float16"), out)
    model, manifest = load_checkpoint(out)
    assert manifest.dtype == "float16"
    assert all(p.dtype == torch.float32 for p in model.parameters())


# --- the command ----------------------------------------------------------------------------


def cli_args(tmp_path: Path, out: Path, *extra: str) -> list[str]:
    return [
        "train",
        "--world",
        str(world_file(tmp_path)),
        "--model",
        "tiny",
        "--out",
        str(out),
        "--train-size",
        "24",
        "--val-size",
        "8",
        "--batch-size",
        "8",
        "--steps",
        "12",
        "--data-dir",
        str(tmp_path / "data"),
        "--quiet",
        *extra,
    ]


def test_cli_trains_refuses_existing_dir_and_resumes(tmp_path: Path, tiny_kinds, capsys) -> None:
    out = tmp_path / "run"
    assert main(cli_args(tmp_path, out, "--epochs", "1", "--grad-clip", "none")) == 0
    assert read_run(out).train_config["grad_clip"] is None
    assert "done (epochs): 1 epoch, best val MSE_c" in capsys.readouterr().out
    assert main(cli_args(tmp_path, out, "--epochs", "1")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "already holds a training run" in err
    assert main(cli_args(tmp_path, out, "--epochs", "3", "--resume")) == 0
    assert [line["epoch"] for line in metrics(out)] == [1, 2, 3]
    assert "done (epochs): 3 epochs, best val MSE_c" in capsys.readouterr().out
    # --resume needs only --out; the saved config is kept, with new flags on top.
    assert main(["train", "--out", str(out), "--resume", "--epochs", "4", "--quiet"]) == 0
    assert read_run(out).epoch == 4 and read_run(out).train_config["grad_clip"] is None
    assert main(cli_args(tmp_path, out, "--epochs", "1", "--force")) == 0
    assert len(metrics(out)) == 1


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--epochs", "many"], "field 'epochs'"),
        (["--lr", "-1"], "field 'lr'"),
        (["--model-args", "{bad"], "--model-args is not valid JSON"),
        (["--model-args", '{"hidden": "wide"}'], "tiny model config: field 'hidden'"),
        (["--device", "cuda:7"], "not available"),
        (["--resume", "--force"], "contradict"),
    ],
)
def test_cli_bad_options_give_one_line(tmp_path: Path, tiny_kinds, capsys, extra, expected) -> None:
    if extra[:1] == ["--device"] and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    assert main(cli_args(tmp_path, tmp_path / "run", *extra)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expected in err
    assert not has_run(tmp_path / "run")  # a failed start leaves nothing that blocks a retry


def test_cli_unexpected_failure_is_one_line_exit_1(tmp_path: Path, tiny_kinds, capsys) -> None:
    class Broken(tiny.TinyModel):
        kind = "broken"

        def step(self, state, motion, measurement):
            raise RuntimeError("boom\nsecond line")

    models.MODEL_CLASSES["broken"] = Broken
    args = cli_args(tmp_path, tmp_path / "run")
    args[args.index("tiny")] = "broken"
    assert main(args) == 1
    err = capsys.readouterr().err.strip()
    assert err == "mepfrnn: error: training failed: RuntimeError: boom second line"


def write_recipe(path: Path, world: Path, data: Path, runs: list[dict]) -> Path:
    recipe = {
        "description": "test",
        "defaults": {
            "train_size": 24,
            "val_size": 8,
            "batch_size": 8,
            "epochs": 2,
            "data_dir": str(data),
            "sim": {"steps": 12},
        },
        "runs": [{"world": str(world), **run} for run in runs],
    }
    path.write_text(json.dumps(recipe))
    return path


def test_recipe_trains_every_run_and_resume_skips_complete(tmp_path: Path, tiny_kinds, capsys):
    world = world_file(tmp_path)
    recipe = write_recipe(
        tmp_path / "r.json",
        world,
        tmp_path / "data",
        [{"model": "tiny"}, {"model": "tinymap", "epochs": 1, "dtype": "float16"}],
    )
    root = tmp_path / "ck"
    assert main(["train", "--recipe", str(recipe), "--out", str(root), "--quiet"]) == 0
    assert read_manifest(root / "tiny6" / "tiny").epochs >= 1
    assert len(metrics(root / "tiny6" / "tiny")) == 2
    assert read_manifest(root / "tiny6" / "tinymap").dtype == "float16"
    assert len(metrics(root / "tiny6" / "tinymap")) == 1
    capsys.readouterr()
    assert main(["train", "--recipe", str(recipe), "--out", str(root)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "--recipe", str(recipe), "--out", str(root), "--resume"]) == 0
    assert capsys.readouterr().out.count("already complete, skipped") == 2
    # Command-line flags override the recipe.
    assert (
        main(
            [
                "train",
                "--recipe",
                str(recipe),
                "--out",
                str(root),
                "--resume",
                "--epochs",
                "3",
                "--quiet",
            ]
        )
        == 0
    )
    assert len(metrics(root / "tiny6" / "tinymap")) == 3


def test_recipe_is_validated_before_anything_trains(tmp_path: Path, tiny_kinds, capsys) -> None:
    world = world_file(tmp_path)
    recipe = write_recipe(
        tmp_path / "r.json",
        world,
        tmp_path / "data",
        [{"model": "tiny"}, {"model": "tiny", "batch_size": 0, "out": "x"}],
    )
    root = tmp_path / "ck"
    assert main(["train", "--recipe", str(recipe), "--out", str(root)]) == 2
    assert "run 2" in capsys.readouterr().err and not root.exists()
    (tmp_path / "bad.json").write_text('{"runs": []}')
    assert main(["train", "--recipe", str(tmp_path / "bad.json")]) == 2
    assert "field 'runs'" in capsys.readouterr().err


def test_shipped_recipe_names_exactly_the_shipped_checkpoints() -> None:
    recipe = load_recipe(ROOT / "recipes" / "equal-budget.json")
    pairs = {(run.world, run.model) for run in recipe.runs}
    worlds = {"world10", "world18", "world27", "labyrinth"}
    kinds = {"mepfrnn", "mepfrnn-w", "mepfrnn-s", "pfrnn", "heavygru", "ensemblegru"}
    assert pairs == {(w, k) for w in worlds for k in kinds}
    shipped = ROOT / "checkpoints" / "equal-budget"
    outs = {ROOT / str(run.out) for run in recipe.runs}
    assert outs == {shipped / w / k for w, k in pairs}
    assert {p.parent for p in shipped.glob("*/*/manifest.json")} == outs
    budgets: dict[str, set[float]] = {}
    for run in recipe.runs:  # equal budgets: one per world
        budgets.setdefault(run.world, set()).add((run.model_extra or {})["budget_minutes"])
    assert all(len(b) == 1 for b in budgets.values()), budgets


@pytest.mark.parametrize("path", sorted((ROOT / "recipes").glob("*.json")), ids=lambda p: p.name)
def test_every_shipped_recipe_builds_valid_configs(path: Path) -> None:
    """A typo in any recipe (a field, a world, a model size, two runs sharing an out folder)
    fails here, not hours into a run: the trainer's own validation of a recipe, plus the model
    configs it leaves to model construction."""
    args = argparse.Namespace(
        recipe=path, recipe_world=None, out=None, resume=True, force=False, world=None, kind=None
    )
    jobs = recipe_jobs(args, {})
    assert jobs
    for job in jobs:
        if job.kind in models.MODEL_CLASSES:
            models.MODEL_CLASSES[job.kind].Config(**job.config.model_args)


# --- kills and signals (real subprocesses) --------------------------------------------------


SMALL_MEPFRNN = {
    "num_particles": 4,
    "hidden": 8,
    "motion_embedding": 4,
    "measurement_embedding": 4,
    "fused_embedding": 4,
}


def start_training(tmp_path: Path, out: Path) -> tuple[subprocess.Popen, str]:
    """``python -m mepfrnn train`` on a small mePFRNN (the tiny model until it exists)."""
    args = cli_args(tmp_path, out, "--epochs", "100000", "--train-size", "64")
    if "mepfrnn" in models.MODEL_CLASSES:
        kind = "mepfrnn"
        args[args.index("tiny")] = kind
        command = [
            sys.executable,
            "-m",
            "mepfrnn",
            *args,
            "--model-args",
            json.dumps(SMALL_MEPFRNN),
        ]
    else:
        kind = "tiny"
        command = [sys.executable, "-c", WRAPPER, str(TINY_PATH), *args]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    return process, kind


def wait_for_checkpoint(process: subprocess.Popen, out: Path, epochs: int = 1) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if (out / MANIFEST_NAME).is_file() and (out / METRICS_NAME).is_file():
            if len((out / METRICS_NAME).read_text().splitlines()) >= epochs:
                return
        if process.poll() is not None:
            pytest.fail(f"training exited early: {process.communicate()[1]}")
        time.sleep(0.02)
    process.kill()
    pytest.fail("no checkpoint within 60 s")


def test_sigkill_mid_run_leaves_the_last_checkpoint_loadable(tmp_path: Path, tiny_kinds) -> None:
    out = tmp_path / "run"
    process, kind = start_training(tmp_path, out)
    try:
        wait_for_checkpoint(process, out, epochs=2)
        time.sleep(0.03)  # inside a later epoch (or one of its writes)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(30)
    assert process.returncode == -signal.SIGKILL
    model, manifest = load_checkpoint(out, kind=kind)
    assert manifest.epochs >= 1 and all(torch.isfinite(p).all() for p in model.parameters())
    epochs_done = read_run(out).epoch
    assert epochs_done >= 2
    # The killed run resumes where last.pt left it.
    cfg = TrainConfig.model_validate({**read_run(out).train_config, "epochs": epochs_done + 1})
    result = train(tiny.tiny_world(), kind, cfg, out, resume=True)
    assert result.epochs == epochs_done + 1
    assert [line["epoch"] for line in metrics(out)] == list(range(1, epochs_done + 2))


def test_sigterm_finishes_cleanly_with_exit_0(tmp_path: Path, tiny_kinds) -> None:
    out = tmp_path / "run"
    process, kind = start_training(tmp_path, out)
    try:
        wait_for_checkpoint(process, out)
    finally:
        process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stderr
    assert "stopped after epoch" in stdout and "Traceback" not in stderr
    info = read_run(out)
    assert info.stop_reason is None and len(metrics(out)) == info.epoch
    load_checkpoint(out, kind=kind)
    assert not list(out.glob("*.tmp"))


# --- the real models, once they exist -------------------------------------------------------


REAL_KINDS = sorted(set(models.MODEL_CLASSES) - set(tiny.TINY_CLASSES))


@pytest.mark.parametrize("kind", REAL_KINDS)
def test_real_model_trains_one_epoch(tmp_path: Path, kind: str) -> None:
    world, out = get_world("world10"), tmp_path / kind
    cfg = config(tmp_path, epochs=1, train_size=8, val_size=4, batch_size=8)
    train(world, kind, cfg, out)
    (line,) = metrics(out)
    assert line["best"] and line["val_mse_c"] > 0
    model, manifest = load_checkpoint(out, world, kind=kind)
    assert manifest.num_parameters == sum(p.numel() for p in model.parameters() if p.requires_grad)


# --- the fast recipe's pieces ---------------------------------------------------------------


def test_cosine_schedule_warms_up_and_decays_over_the_cpu_budget(tmp_path: Path) -> None:
    from mepfrnn.train import learning_rate

    cfg = config(tmp_path, lr=1e-2, lr_schedule="cosine", warmup_steps=4, budget_minutes=1)
    assert learning_rate(cfg, 0, 0.0) == pytest.approx(2.5e-3)  # warm-up: 1/4 of lr
    assert learning_rate(cfg, 10, 0.0) == pytest.approx(1e-2)
    assert learning_rate(cfg, 10, 30.0) == pytest.approx(1e-2 * (0.05 + 0.95 * 0.5))
    assert learning_rate(cfg, 10, 60.0) == pytest.approx(5e-4)  # the floor, lr / 20
    assert learning_rate(cfg, 10, 600.0) == pytest.approx(5e-4)  # past the horizon
    flat = config(tmp_path, lr=1e-2)
    assert learning_rate(flat, 0, 1e6) == 1e-2


def test_curriculum_grows_the_sequence_over_half_the_schedule(tmp_path: Path) -> None:
    from mepfrnn.train import sequence_steps

    cfg = config(tmp_path, curriculum_steps=20, budget_minutes=10)
    assert sequence_steps(cfg, 100, 0.0) == 20
    assert sequence_steps(cfg, 100, 150.0) == 60  # a quarter through: half grown
    assert sequence_steps(cfg, 100, 300.0) == 100
    assert sequence_steps(config(tmp_path), 100, 0.0) == 100


def test_cpu_budget_spans_resumes_and_is_recorded(tmp_path: Path, tiny_kinds) -> None:
    out = tmp_path / "run"
    cfg = config(tmp_path, epochs=10_000, budget_minutes=0.02, precision="bfloat16")
    first = train(tiny.tiny_world(), "tiny", cfg, out)
    assert first.stop_reason == "budget" and first.epochs >= 1
    info = read_run(out)
    assert info.cpu_seconds is not None and info.cpu_seconds >= 0.02 * 60
    lines = metrics(out)
    assert all(line["cpu_seconds"] is not None for line in lines)
    # each epoch says where it ran and what its matmuls really ran in (bfloat16_pays)
    assert all(line["machine"] == machine_name() for line in lines)
    assert {line["matmul_precision"] for line in lines} <= {"float32", "bfloat16"}
    assert lines[0]["warmup_seconds"] is not None or len(lines) == 1
    # Resuming a spent budget trains nothing more and says so.
    again = train(tiny.tiny_world(), "tiny", cfg, out, resume=True)
    assert again.stop_reason == "budget" and again.epochs == first.epochs
    model, manifest = load_checkpoint(out)
    assert manifest.train_config["precision"] == "bfloat16"
    assert model.precision == "bfloat16"  # inference runs as it was trained


def test_fast_flag_sets_the_fast_recipe_and_explicit_flags_win(tmp_path: Path) -> None:
    from mepfrnn.cli import build_parser
    from mepfrnn.commands.train import cli_overrides
    from mepfrnn.train import FAST_RECIPE

    args = build_parser().parse_args(["train", "--fast", "--lr", "0.01"])
    overrides = cli_overrides(args)
    assert overrides["precision"] == FAST_RECIPE["precision"] == "bfloat16"
    assert overrides["lr"] == "0.01"


def test_recipe_world_filter_and_cpu_budget_completion(tmp_path: Path, tiny_kinds, capsys) -> None:
    world = world_file(tmp_path)
    runs = [{"model": "tiny", "budget_minutes": 0.005, "epochs": 10_000}]
    recipe = write_recipe(tmp_path / "r.json", world, tmp_path / "data", runs)
    root = tmp_path / "ck"
    base = ["train", "--recipe", str(recipe), "--out", str(root), "--quiet"]
    assert main([*base, "--recipe-world", "elsewhere"]) == 2
    assert "no runs on elsewhere" in capsys.readouterr().err
    assert main(["train", "--recipe-world", "tiny6", "--world", str(world)]) == 2
    assert main([*base, "--recipe-world", world.stem]) == 0
    info = read_run(root / "tiny6" / "tiny")
    assert info.stop_reason == "budget" and info.cpu_seconds >= 0.005 * 60
    capsys.readouterr()
    assert main([*base, "--resume", "--minutes", "5"]) == 0  # another pass: nothing left
    assert "already complete, skipped" in capsys.readouterr().out

    # A finished run shipped without last.pt (its log says the budget is spent) is complete
    # too: --resume skips it and never trains it again over its weights.
    run = root / "tiny6" / "tiny"
    (run / "last.pt").unlink()
    before = {path.name: path.read_bytes() for path in run.iterdir()}
    assert main([*base, "--resume", "--minutes", "5"]) == 0
    assert "already complete, skipped" in capsys.readouterr().out
    assert {path.name: path.read_bytes() for path in run.iterdir()} == before


def test_a_second_writer_of_a_run_folder_is_refused(tmp_path: Path, tiny_kinds) -> None:
    from filelock import FileLock

    from mepfrnn.train import LOCK_NAME

    out = tmp_path / "run"
    out.mkdir()
    with FileLock(out / LOCK_NAME):  # another `train` holds the folder
        with pytest.raises(MepfrnnError, match="being written by another training run"):
            train(tiny.tiny_world(), "tiny", config(tmp_path), out)
    assert not has_run(out)  # the refused run wrote nothing
    result = train(tiny.tiny_world(), "tiny", config(tmp_path), out)
    assert result.epochs == 2  # once free, the folder trains


def test_a_refused_run_leaves_no_folder_behind(tmp_path: Path, tiny_kinds) -> None:
    out = tmp_path / "fresh"
    with pytest.raises(MepfrnnError):
        train(tiny.tiny_world(), "tiny", config(tmp_path, model_args={"nope": 1}), out)
    assert not out.exists()


def test_a_kill_between_first_checkpoint_and_last_pt_is_resumable(
    tmp_path: Path, tiny_kinds, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run killed after writing its first best checkpoint but before that epoch's last.pt
    resumes from the epoch-0 state; the checkpoint on disk is kept (never overwritten by a
    worse rerun) and plain `train` points at --resume instead of losing it."""
    import mepfrnn.train as train_module

    world, out = tiny.tiny_world(), tmp_path / "run"
    real_save_last = train_module._save_last
    calls: list[int] = []

    def dying_save_last(*args, **kwargs) -> None:
        calls.append(args[4])  # the epoch
        if args[4] == 1:
            raise KeyboardInterrupt  # the kill, right after epoch 1's checkpoint
        real_save_last(*args, **kwargs)

    monkeypatch.setattr(train_module, "_save_last", dying_save_last)
    with pytest.raises(KeyboardInterrupt):
        train(world, "tiny", config(tmp_path, epochs=2), out)
    monkeypatch.setattr(train_module, "_save_last", real_save_last)
    assert calls == [0, 1]
    best_before = read_manifest(out).best
    weights_before = (out / "weights.pt").read_bytes()
    with pytest.raises(MepfrnnError, match="already holds a training run"):
        train(world, "tiny", config(tmp_path, epochs=2), out)
    result = train(world, "tiny", config(tmp_path, epochs=2), out, resume=True)
    assert result.epochs == 2
    assert [line["epoch"] for line in metrics(out)] == [1, 2]
    after = read_manifest(out).best
    assert after.val_mse_c <= best_before.val_mse_c
    if after.val_mse_c == best_before.val_mse_c:
        assert (out / "weights.pt").read_bytes() == weights_before


def test_a_model_too_big_for_memory_is_refused_before_allocating(
    tmp_path: Path, tiny_kinds, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """The parameter count is taken on the meta device (no allocation) and checked against
    the free memory: exit 2, one line naming the model's size, no run folder left behind."""
    import mepfrnn.memory as memory

    monkeypatch.setattr(memory, "available_bytes", lambda: 1000)
    out = tmp_path / "run"
    code = main(cli_args(tmp_path, out))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "-parameter tiny needs about" in err[0] and "smaller world or model" in err[0]
    assert not out.exists()


@pytest.mark.parametrize("native", [True, False])
def test_cli_says_when_bfloat16_is_emulated(
    tmp_path: Path, tiny_kinds, capsys, monkeypatch: pytest.MonkeyPatch, native: bool
) -> None:
    """Asked for bfloat16 on a CPU that emulates it, training says its matmuls run float32
    (and its log records that); on a CPU that has it, it says nothing."""
    import mepfrnn.commands.train as command

    monkeypatch.setattr(command, "bfloat16_pays", lambda device_type: native)
    out = tmp_path / "run"
    assert main(cli_args(tmp_path, out, "--epochs", "1", "--precision", "bfloat16")) == 0
    said = "this CPU emulates it" in capsys.readouterr().out
    assert said is not native


def test_two_queues_on_one_recipe_skip_the_run_the_other_trains(
    tmp_path: Path, tiny_kinds, capsys
) -> None:
    """A run folder locked by another training process is skipped by a recipe (one queue per
    core shares the recipe's runs), while a single run into it is still refused."""
    from filelock import FileLock

    from mepfrnn.train import LOCK_NAME

    world = world_file(tmp_path)
    runs = [{"model": "tiny"}, {"model": "tinymap", "epochs": 1}]
    recipe = write_recipe(tmp_path / "r.json", world, tmp_path / "data", runs)
    root = tmp_path / "ck"
    busy = root / "tiny6" / "tiny"
    busy.mkdir(parents=True)
    with FileLock(busy / LOCK_NAME):
        assert main(["train", "--recipe", str(recipe), "--out", str(root), "--quiet"]) == 0
        assert f"{busy}: being trained by another process, skipped" in capsys.readouterr().out
        assert not has_run(busy) and has_run(root / "tiny6" / "tinymap")
        assert main(cli_args(tmp_path, busy, "--epochs", "1")) == 2
        assert "being written by another training run" in capsys.readouterr().err


def test_a_queue_resumes_a_run_another_queue_began_after_it_read_the_recipe(
    tmp_path: Path, tiny_kinds, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two queues on one recipe: a run that the other queue began (and stopped) after this one
    read the recipe is resumed when this queue reaches it, not trained again over that work
    (seen 2026-12-25: a queue started at 06:03 overwrote, at 07:49, a run begun at 06:21)."""
    import mepfrnn.commands.train as command

    world = world_file(tmp_path)
    root = tmp_path / "ck"
    runs = [{"model": "tiny", "epochs": 1}, {"model": "tinymap", "epochs": 2}]
    recipe = write_recipe(tmp_path / "r.json", world, tmp_path / "data", runs)
    other = write_recipe(
        tmp_path / "other.json", world, tmp_path / "data", [{"model": "tinymap", "epochs": 1}]
    )
    begun = root / "tiny6" / "tinymap"
    first_epoch: list[dict] = []
    real_run_job = command.run_job

    def run_job(job, *args, **kwargs):
        if job.kind == "tiny":  # meanwhile the other queue trains run 2 for one epoch, stops
            assert main(["train", "--recipe", str(other), "--out", str(root), "--quiet"]) == 0
            first_epoch.extend(metrics(begun))
        return real_run_job(job, *args, **kwargs)

    monkeypatch.setattr(command, "run_job", run_job)
    assert main(["train", "--recipe", str(recipe), "--out", str(root), "--resume", "--quiet"]) == 0
    assert f"resuming tinymap on tiny6 into {begun}" in capsys.readouterr().out
    lines = metrics(begun)
    assert len(first_epoch) == 1 and [line["epoch"] for line in lines] == [1, 2]
    assert lines[0] == first_epoch[0]  # the other queue's epoch, kept


def test_a_run_cut_by_minutes_short_of_its_cpu_budget_says_paused(
    tmp_path: Path, tiny_kinds, capsys
) -> None:
    """One invocation's wall-clock --minutes ends a pass, not the run: the command says the
    run is paused (and --resume continues it), and done only once the CPU budget is spent."""
    world = world_file(tmp_path)
    runs = [{"model": "tiny", "budget_minutes": 60, "epochs": 10_000}]
    recipe = write_recipe(tmp_path / "r.json", world, tmp_path / "data", runs)
    base = ["train", "--recipe", str(recipe), "--out", str(tmp_path / "ck")]
    assert main([*base, "--minutes", "0.003"]) == 0
    out = capsys.readouterr().out
    assert "paused at the --minutes limit" in out and "done (" not in out
    assert main([*base, "--resume", "--budget-minutes", "0.001", "--minutes", "1"]) == 0
    assert "already complete, skipped" in capsys.readouterr().out
