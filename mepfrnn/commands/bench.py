"""``mepfrnn bench NAME``: run one of the speed benchmarks in ``benchmarks/`` and print its figures.

The benchmarks are scripts beside the package (``benchmarks/bench_<name>.py``) because they are
tools for this repository, not library code; this command finds them from the checkout and runs
them with the same interpreter. Extra arguments go to the script (``mepfrnn bench filters --
--threads 1``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from mepfrnn.errors import MepfrnnError

BENCHMARKS_DIR = Path(__file__).resolve().parents[2] / "benchmarks"
NAMES = ["simulate", "filters", "models", "app"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench", help="run a speed benchmark", description=__doc__.splitlines()[0]
    )
    parser.add_argument("name", choices=NAMES + ["all"], help="which benchmark")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="arguments for the script")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    names = NAMES if args.name == "all" else [args.name]
    extra = [a for a in args.args if a != "--"]
    for name in names:
        script = BENCHMARKS_DIR / f"bench_{name}.py"
        if not script.is_file():
            raise MepfrnnError(
                f"benchmark script not found: {script} (the benchmarks come with a clone of the "
                "repository, not with the installed package)"
            )
        print(f"== {script.name}", flush=True)
        code = subprocess.call([sys.executable, str(script), *extra])
        if code:
            raise MepfrnnError(f"{script.name} failed with exit status {code}")
    return 0
