"""Convergence curves from metrics logs: the one metrics reader, CPU-minute axes, best-within."""

from __future__ import annotations

from pathlib import Path

from mepfrnn.convergence import best_within, curve, curves_csv, world_curves
from mepfrnn.train import EpochMetrics, read_metrics


def line(
    epoch: int, val: float, cpu: float | None, seconds: float, machine: str | None = None
) -> str:
    return EpochMetrics(
        epoch=epoch,
        train_loss=1.0,
        val_mse_c=val,
        val_fse=1.0,
        seconds=seconds,
        best=True,
        best_val_mse_c=val,
        lr=1e-3,
        cpu_seconds=cpu,
        machine=machine,
    ).model_dump_json()


def test_reader_skips_a_torn_last_line_and_curves_use_cpu_minutes(tmp_path: Path) -> None:
    run = tmp_path / "world10" / "mepfrnn"
    run.mkdir(parents=True)
    lines = [line(1, 9.0, 60.0, 90.0), line(2, 4.0, 300.0, 400.0), line(3, 5.0, 600, 800, "B")]
    text = "\n".join(lines)
    (run / "metrics.jsonl").write_text(text + '\n{"epoch": 4, "val_')
    lines = read_metrics(run / "metrics.jsonl")
    assert [m.epoch for m in lines] == [1, 2, 3]
    assert read_metrics(tmp_path / "missing.jsonl") == []
    (found,) = world_curves(tmp_path, "world10")
    assert found.kind == "mepfrnn" and found.cpu_minutes == [1.0, 5.0, 10.0]
    assert best_within(found, 0.5) is None
    assert best_within(found, 5) == 4.0 and best_within(found, 30) == 4.0
    rows = curves_csv([found]).splitlines()
    assert rows[0] == "model,epoch,cpu_minutes,val_mse_c,best_val_mse_c,machine"
    assert rows[2] == "mepfrnn,2,5.000,4,4," and rows[3] == "mepfrnn,3,10.000,5,5,B"


def test_old_logs_without_cpu_time_fall_back_to_wall_seconds() -> None:
    old = [EpochMetrics.model_validate_json(line(1, 3.0, None, 120.0))]
    assert curve("x", "pfrnn", old).cpu_minutes == [2.0]
