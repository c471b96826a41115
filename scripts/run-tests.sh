#!/usr/bin/env bash
# The whole test suite from a clean clone: set up .venv, install the browser the end-to-end test
# needs, lint (ruff check and ruff format --check), then pytest. Exits non-zero when anything fails.
# Extra arguments go to pytest (e.g. `bash scripts/run-tests.sh tests/test_world.py`).
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/bootstrap.sh
bash scripts/install-browser.sh
echo "run-tests: ruff check . && ruff format --check ."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
echo "run-tests: pytest (then, for the whole suite, scripts/check-wheel.sh)"
.venv/bin/pytest -q "$@"
if [ "$#" -eq 0 ]; then bash scripts/check-wheel.sh; fi  # the whole suite: also the installed wheel
