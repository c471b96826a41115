"""The two diagnostics the training sessions read: scripts/equal_budget_state.py (where the
equal-budget runs stand, from their metrics logs) and scripts/sensor_sigma_probe.py (a trained
mePFRNN-S with its sensor sigma set by hand)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

from mepfrnn.errors import MepfrnnError

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "equal-budget"


def _script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # as an import would: its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _epoch(epoch: int, cpu_seconds: float, val: float, machine: str | None) -> dict:
    row = {"epoch": epoch, "cpu_seconds": cpu_seconds, "val_mse_c": val}
    if machine is not None:
        row["machine"] = machine
    return row


def _write_log(folder: Path, rows: list[dict]) -> None:
    folder.mkdir(parents=True)
    (folder / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))


def test_the_state_table_counts_minutes_per_machine_and_marks_spent_budgets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = _script("equal_budget_state")
    bf16, avx2 = "AMD EPYC, 2 cores, AVX-512 BF16", "AMD EPYC, 2 cores, AVX2"
    # Run a: 30 CPU-minutes on one machine, then 30 on another: done at a 60-minute budget.
    _write_log(
        tmp_path / "runs" / "a",
        [_epoch(1, 600, 9.0, avx2), _epoch(2, 1800, 4.5, avx2), _epoch(3, 3600, 5.0, bf16)],
    )
    # Run b: one machine, 10 of 60 minutes, an unlabelled (Intel AMX) epoch.
    _write_log(tmp_path / "runs" / "b", [_epoch(1, 600, 7.25, None)])
    (tmp_path / "runs" / "c").mkdir(parents=True)  # made, but no epoch logged yet
    recipe = {
        "runs": [
            {"world": "world10", "model": "mepfrnn", "budget_minutes": 60, "out": "runs/a"},
            {"world": "world10", "model": "pfrnn", "budget_minutes": 60, "out": "runs/b"},
            {"world": "world18", "model": "mepfrnn", "budget_minutes": 30, "out": "runs/c"},
        ]
    }
    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "r.json").write_text(json.dumps(recipe))

    runs = recipe["runs"]
    assert state.cell(runs[0], tmp_path) == "done, 60.0 (AVX2 30.0 + BF16 30.0), 4.50, 3 ep"
    assert state.cell(runs[1], tmp_path) == "10.0, 7.25, 1 ep"
    assert state.cell(runs[2], tmp_path) == "not started"

    state.main([str(tmp_path / "recipes" / "r.json")])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| model | world10 (of 60) | world18 (of 30) |"
    assert lines[2].startswith("| mepfrnn | done, 60.0") and lines[2].endswith("| not started |")
    assert lines[3] == "| pfrnn | 10.0, 7.25, 1 ep | not in the recipe |"


def test_machine_kinds_from_old_and_new_labels() -> None:
    kind = _script("equal_budget_state").machine_kind
    assert kind({"machine": "Intel Xeon, 2 cores, AMX"}) == "Intel"
    assert kind({}) == "Intel"  # logged before the field existed: the first machine
    assert kind({"machine": "AMD EPYC"}) == "AVX2"
    assert kind({"machine": "AMD EPYC", "matmul_precision": "bfloat16"}) == "BF16"


def test_the_sigma_probe_pairs_each_sigma_with_the_checkpoints_own(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Probing the checkpoint's own sigma again changes nothing (the same runs and seeds, so a
    zero paired difference); a far narrower sigma makes the weights uneven (lower ESS)."""
    probe = _script("sensor_sigma_probe")
    torch.set_num_threads(1)
    checkpoint = SHIPPED / "world10" / "mepfrnn-s"
    own, again, narrow = probe.probe(checkpoint, [0.001, 0.05], 24, tmp_path)
    assert own.versus_own is None and "(the checkpoint's)" in own.line()
    assert narrow.sigma == pytest.approx(0.05, rel=1e-4)
    assert again.sigma == pytest.approx(0.03, rel=1e-4)  # SENSOR_SIGMA_RANGE's floor
    assert narrow.versus_own is not None
    assert narrow.versus_own.second_mse_c == pytest.approx(own.mse_c)
    assert narrow.ess_share < own.ess_share

    own_again, same = probe.probe(checkpoint, [own.sigma], 24, tmp_path)
    assert own_again.mse_c == pytest.approx(own.mse_c) and own_again.ess_share == own.ess_share
    assert same.versus_own is not None and same.versus_own.mean_difference == pytest.approx(0.0)

    arguments = ["--world", "world10", "--checkpoints", str(SHIPPED), "--data-dir", str(tmp_path)]
    assert probe.main([*arguments, "--sigma", "0.1", "--size", "8"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 2 and printed[1].startswith("sigma 0.100: MSE_c ")
    for wrong, message in (
        (["--sigma", "-1"], "every --sigma must be positive"),
        (["--size", "1"], "--size must be at least 2"),
        (["--world", "world18", "--checkpoints", str(tmp_path)], "mepfrnn-s"),
    ):
        assert probe.main([*arguments, *wrong]) == 2
        error = capsys.readouterr().err
        assert message in error and len(error.strip().splitlines()) == 1


def test_the_sigma_probe_refuses_other_kinds(tmp_path: Path) -> None:
    probe = _script("sensor_sigma_probe")
    with pytest.raises(MepfrnnError, match="is a mepfrnn checkpoint, not mepfrnn-s"):
        next(iter(probe.probe(SHIPPED / "world10" / "mepfrnn", [], 4, tmp_path)))
