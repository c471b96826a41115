"""``mepfrnn worlds``: list the shipped worlds, draw one, or import a reference CSV map.

* ``mepfrnn worlds`` lists every world in ``worlds/`` (size, free area, beacons, description);
* ``mepfrnn worlds show NAME|PATH [--convention mepfrnn|pfrnn]`` prints the ASCII picture;
* ``mepfrnn worlds import CSV --convention ... --name N [-o PATH] [--force]`` writes a world
  file, refusing to replace an existing one unless ``--force`` is given.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from mepfrnn.errors import MepfrnnError
from mepfrnn.paths import work_path
from mepfrnn.world import WORLDS_DIR, World, get_world, import_reference_csv, world_paths

CONVENTIONS = ("mepfrnn", "pfrnn")
LEGEND = "legend: '#' obstacle, '.' free, 'B' beacon in an obstacle cell, 'b' beacon in a free cell"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "worlds", help="list, show or import worlds", description=__doc__.splitlines()[0]
    )
    parser.set_defaults(func=list_worlds)
    actions = parser.add_subparsers(dest="action")

    show = actions.add_parser("show", help="print a world's ASCII picture")
    show.add_argument("world", help="shipped world name, or a path to a .json or reference .csv")
    show.add_argument(
        "--convention",
        choices=CONVENTIONS,
        default="mepfrnn",
        help="beacon convention when WORLD is a reference CSV map (default: mepfrnn)",
    )
    show.set_defaults(func=show_world)

    imp = actions.add_parser("import", help="import a reference CSV map as a world file")
    imp.add_argument("csv", type=Path, help="CSV grid: 0 free, 1 obstacle, 2 beacon cell")
    imp.add_argument(
        "--convention",
        choices=CONVENTIONS,
        required=True,
        help="mepfrnn: a beacon at each beacon cell's centre; pfrnn: four at its corners",
    )
    imp.add_argument("--name", help="world name (default: the CSV file's stem)")
    imp.add_argument(
        "-o", "--output", type=Path, help="world file to write (default: worlds/NAME.json)"
    )
    imp.add_argument("--force", action="store_true", help="replace an existing output file")
    imp.set_defaults(func=import_world)


def describe(world: World) -> str:
    """One summary line: size, free area and beacon count."""
    return (
        f"{world.name}: {world.width}x{world.height}, free area {world.free_area}, "
        f"{len(world.beacons)} beacons"
    )


def list_worlds(args: argparse.Namespace) -> int:
    paths = world_paths()
    if not paths:
        raise MepfrnnError(f"no world files in {WORLDS_DIR}")
    worlds = [get_world(name) for name in paths]
    header = ("name", "size", "free area", "beacons", "description")
    rows = [
        (w.name, f"{w.width}x{w.height}", str(w.free_area), str(len(w.beacons)), w.description)
        for w in worlds
    ]
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header) - 1)]
    for row in [header, *rows]:
        cells = [cell.ljust(width) for cell, width in zip(row[:-1], widths, strict=True)]
        print("  ".join([*cells, row[-1]]).rstrip())
    return 0


def show_world(args: argparse.Namespace) -> int:
    if Path(args.world).suffix.lower() == ".csv":
        world = import_reference_csv(args.world, args.convention)
    else:
        world = get_world(args.world)
    print(describe(world))
    if world.description:
        print(world.description)
    print(world.ascii())
    print(LEGEND)
    return 0


def import_world(args: argparse.Namespace) -> int:
    world = import_reference_csv(args.csv, args.convention, name=args.name)
    output: Path = args.output or work_path("worlds", f"{world.name}.json")  # yours, not shipped
    if output.exists() and not args.force:
        raise MepfrnnError(f"{output} already exists (use --force to replace it)")
    if output.exists() and not output.is_file():
        raise MepfrnnError(f"{output} exists and is not a file")
    write_atomic(output, world.to_json() + "\n")
    print(f"{describe(world)} ({args.convention} convention) -> {output}")
    return 0


def write_atomic(path: Path, text: str) -> None:
    """Write through a temporary file and a rename, so a failed write never leaves half a file."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    except OSError as error:
        raise MepfrnnError(f"cannot write {path}: {error.strerror or error}") from None
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except OSError as error:
        Path(tmp).unlink(missing_ok=True)
        raise MepfrnnError(f"cannot write {path}: {error.strerror or error}") from None
