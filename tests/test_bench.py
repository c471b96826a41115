"""``mepfrnn bench`` runs the benchmark scripts and passes their arguments through."""

from __future__ import annotations

import re
import subprocess
import sys


def test_bench_simulate_prints_its_figure() -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "mepfrnn",
            "bench",
            "simulate",
            "--",
            "--trajectories",
            "50",
            "--steps",
            "10",
            "--repeats",
            "1",
            "--world",
            "world10",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "bench_simulate.py" in result.stdout
    # the script saw the arguments and printed a measured time: "simulate 50 x 10 ... best T s"
    match = re.search(r"simulate 50 x 10 on world10 .*best ([0-9.]+) s", result.stdout)
    assert match is not None, result.stdout
    assert 0 <= float(match.group(1)) < 60


def test_bench_unknown_name_is_a_usage_error() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "mepfrnn", "bench", "nonsense"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
