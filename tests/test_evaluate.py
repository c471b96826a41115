"""The evaluator: metrics against hand computation, batching, tables, and the command."""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
from pathlib import Path

import pytest
import torch

from mepfrnn.commands import evaluate as command
from mepfrnn.errors import MepfrnnError
from mepfrnn.evaluate import (
    FilterEvaluation,
    ResultRow,
    evaluate_filter,
    filter_errors,
    per_step_csv,
    rows_csv,
    sweep_specs,
    table1_markdown,
    table2_markdown,
    time_per_step,
)
from mepfrnn.filters.base import Filter
from mepfrnn.simulate import Trajectories, simulate
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, get_world


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


class Drift(Filter):
    """A deterministic test filter: after step t its estimate is (0.1 t, 0.05 t, 0.3) in
    every trajectory, whatever it is told. It records the batch sizes it was reset with."""

    kind = "drift"

    def __init__(self, world: World) -> None:
        super().__init__(world, SimConfig())
        self.batches: list[int] = []
        self.t = 0

    @property
    def num_particles(self) -> int:
        return 1

    def reset(self, batch_size: int, *, seed: int | None = None, init_pose=None) -> None:
        self.batches.append(batch_size)
        self.batch_size, self.t = batch_size, 0

    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        self.t += 1

    def estimate(self) -> torch.Tensor:
        return torch.tensor([0.1 * self.t, 0.05 * self.t, 0.3]).expand(self.batch_size, 3)


@pytest.fixture(scope="module")
def world() -> World:
    return get_world("world10")


@pytest.fixture(scope="module")
def data(world: World) -> Trajectories:
    return simulate(world, 7, SimConfig(steps=12), seed=3)


def test_metrics_match_a_hand_computation(world: World, data: Trajectories) -> None:
    drift = Drift(world)
    result = evaluate_filter(drift, data, spec="drift", batch_size=3, timing_trajectories=0)
    assert drift.batches == [3, 3, 1]  # batched, every trajectory exactly once
    states = data.states.tolist()
    mse, final, per_step = [], [], [0.0] * 12
    for trajectory in states:
        squared = []
        for t, (x, y, _) in enumerate(trajectory, start=1):
            d2 = (0.1 * t - x) ** 2 + (0.05 * t - y) ** 2
            squared.append(d2)
            per_step[t - 1] += math.sqrt(d2) / len(states)
        mse.append(sum(squared) / len(squared))
        final.append(math.sqrt(squared[-1]))

    def mean_std(values: list[float]) -> tuple[float, float]:
        mean = sum(values) / len(values)
        return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))

    row = result.row
    assert (row.mse_c_mean, row.mse_c_std) == pytest.approx(mean_std(mse), rel=1e-5)
    assert (row.fse_mean, row.fse_std) == pytest.approx(mean_std(final), rel=1e-5)
    assert result.per_step_error == pytest.approx(per_step, rel=1e-5)
    assert (row.trajectories, row.steps, row.num_particles, row.ms_per_step) == (7, 12, 1, None)


def test_errors_match_the_filters_own_run(world: World, data: Trajectories) -> None:
    from mepfrnn.filters.pf import ParticleFilter

    pf = ParticleFilter(world, SimConfig(), 50)
    mse, final, _ = filter_errors(pf, data, batch_size=7, seed=4)
    again, _, _ = filter_errors(pf, data, batch_size=7, seed=4)
    assert torch.equal(mse, again)
    assert mse.shape == final.shape == (7,)
    by_hand = pf.run(data.motions, data.measurements, seed=4).estimates
    expected = ((by_hand[..., :2] - data.states[..., :2]) ** 2).sum(-1).mean(-1)
    assert torch.allclose(mse, expected)


def test_subset_figures_are_the_first_trajectories_of_the_same_runs(
    world: World, data: Trajectories
) -> None:
    from mepfrnn.filters.pf import ParticleFilter

    pf = ParticleFilter(world, SimConfig(), 50)
    row = evaluate_filter(pf, data, batch_size=3, seed=2, timing_trajectories=0, subset=3).row
    first, _, _ = filter_errors(pf, data.subset(slice(0, 3)), batch_size=3, seed=2)
    assert row.subset_trajectories == 3
    assert row.subset_mse_c_mean == pytest.approx(float(first.mean()), rel=1e-6)
    assert row.subset_mse_c_mean != pytest.approx(row.mse_c_mean)  # not the whole table's
    # without a subset, neither figure is made
    plain = evaluate_filter(pf, data, batch_size=3, timing_trajectories=0).row
    assert (plain.subset_trajectories, plain.subset_mse_c_mean, plain.mid_ess_fraction) == (
        None,
        None,
        None,
    )


