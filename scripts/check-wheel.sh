#!/usr/bin/env bash
# The installed package works outside its clone (issue 13): build the wheel, install it into a
# throwaway virtualenv, and from an empty temporary folder run `mepfrnn worlds`, `evaluate` of
# PF and a shipped checkpoint, one epoch of `train`, and `serve` (start, fetch the page, stop).
# Checks that nothing is written into site-packages. Needs .venv (scripts/bootstrap.sh).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
echo "check-wheel: building the wheel"
"$ROOT/.venv/bin/pip" wheel --quiet --no-deps --no-build-isolation -w "$WORK/dist" "$ROOT"
WHEEL="$(ls "$WORK"/dist/mepfrnn-*.whl)"
echo "check-wheel: installing $(basename "$WHEEL") into a fresh virtualenv"
python3 -m venv "$WORK/venv"
PY="$WORK/venv/bin/python"
"$PY" -m pip install -qq --progress-bar off "torch==2.13.0"
"$PY" -m pip install -qq --progress-bar off "$WHEEL"
SITE="$("$PY" -c 'import mepfrnn, pathlib; print(pathlib.Path(mepfrnn.__file__).parent)')"
if "$PY" -c 'import app' 2>/dev/null; then echo "check-wheel: a top-level 'app' package was installed" >&2; exit 1; fi
mkdir "$WORK/empty" && cd "$WORK/empty"
M="$WORK/venv/bin/mepfrnn"
export MEPFRNN_COMPILE=0  # the check is about files and paths; compiling the step takes a minute
set -x
"$M" worlds
"$M" evaluate --world world10 --filter pf:200 --filter world10/mepfrnn --test-size 20 \
    --timing-trajectories 2
"$M" train --world world10 --model mepfrnn --epochs 1 --train-size 64 --val-size 16
test -f checkpoints/world10/mepfrnn/weights.pt
"$M" serve --port 0 >serve.log 2>&1 &
SERVER=$!
set +x
url=""
for _ in $(seq 1 120); do
    url="$(grep -o 'http://127.0.0.1:[0-9]*' serve.log | head -1 || true)"
    [ -n "$url" ] && break
    sleep 0.5
done
[ -n "$url" ] || { cat serve.log; echo "check-wheel: serve printed no URL" >&2; exit 1; }
"$PY" -c "import sys, urllib.request; page = urllib.request.urlopen(sys.argv[1], timeout=30).read(); assert b'<html' in page.lower(), page[:200]" "$url"
kill -INT "$SERVER"
wait "$SERVER"
if [ -n "$(find "$SITE" -type f -newer "$WHEEL" -not -name '*.pyc' -print -quit)" ]; then
    echo "check-wheel: something was written into the installed package:" >&2
    find "$SITE" -type f -newer "$WHEEL" -not -name '*.pyc' >&2
    exit 1
fi
echo "check-wheel: ok (worlds, evaluate, train, serve from an empty folder; site-packages untouched)"
