"""Regenerate the four shipped worlds in worlds/ (their design, written as code).

world10: D4-symmetric 10x10 (rotations by 90 degrees and reflections about the centre).
world18 / world27: a D4-symmetric 9x9 motif tiled 2x2 / 3x3: globally D4-symmetric about the
centre and locally identical under translations by 9 cells.
labyrinth: 34x14 corridors and walls, deliberately asymmetric, beacons inside the walls.
"""

from __future__ import annotations

from pathlib import Path

from mepfrnn.world import World

OUT = Path(__file__).resolve().parent.parent / "worlds"


def d4_orbit(x: float, y: float, c: float) -> set[tuple[float, float]]:
    """The images of (x, y) under the 8 rotations/reflections about (c, c)."""
    u, v = x - c, y - c
    images = {(u, v), (-v, u), (-u, -v), (v, -u), (u, -v), (-u, v), (v, u), (-v, -u)}
    return {(round(c + a, 4), round(c + b, 4)) for a, b in images}


def d4_cells(cells: list[tuple[int, int]], n: int) -> set[tuple[int, int]]:
    """Cells (ix, iy) of an n x n grid closed under D4 (cell centres rotate about n/2)."""
    out: set[tuple[int, int]] = set()
    for ix, iy in cells:
        for x, y in d4_orbit(ix + 0.5, iy + 0.5, n / 2):
            out.add((int(x), int(y)))
    return out


def grid_rows(cells: set[tuple[int, int]], width: int, height: int) -> list[str]:
    """Grid rows, top row first, from blocked cells (ix, iy counted from the bottom)."""
    return [
        "".join("#" if (ix, iy) in cells else "." for ix in range(width))
        for iy in reversed(range(height))
    ]


def world10() -> World:
    cells = d4_cells([(1, 1), (2, 1), (4, 4), (4, 2)], 10)
    beacons = sorted(d4_orbit(2.6, 0.45, 5.0) | {(5.0, 5.0)})
    return World(
        name="world10",
        width=10,
        height=10,
        grid=grid_rows(cells, 10, 10),
        beacons=beacons,
        description="10x10, symmetric under the 8 rotations/reflections about its centre",
    )


MOTIF_CELLS = d4_cells([(1, 1), (4, 3), (4, 4)], 9)
MOTIF_BEACONS = d4_orbit(1.5, 1.5, 4.5) | d4_orbit(4.5, 1.7, 4.5) | {(4.5, 4.5)}


def tiled(name: str, tiles: int) -> World:
    size = 9 * tiles
    cells = {
        (ix + 9 * a, iy + 9 * b)
        for a in range(tiles)
        for b in range(tiles)
        for ix, iy in MOTIF_CELLS
    }
    beacons = sorted(
        {
            (x + 9 * a, y + 9 * b)
            for a in range(tiles)
            for b in range(tiles)
            for x, y in MOTIF_BEACONS
        }
    )
    return World(
        name=name,
        width=size,
        height=size,
        grid=grid_rows(cells, size, size),
        beacons=beacons,
        description=f"{size}x{size}: a D4-symmetric 9x9 motif tiled {tiles}x{tiles}",
    )


LABYRINTH = [
    "..........#.......................",
    "..........#.......#######.........",
    "..####....#.......#.....#....###..",
    ".....#....#####...#..#..#......#..",
    ".....#........#......#.........#..",
    ".....#####....#......####......#..",
    ".........#....######....#####..#..",
    "..###....#.........#........#.....",
    "....#....#..####...#..#.....#.....",
    "....#.......#......#..#.....####..",
    "....######..#..#####..#...........",
    ".........#..#.........#########...",
    ".........#..#.....................",
    "..................................",
]
LABYRINTH_BEACONS = [
    (2.5, 11.5),
    (5.5, 10.5),
    (10.5, 13.2),
    (12.3, 10.5),
    (15.5, 3.5),
    (19.5, 12.5),
    (22.5, 12.7),
    (22.5, 5.5),
    (9.5, 3.5),
    (14.5, 8.2),
    (24.5, 8.5),
    (26.5, 7.5),
    (31.5, 9.5),
    (31.5, 11.5),
    (28.5, 4.5),
    (22.4, 2.5),
    (4.5, 5.5),
    (12.3, 1.5),
    (27.5, 2.5),
    (30.2, 4.5),
]


def labyrinth() -> World:
    return World(
        name="labyrinth",
        width=34,
        height=14,
        grid=LABYRINTH,
        beacons=LABYRINTH_BEACONS,
        description="34x14 corridors and walls, not symmetric, beacons in the walls",
    )


def main() -> None:
    OUT.mkdir(exist_ok=True)
    for world in (world10(), tiled("world18", 2), tiled("world27", 3), labyrinth()):
        world.save(OUT / f"{world.name}.json")
        print(
            f"{world.name}: {world.width}x{world.height}, free {world.free_area}, "
            f"{len(world.beacons)} beacons"
        )


if __name__ == "__main__":
    main()
