"""The paired MSE_c difference of two filters (mepfrnn.evaluate.paired_difference) and
scripts/paired_mse.py, which reads issue 11's "mePFRNN-W at least as good" goal with it."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch

from mepfrnn.data import load_split_prefix
from mepfrnn.errors import MepfrnnError
from mepfrnn.evaluate import evaluate_filter, paired_difference
from mepfrnn.results import ResultsConfig
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "paired_mse.py"


def _script():
    spec = importlib.util.spec_from_file_location("paired_mse", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_difference_its_paired_error_and_the_share() -> None:
    first = torch.tensor([1.0, 2.0, 3.0, 10.0])
    second = torch.tensor([2.0, 2.5, 3.0, 12.0])
    result = paired_difference("a", first, "b", second)
    differences = [-1.0, -0.5, 0.0, -2.0]
    mean = sum(differences) / 4
    std = math.sqrt(sum((d - mean) ** 2 for d in differences) / 3)
    assert result.mean_difference == pytest.approx(mean)
    assert result.standard_error == pytest.approx(std / 2)
    assert result.first_mse_c == pytest.approx(4.0) and result.second_mse_c == pytest.approx(4.875)
    assert result.first_better_share == pytest.approx(0.75)  # the tie does not count
    # Pairing removes the shared spread: the unpaired error would be far larger.
    unpaired = math.sqrt(float(first.var() + second.var()) / 4)
    assert result.standard_error < unpaired / 5
    assert "difference -0.875" in result.summary()


def test_unpaired_or_too_few_trajectories_are_refused() -> None:
    with pytest.raises(MepfrnnError, match="same trajectories"):
        paired_difference("a", torch.ones(3), "b", torch.ones(4))
    with pytest.raises(MepfrnnError, match="at least 2"):
        paired_difference("a", torch.ones(1), "b", torch.ones(1))


def test_the_script_reproduces_the_evaluators_means(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Its means are those evaluate_filter gives with the evaluator's settings on the first 40
    of Table 1's 10 000 trajectories."""
    torch.set_num_threads(1)
    script = _script()
    result = script.compare("world10", "pf:50", "pf:500", 40, tmp_path)
    world, sim, defaults = get_world("world10"), SimConfig(), ResultsConfig()
    trajectories = load_split_prefix(world, "test", 40, sim, tmp_path)
    for spec, mean in (("pf:50", result.first_mse_c), ("pf:500", result.second_mse_c)):
        row = evaluate_filter(
            build_filter(spec, world, sim),
            trajectories,
            batch_size=defaults.batch_size,
            seed=defaults.seed,
            timing_trajectories=0,
        ).row
        assert mean == pytest.approx(row.mse_c_mean, rel=1e-6)
    assert result.mean_difference == pytest.approx(result.first_mse_c - result.second_mse_c)

    assert script.main(["--world", "world10", "pf:50", "pf:500", "--test-size", "40",
                        "--data-dir", str(tmp_path)]) == 0  # fmt: skip
    assert "pf:50" in capsys.readouterr().out
    assert script.main(["--world", "world10", "pf:50", "nonsense:3", "--data-dir",
                        str(tmp_path)]) == 2  # fmt: skip
    error = capsys.readouterr().err
    assert error.startswith("error: ") and len(error.strip().splitlines()) == 1
