"""The fast-recipe ablation of docs/training.md: best validation MSE_c of each variant after 5,
15 and 30 CPU-minutes, from the runs of ``recipes/ablation-<world>.json``.

    .venv/bin/mepfrnn train --recipe recipes/ablation-world10.json      # the runs (1 thread each)
    .venv/bin/python benchmarks/ablation.py --out docs/training          # table, curves, data
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mepfrnn.atomic import atomic_write_text
from mepfrnn.commands.train import load_recipe
from mepfrnn.convergence import Curve, best_within, curve, curves_csv, plot_curves
from mepfrnn.train import METRICS_NAME, read_metrics

MINUTES = (5, 15, 30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", nargs="+", default=["world10", "labyrinth"])
    parser.add_argument("--out", type=Path, help="write <world>-ablation.csv/.png here")
    args = parser.parse_args()
    print("| world | variant | " + " | ".join(f"{m} min" for m in MINUTES) + " | epochs |")
    print("| --- | --- | " + " | ".join("---:" for _ in MINUTES) + " | ---: |")
    for world in args.worlds:
        recipe = load_recipe(Path("recipes") / f"ablation-{world}.json")
        curves: list[Curve] = []
        for run in recipe.runs:
            assert run.out is not None
            lines = read_metrics(Path(run.out) / METRICS_NAME)
            if not lines:
                continue
            c = curve(Path(run.out).name, run.model, lines)
            curves.append(c)
            cells = []
            for minutes in MINUTES:
                best = best_within(c, minutes) if c.cpu_minutes[-1] >= minutes - 0.5 else None
                cells.append("-" if best is None else f"{best:.2f}")
            print(f"| {world} | {c.label} | " + " | ".join(cells) + f" | {c.epochs[-1]} |")
        if args.out and curves:
            atomic_write_text(args.out / f"{world}-ablation.csv", curves_csv(curves))
            plot_curves(
                curves, args.out / f"{world}-ablation.png", f"{world}: fast-recipe ablation"
            )


if __name__ == "__main__":
    main()