class EqualWeights(Drift):
    """Drift with 4 particles of equal weight (an ensemble)."""

    @property
    def num_particles(self) -> int:
        return 4

    def weights(self) -> torch.Tensor:
        return torch.full((self.batch_size, 4), 0.25)


def test_mid_trajectory_ess_is_a_fraction_of_the_particles(
    world: World, data: Trajectories
) -> None:
    from mepfrnn.evaluate import mid_trajectory_ess
    from mepfrnn.filters.pf import ParticleFilter

    assert mid_trajectory_ess(Drift(world), data) is None  # no weights
    equal = EqualWeights(world)
    assert mid_trajectory_ess(equal, data, batch_size=3) == pytest.approx(1.0)
    assert equal.t == 6  # stopped after step T // 2 of 12
    pf = ParticleFilter(world, SimConfig(), 200)
    ess = mid_trajectory_ess(pf, data, seed=1)
    assert ess is not None and 0.0 < ess < 0.7  # a measurement makes a PF's weights uneven
    w = pf.weights()
    assert ess == pytest.approx(float((1 / (w.double() ** 2).sum(-1)).mean()) / 200, rel=1e-6)


def test_per_step_curves_of_several_filters(world: World, data: Trajectories) -> None:
    from mepfrnn.evaluate import evaluate_filters, per_step_errors

    drift = Drift(world)
    curve = per_step_errors(drift, data, batch_size=2)
    assert curve.shape == (12,)
    both = evaluate_filters([drift, Drift(world)], data, ["a", "b"], timing_trajectories=0)
    assert [e.row.spec for e in both] == ["a", "b"]
    assert both[0].per_step_error == pytest.approx(curve.tolist())
    assert both[0].per_step_error == both[1].per_step_error
    # two filters of one kind and name: labels made unique from their specs
    labels = [e.row.filter for e in both]
    assert len(set(labels)) == 2 and labels[0].endswith("[a]") and labels[1].endswith("[b]")
    from mepfrnn.evaluate import per_step_csv

    assert per_step_csv(both).splitlines()[0] == ",".join(["step", *labels])
    same = evaluate_filters([drift, Drift(world)], data, ["a", "a"], timing_trajectories=0)
    assert len({e.row.filter for e in same}) == 2  # even the same spec twice


def test_timing_streams_one_trajectory(world: World, data: Trajectories) -> None:
    drift = Drift(world)
    ms = time_per_step(drift, data, num_trajectories=2)
    assert ms > 0
    assert drift.batches == [1, 1, 1]  # warm-up + 2 timed, each one trajectory
    with pytest.raises(MepfrnnError):
        time_per_step(drift, data, num_trajectories=0)


def test_tables_and_csv() -> None:
    row = ResultRow(
        filter="pf (200)",
        spec="pf:200",
        kind="pf",
        world="w",
        trajectories=5,
        steps=10,
        mse_c_mean=1.5,
        mse_c_std=0.25,
        fse_mean=0.5,
        fse_std=0.125,
        num_parameters=0,
        num_particles=200,
        parameter_memory_mb=0.0,
        ms_per_step=0.75,
    )
    untimed = row.model_copy(update={"filter": "mkf (50)", "ms_per_step": None})
    table = table1_markdown([row, untimed]).splitlines()
    assert table[0] == (
        "| Filter | MSE_c | FSE | Trainable parameters | Particles | Parameter memory (MB) "
        "| Time (ms/step) |"
    )
    assert table[2] == "| pf (200) | 1.5000 (0.2500) | 0.5000 (0.1250) | 0 | 200 | 0.0000 | 0.750 |"
    assert table[3].endswith("| - |")
    assert table2_markdown([row]).splitlines()[2] == (
        "| pf | 200 | - | 1.5000 (0.2500) | 0.5000 (0.1250) | 0.750 |"
    )
    weighted = row.model_copy(update={"likelihood_sigma": 0.15})
    assert "| pf | 200 | 0.15 |" in table2_markdown([weighted])
    parsed = list(csv.DictReader(io.StringIO(rows_csv([row, untimed, weighted]))))
    assert parsed[0]["mse_c_mean"] == "1.5" and parsed[1]["ms_per_step"] == ""
    # The CSV round-trips, empty cells (untimed, no likelihood) included.
    assert [ResultRow.model_validate(p) for p in parsed] == [row, untimed, weighted]
    curves = per_step_csv([FilterEvaluation(row=row, per_step_error=[1.0, 0.5])])
    assert curves.splitlines() == ["step,pf (200)", "1,1.000000", "2,0.500000"]


