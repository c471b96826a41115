"""Print the equal-budget state table of docs/training.md from the runs' metrics logs.

Each cell: CPU-minutes spent (split Intel + AMD by each epoch's `machine` field; epochs logged
before that field existed count as Intel), the best validation MSE_c and the epochs run;
"done" once the run's budget is spent.
Usage: .venv/bin/python scripts/equal_budget_state.py [recipes/equal-budget.json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def cell(run: dict, root: Path) -> str:
    """One table cell for a recipe run."""
    log = root / run["out"] / "metrics.jsonl"
    if not log.exists():
        return "not started"
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    if not rows:
        return "not started"
    total = rows[-1]["cpu_seconds"] / 60
    amd, previous = 0.0, 0.0
    for row in rows:
        spent = row["cpu_seconds"] / 60 - previous
        previous = row["cpu_seconds"] / 60
        if "AMD" in str(row.get("machine", "")):
            amd += spent
    intel = total - amd
    best = min(row["val_mse_c"] for row in rows)
    done = "done, " if total >= run["budget_minutes"] else ""
    split = f" ({intel:.1f} + {amd:.1f})" if intel > 0.05 and amd > 0.05 else ""
    return f"{done}{total:.1f}{split}, {best:.2f}, {rows[-1]['epoch']} ep"


def main() -> None:
    recipe_path = Path(sys.argv[1] if len(sys.argv) > 1 else "recipes/equal-budget.json")
    root = recipe_path.resolve().parent.parent
    runs = json.loads(recipe_path.read_text())["runs"]
    worlds = list(dict.fromkeys(run["world"] for run in runs))
    models = list(dict.fromkeys(run["model"] for run in runs))
    budgets = {run["world"]: run["budget_minutes"] for run in runs}
    print("| model | " + " | ".join(f"{w} (of {budgets[w]})" for w in worlds) + " |")
    print("| --- |" + " --- |" * len(worlds))
    for model in models:
        cells = []
        for world in worlds:
            match = [r for r in runs if r["world"] == world and r["model"] == model]
            cells.append(cell(match[0], root) if match else "not in the recipe")
        print(f"| {model} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
