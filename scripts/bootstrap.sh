#!/usr/bin/env bash
# Set up the project's virtual environment in .venv, from nothing: create it with python3 when
# missing, install torch 2.13.0 (the CPU build this machine keeps on disk; a plain `torch` would
# pull a multi-GB CUDA build), then the package itself, editable, with its dev and cluster (Ray) extras.
# Idempotent and quick when nothing changed: a stamp in .venv holds the hash of pyproject.toml
# and of this script, and the install is skipped while it matches and mepfrnn imports from here.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
PY="$VENV/bin/python"
TORCH_VERSION="2.13.0"
STAMP="$VENV/.mepfrnn-bootstrap"

want="$(cat pyproject.toml scripts/bootstrap.sh | sha256sum | cut -d' ' -f1) torch==$TORCH_VERSION"

if [ -x "$PY" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] \
    && "$PY" -c "import mepfrnn, sys; sys.exit(not mepfrnn.__file__.startswith('$ROOT/'))" \
        2>/dev/null; then
    exit 0
fi

if [ ! -x "$PY" ]; then
    BASE="${PYTHON:-}"
    if [ -z "$BASE" ]; then
        # the on-disk torch wheel is for CPython 3.11: prefer it when there is a choice
        for candidate in python3.11 python3; do
            if command -v "$candidate" >/dev/null 2>&1; then BASE="$candidate"; break; fi
        done
    fi
    if [ -z "$BASE" ]; then
        echo "bootstrap: python3 not found (Python >= 3.10 is needed)" >&2
        exit 1
    fi
    echo "bootstrap: creating $VENV with $("$BASE" --version 2>&1)"
    rm -rf "$VENV"
    "$BASE" -m venv "$VENV"
fi

installed_torch="$("$PY" -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null || true)"
if [ "$installed_torch" != "$TORCH_VERSION" ]; then
    echo "bootstrap: installing torch==$TORCH_VERSION"
    "$PY" -m pip install --quiet --progress-bar off "torch==$TORCH_VERSION"
fi
echo "bootstrap: installing mepfrnn (editable, with the dev and cluster extras)"
"$PY" -m pip install --quiet --progress-bar off -e '.[dev,cluster]'
"$PY" -c 'import mepfrnn, torch' # fail here, not later, if the install is broken
echo "$want" >"$STAMP"
echo "bootstrap: ready ($("$PY" -c 'import torch; print("torch", torch.__version__)'))"
