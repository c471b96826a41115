"""The scripts in examples/ run as documented (small sizes, from a scratch folder)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CASES = {
    "pf_on_a_world.py": (["--trajectories", "8", "--out", "pf.png"], "MSE_c"),
    "train_and_evaluate.py": (["--minutes", "0.05", "--out", "run"], "pf (200): MSE_c"),
    "viser_scene.py": (["--steps", "3", "--port", "8731"], "3 steps of pf (500)"),
}


def test_every_example_is_covered() -> None:
    assert {path.name for path in EXAMPLES.glob("*.py")} == set(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_example_runs(name: str, tmp_path: Path) -> None:
    args, expected = CASES[name]
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert expected in result.stdout, result.stdout
    if name == "pf_on_a_world.py":
        assert (tmp_path / "pf.png").stat().st_size > 0
    if name == "train_and_evaluate.py":
        assert (tmp_path / "run" / "manifest.json").is_file()