def test_sweep_specs() -> None:
    assert sweep_specs("pf:200,1000,10000") == ["pf:200", "pf:1000", "pf:10000"]
    for bad in ("pf", "pf:", ":200", "pf:200,x", "pf:-3", "pf:0"):
        with pytest.raises(MepfrnnError):
            sweep_specs(bad)


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    command.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["evaluate", *argv])


def test_command_writes_table1_table2_and_curves(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = parse(
        "--world",
        "world10",
        "--filter",
        "pf:40",
        "--filter",
        "mkf:8",
        "--sweep",
        "pf:20,30",
        "--test-size",
        "6",
        "--data-dir",
        str(tmp_path / "data"),
        "--out",
        str(tmp_path / "res"),
        "--timing-trajectories",
        "1",
        "--batch-size",
        "4",
    )
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    out = tmp_path / "res" / "world10"
    names = {"table1.md", "table1.csv", "table2.md", "table2.csv", "per_step.csv", "results.json"}
    assert {p.name for p in out.iterdir()} == names
    assert (out / "table1.md").read_text() in printed
    assert (out / "table2.md").read_text() in printed
    rows = list(csv.DictReader((out / "table1.csv").open()))
    assert [r["spec"] for r in rows] == ["pf:40", "mkf:8"]
    assert all(float(r["ms_per_step"]) > 0 and int(r["trajectories"]) == 6 for r in rows)
    sweep = list(csv.DictReader((out / "table2.csv").open()))
    assert [int(r["num_particles"]) for r in sweep] == [20, 30]
    curves = list(csv.reader((out / "per_step.csv").open()))
    assert curves[0] == ["step", "pf (40)", "mkf (8)", "pf (20)", "pf (30)"]
    assert len(curves) == 1 + SimConfig().steps
    results = json.loads((out / "results.json").read_text())
    assert len(results["table1"]) == 2 and len(results["table2"]) == 2
    assert (tmp_path / "data" / "world10").is_dir()  # the test split was simulated and cached


@pytest.mark.parametrize(
    "argv",
    [
        ["--filter", "pf:-3"],
        ["--filter", "foo"],
        ["--filter", "pf:abc"],
        ["--sweep", "pf:10,x"],
        [],
        ["--filter", "pf:10", "--test-size", "0"],
        ["--filter", "pf:10", "--batch-size", "0"],
    ],
)
def test_bad_input_is_one_error_and_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, argv: list[str]
) -> None:
    monkeypatch.chdir(tmp_path)  # so that "foo" is no checkpoint directory either
    args = parse("--world", "world10", "--out", "res", "--data-dir", "data", *argv)
    with pytest.raises(MepfrnnError):
        args.func(args)
    assert not (tmp_path / "res").exists() and not (tmp_path / "data").exists()


def test_unknown_world_is_an_error(tmp_path: Path) -> None:
    args = parse("--world", "no-such-world", "--filter", "pf", "--out", str(tmp_path / "r"))
    with pytest.raises(MepfrnnError):
        args.func(args)


def test_cli_reports_bad_specs_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from mepfrnn.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--world", "world10", "--filter", "pf:-3"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("mepfrnn: error:") and "pf:-3" in error and "\n" not in error


def test_rows_record_the_likelihood_sigma_each_filter_weights_with(
    world: World, data: Trajectories
) -> None:
    pfs = [build_filter(spec, world, SimConfig(steps=12)) for spec in ("pf:200", "pf:10000")]
    rows = [
        evaluate_filter(f, data, spec=spec, timing_trajectories=0).row
        for f, spec in zip(pfs, ("pf:200", "pf:10000"), strict=True)
    ]
    assert [r.likelihood_sigma for r in rows] == [0.3, 0.15]  # by particle count
    drift = evaluate_filter(Drift(world), data, spec="drift", timing_trajectories=0).row
    assert drift.likelihood_sigma is None  # a filter without a range likelihood
