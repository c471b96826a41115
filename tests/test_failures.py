"""The failure finder flags a constructed failure and passes a constructed success."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.failures import (
    classify,
    criteria,
    failure_trajectory,
    find_failures,
    load_search,
    replay_failure,
    save_search,
)
from mepfrnn.filters.base import Filter
from mepfrnn.simulate import simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.symmetry import Symmetry, world_symmetries
from mepfrnn.world import World, get_world

SIM = SimConfig(steps=30)
N = 40


class OracleFilter(Filter):
    """A fake filter that knows the truth of the trajectories of ``simulate(world, n, sim,
    seed)`` (it recognises each by its first measurement) and outputs it -- or, after step
    ``switch``, its image under ``symmetry``, NaN (``lost``, a diverged filter) or the truth
    moved by ``offset`` (lost elsewhere). ``only_in_batches`` makes it fail only when run in
    batches of more than one."""

    kind = "oracle"

    def __init__(
        self,
        world: World,
        seed: int = 0,
        n: int = N,
        symmetry: Symmetry | None = None,
        switch: int = 0,
        lost: bool = False,
        only_in_batches: bool = False,
        offset: tuple[float, float] | None = None,
    ) -> None:
        super().__init__(world, SIM)
        truth = simulate(world, n, SIM, seed=seed)
        self.table = {
            m.numpy().tobytes(): s
            for m, s in zip(truth.measurements[:, 0], truth.states, strict=True)
        }
        self.symmetry, self.switch, self.lost = symmetry, switch, lost
        self.only_in_batches = only_in_batches
        self.offset = offset

    @property
    def num_particles(self) -> int:
        return 1

    def reset(
        self, batch_size: int, *, seed: int | None = None, init_pose: torch.Tensor | None = None
    ) -> None:
        self.t, self.batch = 0, batch_size

    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        if self.t == 0:
            self.truth = torch.stack([self.table[m.numpy().tobytes()] for m in measurement])
        pose = self.truth[:, self.t]
        self.t += 1
        wrong = self.t > self.switch and not (self.only_in_batches and self.batch == 1)
        if wrong and self.lost:  # a diverged filter
            pose = torch.full_like(pose, float("nan"))
        elif wrong and self.symmetry is not None:
            pose = self.symmetry.apply(pose)
        elif wrong and self.offset is not None:
            pose = pose + torch.tensor([*self.offset, 0.0])
        self.pose = pose

    def estimate(self) -> torch.Tensor:
        return self.pose


def _symmetry(world: World, name: str) -> Symmetry:
    return next(s for s in world_symmetries(world) if s.name == name)


def test_a_filter_on_the_truth_has_no_failures() -> None:
    world = get_world("world10")
    search = find_failures(OracleFilter(world), N, sim=SIM, chunk_size=16)
    assert search.failures == [] and search.num_wrong == 0 and search.lost == []
    assert len(search.final_errors) == N and max(search.final_errors) < 1e-4


def test_a_filter_on_the_rotated_twin_is_flagged_with_its_commit_step() -> None:
    world = get_world("world10")
    rot180 = _symmetry(world, "rot180")
    calls: list[tuple[int, int]] = []
    filt = OracleFilter(world, symmetry=rot180, switch=10)
    search = find_failures(
        filt, N, sim=SIM, chunk_size=16, progress=lambda d, t: calls.append((d, t))
    )
    truth = simulate(world, N, SIM, seed=0).states
    centre = torch.tensor([5.0, 5.0])
    apart = 2 * torch.linalg.vector_norm(truth[..., :2] - centre, dim=-1)  # truth <-> twin
    expected = (apart[:, -1] > search.criteria.error_threshold).nonzero().squeeze(1).tolist()
    assert expected
    assert [f.index for f in search.failures] == expected
    assert search.num_unreproduced == 0 and search.lost == []
    for f in search.failures:
        assert f.twin == "rot180" and f.twin_kind == "exact" and f.verified
        assert f.twin_distance < 1e-4 and f.twin_gap < 1e-4
        assert f.final_error == pytest.approx(float(apart[f.index, -1]), abs=1e-4)
        # On the twin from step 10; before that only where truth and twin were close.
        assert f.commit_step <= 10
        if apart[f.index, 9] >= search.criteria.twin_radius:
            assert f.commit_step == 10
    assert calls[-1] == (2 * N, 2 * N)
    assert all(a[0] <= b[0] for a, b in zip(calls, calls[1:], strict=False))

    # The app's loading path regenerates the very trajectory and replays the failure.
    f = search.failures[0]
    one = failure_trajectory(world, search, f)
    assert torch.equal(one.states[0], truth[f.index])
    trajectory, output = replay_failure(filt, search, f)
    assert torch.allclose(output.estimates[0, -1], rot180.apply(truth[f.index, -1]), atol=1e-5)
    with pytest.raises(MepfrnnError):
        failure_trajectory(get_world("world18"), search, f)


def test_local_twins_count_only_inside_the_world() -> None:
    world = get_world("world18")
    shift = _symmetry(world, "shift(9,0)")
    search = find_failures(OracleFilter(world, symmetry=shift), N, sim=SIM, verify=False)
    truth = simulate(world, N, SIM, seed=0).states
    # The shifted truth is a (free) twin only from the left half of the world: flagged are the
    # runs whose truth stayed there for the last min_hold steps.
    hold = search.criteria.min_hold
    left = set((truth[:, -hold:, 0] < 9).all(1).nonzero().squeeze(1).tolist())
    flagged = {f.index: f for f in search.failures}
    assert left and left <= set(flagged)
    for i, f in flagged.items():
        if i in left:
            assert f.twin == "shift(9,0)" and f.twin_kind == "local" and f.twin_distance < 1e-4
        else:  # estimate just outside the right edge, within the radius of another twin
            assert 18 <= float(truth[i, -1, 0]) + 9 < 18 + search.criteria.twin_radius
    assert sorted(search.lost) == sorted(set(range(N)) - set(flagged))
    assert all(not f.verified for f in search.failures)


def test_diverged_estimates_are_lost_not_twin_failures(tmp_path: Path) -> None:
    world = get_world("world10")
    search = find_failures(OracleFilter(world, lost=True, switch=5), N, sim=SIM, max_lost=4)
    assert search.failures == [] and search.num_wrong == N and len(search.lost) == N
    assert search.final_errors == [None] * N
    # Listed for replay: no finite final error, wrong from the first NaN estimate on.
    assert [r.index for r in search.lost_runs] == [0, 1, 2, 3]
    assert all(r.final_error is None and r.lost_step == 5 for r in search.lost_runs)
    save_search(tmp_path / "lost.json", search)
    assert load_search(tmp_path / "lost.json") == search


def test_runs_lost_elsewhere_are_replayed_and_listed_with_their_lost_step() -> None:
    world = get_world("world10")
    filt = OracleFilter(world, offset=(0.0, 3.0), switch=12)
    calls: list[tuple[int, int]] = []
    search = find_failures(filt, N, sim=SIM, max_lost=6, progress=lambda d, t: calls.append((d, t)))
    twins = {f.index for f in search.failures}  # the offset may land on a twin by chance
    assert search.num_wrong == N  # 3 away from the truth at the end: every run is wrong
    assert search.lost == [i for i in range(N) if i not in twins] and len(search.lost) > 6
    assert [r.index for r in search.lost_runs] == search.lost[:6]
    assert search.num_lost_tried == 6 and search.num_lost_unreproduced == 0
    for run in search.lost_runs:
        # Right up to estimate index 11, 3 away from index 12 on: lost from step 12.
        assert run.lost_step == 12 and run.verified and run.steps == SIM.steps
        assert run.final_error == pytest.approx(3.0, abs=1e-4)
        assert run.filter_seed == search.lost_runs[0].filter_seed + run.index - search.lost[0]
    assert calls[-1] == (2 * N, 2 * N)
    assert all(a[0] <= b[0] for a, b in zip(calls, calls[1:], strict=False))
    # Loaded like a twin failure: the very trajectory, the very replay.
    run = search.lost_runs[-1]
    truth = simulate(world, N, SIM, seed=0).states[run.index]
    trajectory, output = replay_failure(filt, search, run)
    assert torch.equal(trajectory.states[0], truth)
    moved = truth[-1] + torch.tensor([0.0, 3.0, 0.0])
    assert torch.allclose(output.estimates[0, -1], moved, atol=1e-5)
    # Not asked for: none listed; only lost in batches: tried, none lost alone.
    assert find_failures(filt, N, sim=SIM).lost_runs == []
    flaky = OracleFilter(world, offset=(0.0, 3.0), only_in_batches=True)
    alone = find_failures(flaky, N, sim=SIM, max_lost=5)
    assert alone.lost_runs == [] and alone.num_lost_unreproduced == alone.num_lost_tried == 5
    unverified = find_failures(flaky, N, sim=SIM, max_lost=5, verify=False)
    assert [r.index for r in unverified.lost_runs] == unverified.lost[:5]
    assert all(not r.verified and r.lost_step == 0 for r in unverified.lost_runs)
    with pytest.raises(MepfrnnError, match="max_lost"):
        find_failures(filt, N, sim=SIM, max_lost=-1)


def test_passing_a_twin_at_the_end_is_not_a_failure_on_it() -> None:
    world = get_world("world10")
    rot180 = _symmetry(world, "rot180")
    late = OracleFilter(world, symmetry=rot180, switch=SIM.steps - 5)  # on the twin 5 steps
    search = find_failures(late, N, sim=SIM)
    assert search.failures == [] and search.num_wrong > 0
    assert len(search.lost) == search.num_wrong
    relaxed = find_failures(late, N, sim=SIM, rule=criteria(min_hold=5))
    assert len(relaxed.failures) == search.num_wrong
    assert {f.commit_step for f in relaxed.failures} <= set(range(SIM.steps - 5 + 1))


def test_failures_that_do_not_reproduce_alone_are_dropped() -> None:
    world = get_world("world10")
    filt = OracleFilter(world, symmetry=_symmetry(world, "rot90"), only_in_batches=True)
    search = find_failures(filt, N, sim=SIM)
    assert search.num_twin > 0
    assert search.failures == [] and search.num_unreproduced == search.num_twin
    unverified = find_failures(filt, N, sim=SIM, verify=False)
    assert len(unverified.failures) == search.num_twin


def test_search_files_round_trip_and_bad_settings(tmp_path: Path) -> None:
    world = get_world("world10")
    search = find_failures(OracleFilter(world, symmetry=_symmetry(world, "mirror-v")), N, sim=SIM)
    path = tmp_path / "failures.json"
    save_search(path, search)
    assert load_search(path) == search
    path.write_text("{not json")
    with pytest.raises(MepfrnnError):
        load_search(path)
    with pytest.raises(MepfrnnError):
        load_search(tmp_path / "missing.json")
    with pytest.raises(MepfrnnError):
        find_failures(OracleFilter(world), 0, sim=SIM)
    with pytest.raises(MepfrnnError, match="twin radius"):
        criteria(twin_radius=2.0)
    with pytest.raises(MepfrnnError, match="min_hold"):
        criteria(min_hold=0)
    with pytest.raises(MepfrnnError):
        classify(world, torch.zeros(2, 5, 3), torch.zeros(2, 4, 3))


def test_cli_lists_and_saves_failures(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mepfrnn.cli import main
    from mepfrnn.filters import registry

    def factory(world: World, sim: SimConfig, k: int | None, device: torch.device) -> Filter:
        return OracleFilter(world, n=20, symmetry=_symmetry(world, "rot180"))

    monkeypatch.setattr(registry, "_loaded", True)  # only the fake filter kind below
    monkeypatch.setitem(registry._FACTORIES, "oracle-test", factory)
    out = tmp_path / "found.json"
    args = ["failures", "--world", "world10", "--filter", "oracle-test", "-n", "20"]
    assert main([*args, "--steps", "30", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    search = load_search(out)
    assert search.failures and f"on a wrong twin {len(search.failures)}" in printed
    assert "rot180 (exact)" in printed
    assert main([*args, "--steps", "30", "-o", str(out)]) == 2  # refuses to overwrite
    assert "already exists" in capsys.readouterr().err
    assert main([*args, "--radius", "5"]) == 2
    assert "twin radius" in capsys.readouterr().err


def test_the_command_lists_the_runs_lost_elsewhere(capsys: pytest.CaptureFixture[str]) -> None:
    from constructed_filters import SHIFT_AFTER, registered

    from mepfrnn.cli import main

    args = ["failures", "--world", "world10", "--filter", "shiftpf:100", "-n", "6"]
    with registered():
        assert main([*args, "--steps", "45"]) == 0
        listed = capsys.readouterr().out
        assert main([*args, "--steps", "45", "--max-lost", "0"]) == 0
        counted = capsys.readouterr().out
    assert "lost elsewhere, replayed alone" in listed
    rows = [line.split() for line in listed.splitlines() if line.startswith("   ")]
    starts = [int(row[-1]) for row in rows if row[-1].isdigit()]
    assert starts and all(start > SHIFT_AFTER for start in starts), listed  # the shift's step
    assert "replayed alone" not in counted and "lost elsewhere 6" in counted
