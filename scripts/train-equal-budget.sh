#!/usr/bin/env bash
# Round-robin passes over recipes/equal-budget.json: each pass resumes every unfinished run for
# at most MINUTES wall-clock minutes (its CPU budget, budget_minutes, is the real limit), so all
# models advance together and an interrupted session loses at most one pass of one run.
# Usage: bash scripts/train-equal-budget.sh [PASSES=6] [MINUTES=10] [WORLD...]
# (one queue per core, e.g. `nohup bash scripts/train-equal-budget.sh 6 10 world10 &` twice: two
# queues on the same worlds share the runs, each skipping the run the other is training)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
passes="${1:-6}"
minutes="${2:-10}"
shift 2 || true
worlds=()
for world in "$@"; do worlds+=(--recipe-world "$world"); done
for pass in $(seq 1 "$passes"); do
    echo "== pass $pass/$passes ($(date -u +%H:%M:%S))"
    .venv/bin/mepfrnn train --recipe recipes/equal-budget.json --resume --minutes "$minutes" \
        --quiet "${worlds[@]}"
done
