"""The fast-recipe ablation of docs/training.md: best validation MSE_c of each variant after 5,
15 and 30 CPU-minutes, from the runs of ``recipes/ablation-<world>.json`` (5 CPU-minutes per
run) or ``recipes/ablation-<world>-<budget>.json`` (``--budget 15``: a run per budget, as the
cosine schedule depends on it).

    .venv/bin/mepfrnn train --recipe recipes/ablation-world10.json      # the runs (1 thread each)
    .venv/bin/python benchmarks/ablation.py --out docs/training          # table, curves, data
    .venv/bin/mepfrnn train --recipe recipes/ablation-world10-15.json
    .venv/bin/python benchmarks/ablation.py --budget 15 --out docs/training
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mepfrnn.atomic import atomic_write_text
from mepfrnn.commands.train import load_recipe
from mepfrnn.convergence import Curve, best_within, curve, curves_csv, plot_curves
from mepfrnn.train import METRICS_NAME, read_metrics

MINUTES = (5, 15, 30)
DEFAULT_BUDGET = 5  # the budget of recipes/ablation-<world>.json


def budget_suffix(budget: int) -> str:
    """What the names of a ``budget``'s recipe and outputs add: nothing for the default."""
    return "" if budget == DEFAULT_BUDGET else f"-{budget}"


def recipe_path(world: str, budget: int) -> Path:
    """The ablation recipe of ``world`` whose runs have ``budget`` CPU-minutes each."""
    return Path("recipes") / f"ablation-{world}{budget_suffix(budget)}.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", nargs="+", default=["world10", "labyrinth"])
    parser.add_argument("--budget", type=int, default=DEFAULT_BUDGET, help="CPU-minutes per run")
    parser.add_argument("--out", type=Path, help="write <world>-ablation[-budget].csv/.png here")
    args = parser.parse_args()
    print("| world | variant | " + " | ".join(f"{m} min" for m in MINUTES) + " | epochs |")
    print("| --- | --- | " + " | ".join("---:" for _ in MINUTES) + " | ---: |")
    for world in args.worlds:
        recipe = load_recipe(recipe_path(world, args.budget))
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
            stem = f"{world}-ablation{budget_suffix(args.budget)}"
            atomic_write_text(args.out / f"{stem}.csv", curves_csv(curves))
            title = f"{world}: fast-recipe ablation, {args.budget} CPU-minutes per run"
            plot_curves(curves, args.out / f"{stem}.png", title)


if __name__ == "__main__":
    main()
