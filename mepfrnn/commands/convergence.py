"""``mepfrnn convergence``: plot validation MSE_c against training CPU-minutes for the runs of
each world (``<root>/<world>/<model>/metrics.jsonl``), PNG and CSV per world."""

from __future__ import annotations

import argparse
from pathlib import Path

from mepfrnn.convergence import write_convergence
from mepfrnn.errors import MepfrnnError
from mepfrnn.plots import require_matplotlib

DEFAULT_ROOT = Path("checkpoints") / "equal-budget"
DEFAULT_WORLDS = ["world10", "world18", "world27", "labyrinth"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "convergence", help="plot training curves per world", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="runs: ROOT/WORLD/MODEL")
    parser.add_argument("--out", type=Path, default=Path("docs") / "results", help="output folder")
    parser.add_argument("--world", action="append", help="world name (repeatable; default: all 4)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    require_matplotlib()
    if not args.root.is_dir():
        raise MepfrnnError(f"runs folder not found: {args.root}")
    written = []
    for world in args.world or DEFAULT_WORLDS:
        paths = write_convergence(args.root, world, args.out)
        written += paths
        print(f"{world}: " + (", ".join(map(str, paths)) if paths else "no runs logged"))
    return 0 if written else 2
