"""Property-based hardening tests (Hypothesis): generated world files, CSV grids, CLI option
values and damaged checkpoint folders, fed to the CLI in-process. Whatever the input, the
command ends with exit 0 (it was valid) or exit 2 and exactly one line on stderr naming the
problem, never a traceback, and writes nothing outside the output it was given."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mepfrnn.cli import main

REPO = Path(__file__).resolve().parents[1]
SHIPPED_CHECKPOINT = REPO / "checkpoints" / "equal-budget" / "world10" / "mepfrnn"

#: Bounded so the four properties together run in well under a minute on two cores.
SETTINGS = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,  # no .hypothesis folder in the repository
)


@contextlib.contextmanager
def sandbox() -> Iterator[Path]:
    """A fresh empty working folder for one example (the CLI's relative defaults land here)."""
    previous = Path.cwd()
    with tempfile.TemporaryDirectory() as folder:
        os.chdir(folder)
        try:
            yield Path(folder)
        finally:
            os.chdir(previous)


def run(args: list[str]) -> tuple[int, list[str]]:
    """Exit status and stderr lines of ``mepfrnn ARGS`` run in this process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(args)
        except SystemExit as exit_:  # argparse
            code = int(exit_.code or 0)
    return code, [line for line in err.getvalue().splitlines() if line.strip()]


def files_under(root: Path) -> set[Path]:
    return {p.relative_to(root) for p in root.rglob("*") if p.is_file()}


def assert_clean_outcome(
    code: int, lines: list[str], root: Path, allowed: tuple[str, ...], inputs: set[Path]
) -> None:
    """Exit 0, or exit 2 with one line naming the problem; files only under ``allowed``."""
    text = "\n".join(lines)
    assert "Traceback" not in text, text
    assert code in (0, 2), (code, text)
    if code == 2:
        assert len(lines) == 1 and "error" in lines[0], text
    stray = {
        path
        for path in files_under(root) - inputs
        if not any(path.parts[0] == top for top in allowed)
    }
    assert not stray, stray


# --- strategies -------------------------------------------------------------------------------

#: Numbers a user might type: valid small ones, zero, negatives, huge ones, non-finite floats.
numbers = st.one_of(
    st.integers(1, 4),
    st.integers(-(10**30), 0),
    st.integers(10**7 + 1, 10**30),
    st.floats(allow_nan=True, allow_infinity=True),
)
option_values = st.one_of(numbers.map(str), st.text(max_size=8))

json_scalars = st.one_of(
    st.none(), st.booleans(), numbers, st.text(max_size=12), st.just(".."), st.just("../up")
)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=20,
)

world_docs = st.fixed_dictionaries(
    {
        "name": st.one_of(st.sampled_from(["w", "..", ".", "...", "a/b", "../x"]), json_scalars),
        "width": st.one_of(st.integers(1, 12), json_scalars),
        "height": st.one_of(st.integers(1, 12), json_scalars),
        "beacons": st.one_of(
            st.lists(
                st.tuples(st.floats(-2, 14), st.floats(-2, 14)).map(list), min_size=0, max_size=8
            ),
            json_values,
        ),
    },
    optional={
        "grid": st.one_of(
            st.lists(st.text(alphabet=".#1x", max_size=12), max_size=12), json_values
        ),
        "rects": st.one_of(
            st.lists(
                st.fixed_dictionaries({k: st.integers(-2, 14) for k in ("x", "y", "w", "h")}),
                max_size=3,
            ),
            json_values,
        ),
        "extra": json_values,
    },
)

csv_text = st.lists(st.text(alphabet="0123,.# -x\t", max_size=14), min_size=0, max_size=14).map(
    "\n".join
)


# --- properties -------------------------------------------------------------------------------


def simulate_args(world: str) -> list[str]:
    return ["simulate", "--world", world, "--num", "1", "--steps", "3"]
    # (output and data folders named by the caller)


@SETTINGS
@given(doc=world_docs, raw=st.one_of(st.none(), st.binary(max_size=40)))
def test_any_world_file_is_simulated_or_refused_in_one_line(doc: dict, raw: bytes | None) -> None:
    with sandbox() as root:
        path = root / "in.json"
        if raw is not None:
            path.write_bytes(raw)
        else:
            path.write_text(json.dumps(doc))  # NaN and Infinity literals included
        code, lines = run([*simulate_args(str(path)), "-o", "out/sim.npz", "--data-dir", "data"])
        assert_clean_outcome(code, lines, root, ("out", "data"), {Path("in.json")})


@SETTINGS
@given(text=csv_text)
def test_any_csv_grid_is_simulated_or_refused_in_one_line(text: str) -> None:
    with sandbox() as root:
        (root / "grid.csv").write_text(text)
        args = [*simulate_args(str(root / "grid.csv")), "-o", "out/sim.npz", "--data-dir", "data"]
        code, lines = run(args)
        assert_clean_outcome(code, lines, root, ("out", "data"), {Path("grid.csv")})


@SETTINGS
@given(
    command=st.sampled_from(["simulate", "evaluate", "failures"]),
    option=st.sampled_from(
        ["--num", "--steps", "--seed", "--speed", "--test-size", "-n", "--filter"]
    ),
    value=option_values,
    kind=st.sampled_from(["pf", "mkf", "zz", ""]),
)
def test_any_option_value_runs_or_is_refused_in_one_line(
    command: str, option: str, value: str, kind: str
) -> None:
    if option == "--filter":
        value = f"{kind}:{value}" if kind else value
    base = {
        "simulate": ["simulate", "--world", "world10", "--num", "1", "--steps", "3"],
        "evaluate": ["evaluate", "--world", "world10", "--filter", "pf:20", "--test-size", "2"],
        "failures": ["failures", "--world", "world10", "--filter", "pf:20", "-n", "2"],
    }[command]
    tail = {
        "simulate": ["-o", "out/sim.npz", "--data-dir", "data"],
        "evaluate": ["--out", "out", "--data-dir", "data", "--timing-trajectories", "1"],
        "failures": ["-o", "out/failures.json"],
    }[command]
    with sandbox() as root:
        code, lines = run([*base, option, value, *tail])
        assert_clean_outcome(code, lines, root, ("out", "data"), set())


@SETTINGS
@given(
    key=st.sampled_from(
        ["kind", "config", "num_parameters", "best", "world", "world_fingerprint", "sim", None]
    ),
    value=json_values,
    cut=st.one_of(st.none(), st.integers(0, 200_000)),
)
def test_any_damaged_checkpoint_is_evaluated_or_refused_in_one_line(
    key: str | None, value: object, cut: int | None
) -> None:
    with sandbox() as root:
        folder = root / "ck"
        shutil.copytree(SHIPPED_CHECKPOINT, folder)
        if key is not None:
            manifest = json.loads((folder / "manifest.json").read_text())
            manifest[key] = value
            (folder / "manifest.json").write_text(json.dumps(manifest))
        if cut is not None:
            weights = (folder / "weights.pt").read_bytes()
            (folder / "weights.pt").write_bytes(weights[:cut] + weights[cut + 1 :])
        inputs = files_under(root)
        args = ["evaluate", "--world", "world10", "--filter", str(folder), "--test-size", "2"]
        args += ["--out", "out", "--data-dir", "data", "--timing-trajectories", "1"]
        code, lines = run(args)
        assert_clean_outcome(code, lines, root, ("out", "data"), inputs)
        assert files_under(folder) == {p.relative_to("ck") for p in inputs}  # nothing lost


def test_the_generators_reach_both_outcomes() -> None:
    """The properties are not vacuous: a valid input of each kind runs (exit 0) and a known bad
    one is refused (exit 2) through the same harness."""
    with sandbox() as root:
        good = {
            "name": "w",
            "width": 6,
            "height": 6,
            "beacons": [[1, 1], [5, 5], [1, 5], [5, 1], [3, 3]],
        }
        (root / "in.json").write_text(json.dumps(good))
        assert run([*simulate_args(str(root / "in.json")), "-o", "out/s.npz"])[0] == 0
        (root / "in.json").write_text(json.dumps({**good, "width": math.inf}))
        code, lines = run([*simulate_args(str(root / "in.json")), "-o", "out/t.npz"])
        assert code == 2 and len(lines) == 1
