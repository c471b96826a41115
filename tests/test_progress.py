"""Progress bars (tqdm) are drawn by the commands from the library's callbacks."""

from __future__ import annotations

import pytest

from mepfrnn.progress import Bars, Progress


def test_bars_open_one_bar_per_restart_with_rate(capsys: pytest.CaptureFixture[str]) -> None:
    bars = Bars(lambda n: f"epoch {n}", force=True)
    for _ in range(2):
        for done in range(1, 4):
            bars(done, 3, "loss 1.5")
    bars.close()
    err = capsys.readouterr().err
    assert "epoch 1" in err and "epoch 2" in err and "epoch 3" not in err
    assert "3/3" in err and "loss 1.5" in err and "batch/s" in err or "s/batch" in err


def test_progress_is_quiet_when_piped_and_takes_totals(capsys: pytest.CaptureFixture[str]) -> None:
    with Progress(1, "quiet") as bar:  # stderr is not a terminal under pytest
        bar(5, 10)
    assert capsys.readouterr().err == ""
    with Progress(1, "forced", force=True) as bar:
        bar(5, 10)
    assert "5/10" in capsys.readouterr().err
