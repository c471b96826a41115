"""Print the equal-budget state table of docs/training.md from the runs' metrics logs.

Each cell: CPU-minutes spent, split by the machine each epoch ran on where a run ran on more
than one (its `machine` field; see `machine_kind`), the best validation MSE_c and the epochs
run; "done" once the run's budget is spent.
Usage: .venv/bin/python scripts/equal_budget_state.py [recipes/equal-budget.json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def machine_kind(row: dict) -> str:
    """Which of the project's machines an epoch ran on. Labels written since 2026-12-24 end in
    the CPU's matmul instruction set (``devices.machine_name``). Older ones say only the model:
    no label (logged before the field existed) is the Intel AMX machine; an AMD EPYC is the
    AVX2 one, unless its matmuls ran bfloat16, which only the AVX-512 BF16 EPYC (from
    2026-12-24 15:44 UTC) does natively."""
    machine = str(row.get("machine") or "")
    for isa, kind in (("AVX-512 BF16", "BF16"), ("AVX2", "AVX2"), ("AMX", "Intel")):
        if machine.endswith(isa):
            return kind
    if "AMD" in machine:
        return "BF16" if row.get("matmul_precision") == "bfloat16" else "AVX2"
    return "Intel"


def cell(run: dict, root: Path) -> str:
    """One table cell for a recipe run."""
    log = root / run["out"] / "metrics.jsonl"
    if not log.exists():
        return "not started"
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    if not rows:
        return "not started"
    total = rows[-1]["cpu_seconds"] / 60
    minutes: dict[str, float] = {}
    previous = 0.0
    for row in rows:
        kind = machine_kind(row)
        minutes[kind] = minutes.get(kind, 0.0) + row["cpu_seconds"] / 60 - previous
        previous = row["cpu_seconds"] / 60
    parts = [f"{kind} {spent:.1f}" for kind, spent in minutes.items() if spent > 0.05]
    split = f" ({' + '.join(parts)})" if len(parts) > 1 else ""
    best = min(row["val_mse_c"] for row in rows)
    done = "done, " if total >= run["budget_minutes"] else ""
    return f"{done}{total:.1f}{split}, {best:.2f}, {rows[-1]['epoch']} ep"


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    recipe_path = Path(args[0] if args else "recipes/equal-budget.json")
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
