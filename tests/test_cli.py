"""The ``mepfrnn`` command: the main paths run as a user would, in a subprocess of
``python -m mepfrnn``; the many error cases through ``mepfrnn.cli.main`` in-process (the same
code, without paying a torch import per case)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mepfrnn.cli import main
from mepfrnn.data import load_trajectories
from mepfrnn.world import World, load_world

REPO = Path(__file__).resolve().parents[1]


def mepfrnn(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "mepfrnn", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def in_process(*args: str | Path, capsys: pytest.CaptureFixture[str]) -> Result:
    code = main(list(map(str, args)))
    out, err = capsys.readouterr()
    return Result(code, out, err)


class Result:
    """What a command returned, from a subprocess or from an in-process call."""

    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def assert_user_error(result: subprocess.CompletedProcess[str] | Result, *words: str) -> None:
    """Exit status 2, exactly one line on stderr naming the problem, no traceback."""
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for word in words:
        assert word in lines[0]


def test_worlds_lists_every_shipped_world(tmp_path: Path, shipped_worlds: dict[str, World]) -> None:
    result = mepfrnn("worlds", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].split()[:3] == ["name", "size", "free"]
    for name, world in shipped_worlds.items():
        (row,) = [line for line in lines if line.split()[0] == name]
        fields = row.split()
        assert fields[1:4] == [
            f"{world.width}x{world.height}",
            str(world.free_area),
            str(len(world.beacons)),
        ]


def test_worlds_show_prints_the_picture(tmp_path: Path, shipped_worlds: dict[str, World]) -> None:
    result = mepfrnn("worlds", "show", "labyrinth", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert shipped_worlds["labyrinth"].ascii() in result.stdout
    assert "34x14" in result.stdout


def test_worlds_show_and_import_reference_csv(
    tmp_path: Path, reference_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = reference_dir / "pfrnn-maze10.csv"
    shown = in_process("worlds", "show", csv, "--convention", "pfrnn", capsys=capsys)
    assert shown.returncode == 0, shown.stderr
    assert "64 beacons" in shown.stdout
    out = tmp_path / "worlds" / "maze.json"
    args = ("worlds", "import", csv, "--convention", "pfrnn", "--name", "maze", "-o", out)
    result = mepfrnn(*args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    world = load_world(out)
    assert (world.name, world.width, len(world.beacons)) == ("maze", 10, 64)
    # an existing file is never overwritten without --force
    out.write_text("precious")
    assert_user_error(in_process(*args, capsys=capsys), "already exists", "--force")
    assert out.read_text() == "precious"
    assert in_process(*args, "--force", capsys=capsys).returncode == 0
    assert load_world(out).name == "maze"


def test_simulate_split_writes_files_and_reuses_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ("simulate", "--world", "world10", "--split", "paper", "--data-dir", tmp_path / "d")
    sizes = ("--train", "30", "--val", "5", "--test", "10", "--steps", "12")
    result = mepfrnn(*args, *sizes, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    files = sorted((tmp_path / "d" / "world10").glob("*.npz"))
    assert [f.name.split("-")[0] for f in files] == ["test", "train", "val"]
    for path in files:
        trajectories, world, config, _ = load_trajectories(path)
        assert world.name == "world10" and config.steps == 12
        assert trajectories.states.shape[1:] == (12, 3)
        assert str(path.relative_to(tmp_path)) in result.stdout
    assert "trajectories 45 x 12 steps" in result.stdout
    assert "collision rate" in result.stdout
    again = in_process(*args, *sizes, capsys=capsys)
    assert again.returncode == 0 and again.stdout.count("cached") == 3


def test_simulate_num_batch_with_seed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "batch.npz"
    args = ("simulate", "--world", "world18", "--num", "25", "--steps", "7", "--seed", "9")
    result = mepfrnn(*args, "-o", out, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    trajectories, _, config, seed = load_trajectories(out)
    assert len(trajectories) == 25 and config.steps == 7 and seed == 9
    before = out.read_bytes()
    assert_user_error(in_process(*args, "-o", out, capsys=capsys), "already exists")
    assert out.read_bytes() == before


MALFORMED = {
    "truncated": ('{"name": "bad", "width": 3', ["Invalid JSON"]),
    "ragged": (
        '{"name": "bad", "width": 3, "height": 2, "grid": ["...", ".."], "beacons": [[1, 1]]}',
        ["grid[1]", "ragged"],
    ),
    "beacon": ('{"name": "bad", "width": 3, "height": 2, "beacons": [[1, 7]]}', ["beacons[0]"]),
    "binary": ("\x00\xff\xfe binary", []),
}


def test_malformed_world_file_exits_2_with_one_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(MALFORMED["ragged"][0])
    result = mepfrnn("simulate", "--world", path, "--num", "5", cwd=tmp_path)
    assert_user_error(result, "bad.json", "grid[1]", "ragged")
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize("case", sorted(MALFORMED))
@pytest.mark.parametrize("command", ["simulate", "show"])
def test_every_malformed_world_file_is_a_user_error(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    case: str,
    command: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    content, words = MALFORMED[case]
    path = tmp_path / "bad.json"
    path.write_bytes(content.encode("latin-1"))
    if command == "simulate":
        args = ["simulate", "--world", path, "--split", "paper", "--train", "5"]
    else:
        args = ["worlds", "show", path]
    assert_user_error(in_process(*args, capsys=capsys), "bad.json", *words)
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["simulate", "--world", "nowhere", "--num", "5"], ["unknown world", "world10"]),
        (["simulate", "--world", "world10", "--num", "5", "--speed", "-1"], ["speed"]),
        (["simulate", "--world", "world10", "--num", "0"], ["--num"]),
        (["simulate", "--world", "world10", "--num", "5", "--num-beacons", "99"], ["beacons"]),
        (["simulate", "--world", "world10", "--split", "paper", "--seed", "1"], ["--seed"]),
        (["simulate", "--world", "world10", "--split", "paper", "--train", "-1"], ["--train"]),
        (["worlds", "show", "nowhere"], ["unknown world"]),
        (["worlds", "show", "missing.csv"], ["not found"]),
    ],
)
def test_bad_options_are_user_errors(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    words: list[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    assert_user_error(in_process(*args, capsys=capsys), *words)
    assert not (tmp_path / "data").exists()


# --- hardening: bounds at parse time, devices, names, the last line of defence -------------


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["simulate", "--world", "world10", "--num", "3", "--seed", str(2**64)], "outside 0.."),
        (["evaluate", "--world", "world10", "--filter", "pf:10", "--seed", "-1"], "outside 0.."),
        (["failures", "--world", "world10", "--filter", "pf:10", "--seed", "x"], "not an integer"),
        (["evaluate", "--world", "world10", "--filter", "pf:10", "--device", "meta"], "cannot run"),
        (
            ["train", "--world", "world10", "--model", "mepfrnn", "--device", "meta", "OUT"],
            "cannot",
        ),
        (["train", "--world", "world10", "--model", "mepfrnn", "--lr", "inf", "OUT"], "lr"),
        (
            ["train", "--world", "world10", "--model", "mepfrnn", "--seed", str(2**64), "OUT"],
            "seed",
        ),
        (["simulate", "--world", "world10", "--num", "3", "--speed", "inf"], "speed"),
    ],
)
def test_bad_values_are_one_line_and_exit_2(
    argv: list[str], expected: str, capsys, tmp_path: Path
) -> None:
    from mepfrnn.cli import main

    if argv[-1] == "OUT":  # train: a fresh folder, so the value is what gets refused
        argv = [*argv[:-1], "--out", str(tmp_path / "run"), "--data-dir", str(tmp_path)]
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse refuses a bad type itself, with exit status 2
        code = int(stop.code or 0)
    err = capsys.readouterr().err
    assert code == 2, err
    last = err.strip().splitlines()[-1]  # argparse puts its usage above the one error line
    assert last.startswith("mepfrnn") and expected in last and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_a_value_with_line_breaks_is_quoted_escaped_on_one_line(capsys) -> None:
    # \x1e and U+2028 are line breaks to str.splitlines (found by the Hypothesis test).
    for bad in ("pf:\x1e", "pf:1\n2", "pf:\u2028"):
        assert main(["evaluate", "--world", "world10", "--filter", bad]) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and "is not an integer" in err, repr(err)
        assert ascii(bad.split(":")[1])[1:-1] in err  # shown as an escape, not obeyed


def test_world_names_cannot_point_outside_their_folder() -> None:
    from mepfrnn.errors import MepfrnnError
    from mepfrnn.world import world_from_json

    for name in (".", "..", ".hidden", "a/b"):
        text = f'{{"name": "{name}", "width": 3, "height": 3, "beacons": [[0.5, 0.5]]}}'
        with pytest.raises(MepfrnnError, match="name"):
            world_from_json(text, "test")


def test_an_unexpected_failure_is_one_line_exit_1(monkeypatch, capsys) -> None:
    from mepfrnn import cli
    from mepfrnn.commands import worlds

    def broken(args) -> int:
        raise ZeroDivisionError("boom")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    parser.set_defaults(func=broken)
    for action in parser._subparsers._group_actions[0].choices.values():  # every subcommand
        action.set_defaults(func=broken)
    assert cli.main(["worlds"]) == 1
    err = capsys.readouterr().err
    assert "internal error: ZeroDivisionError: boom" in err and "Traceback" not in err
    assert worlds  # the real command module is untouched


def test_huge_counts_are_refused_before_allocating(capsys) -> None:
    from mepfrnn.cli import main

    for argv, expected in [
        (["simulate", "--world", "world10", "--num", str(10**20)], "GiB"),
        (["evaluate", "--world", "world10", "--filter", "mkf:999999999999"], "1..10000000"),
        (["evaluate", "--world", "world10", "--filter", "pf:99999999999999999999"], "1..1000"),
    ]:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert expected in err and len(err.strip().splitlines()) == 1


def test_a_batch_too_big_to_index_is_refused() -> None:
    from mepfrnn.errors import MepfrnnError
    from mepfrnn.specs import build_filter
    from mepfrnn.world import get_world

    pf = build_filter("pf:1000000", get_world("world10"))
    with pytest.raises(MepfrnnError, match="particles one batch can index"):
        pf.reset(3000)


def test_unbindable_hosts_and_file_data_dirs_are_one_line(tmp_path: Path, capsys) -> None:
    from mepfrnn.cli import main

    for host, expected in [("999.1.1.1", "not an IP address"), ("nosuchhost", "not an IP")]:
        assert main(["serve", "--host", host]) == 2
        assert expected in capsys.readouterr().err
    afile = tmp_path / "afile"
    afile.write_text("")
    argv = ["evaluate", "--world", "world10", "--filter", "pf:10", "--test-size", "4"]
    assert main([*argv, "--data-dir", str(afile), "--out", str(tmp_path / "out")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
