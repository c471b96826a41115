"""The app's symmetric-world debugging (issue 7), in-process like tests/test_app.py: twin ghosts,
mode colouring, the ambiguity readout and plot, and the background failure search."""

from __future__ import annotations

import math
import re
import shutil
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from lab_client import wait_for
from test_app import Browser, last_notice, names, node, open_tab

from mepfrnn.filters import registry
from mepfrnn.filters.base import Filter
from mepfrnn.lab.controls import FORWARD
from mepfrnn.lab.failures_panel import FailuresPanel, SearchState
from mepfrnn.lab.server import Lab, LabConfig
from mepfrnn.lab.symmetry_panel import GHOST_STYLE, SymmetryPanel, mode_colors
from mepfrnn.modes import ambiguity, find_modes
from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.world import WORLDS_DIR

TWINS = "/ext/symmetrypanel/twins"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    root = tmp_path_factory.mktemp("lab-debug")
    shutil.copytree(WORLDS_DIR, root / "worlds")
    config = LabConfig(
        port=0,
        worlds_dir=root / "worlds",
        checkpoints_dir=root / "checkpoints",
        logs_dir=root / "logs",
        data_dir=root / "data",
        default_world="world10",
        poll_interval=0.2,
    )
    lab = Lab(config)
    yield lab
    lab.stop()


@pytest.fixture
def browser(lab: Lab) -> Iterator[Browser]:
    b = open_tab(lab)
    b.tab.player.prefetch = False
    yield b
    b.client.close()
    wait_for(lambda: b.tab.client.client_id not in lab.tabs)


def symmetry_panel(browser: Browser) -> SymmetryPanel:
    return next(p for p in browser.tab.panels if isinstance(p, SymmetryPanel))


def failures_panel(browser: Browser) -> FailuresPanel:
    return next(p for p in browser.tab.panels if isinstance(p, FailuresPanel))


def d4_images(pose: np.ndarray, cx: float, cy: float) -> np.ndarray:
    """The 7 non-identity D4 images (x, y, heading) of a pose about the centre (square
    world), written out by hand."""
    x, y, h = pose[0] - cx, pose[1] - cy, pose[2]
    p = math.pi
    images = [
        (-y, x, h + p / 2),  # rot90
        (-x, -y, h + p),  # rot180
        (y, -x, h - p / 2),  # rot270
        (-x, y, p - h),  # mirror about x = cx
        (x, -y, -h),  # mirror about y = cy
        (y, x, p / 2 - h),  # mirror about the diagonal
        (-y, -x, -p / 2 - h),  # mirror about the anti-diagonal
    ]
    return np.array([(a + cx, b + cy, c) for a, b, c in images])


def yaw(wxyz: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(wxyz[:, 3], wxyz[:, 0])


# --- twins ----------------------------------------------------------------------------------


def test_ghost_markers_are_the_d4_twins_of_the_true_pose(browser: Browser) -> None:
    tab, panel = browser.tab, symmetry_panel(browser)
    world = tab.session.world
    assert world is not None and world.name == "world10"
    assert TWINS not in names(tab)  # off by default: they look like extra robots
    panel.ghosts.value = True
    counts = []
    for t in (1, 12, 33):
        tab.controls.time.value = t
        pose = tab.session.trajectory.states[t - 1]
        expected = d4_images(pose, world.width / 2, world.height / 2)
        keep = np.linalg.norm(expected[:, :2] - pose[:2], axis=1) >= 1e-3  # on an axis: none
        expected = expected[keep]
        _, first = np.unique(np.round(expected[:, :2], 4), axis=0, return_index=True)
        expected = expected[np.sort(first)]
        ghosts = node(tab, TWINS)
        got = np.asarray(ghosts.batched_positions, dtype=np.float64)
        assert len(got) == len(expected)
        counts.append(len(got))
        order_got, order_exp = np.lexsort(got[:, :2].T), np.lexsort(expected[:, :2].T)
        np.testing.assert_allclose(got[order_got, :2], expected[order_exp, :2], atol=1e-4)
        heading_got = yaw(np.asarray(ghosts.batched_wxyzs, dtype=np.float64))[order_got]
        heading_exp = expected[order_exp, 2]
        np.testing.assert_allclose(np.cos(heading_got - heading_exp), 1.0, atol=1e-4)
        # All exact: one translucent style.
        np.testing.assert_allclose(ghosts.batched_opacities, GHOST_STYLE["exact"][1])
        assert f"**{len(expected)}** twins" in panel.twin_info.content
    assert 7 in counts  # a pose off the axes has all 7 twins
    panel.ghosts.value = False
    assert TWINS not in names(tab)
    panel.ghosts.value = True
    assert TWINS in names(tab)


def test_no_ghosts_in_the_labyrinth_and_fainter_local_ones_in_world18(browser: Browser) -> None:
    tab, panel = browser.tab, symmetry_panel(browser)
    panel.ghosts.value = True
    tab.controls.world.value = "labyrinth"
    assert tab.session.world.name == "labyrinth"
    for t in (1, 20):
        tab.controls.time.value = t
        assert TWINS not in names(tab)
    assert "no symmetry" in panel.twin_info.content
    tab.controls.world.value = "world18"
    ghosts = node(tab, TWINS)
    opacities = np.unique(np.asarray(ghosts.batched_opacities, dtype=np.float64))
    exact, local = GHOST_STYLE["exact"][1], GHOST_STYLE["local"][1]
    np.testing.assert_allclose(opacities, sorted([local, exact]), atol=1e-6)
    assert local < exact


# --- modes ----------------------------------------------------------------------------------


def test_colour_by_mode_recolours_the_clouds_and_labels_the_masses(browser: Browser) -> None:
    tab, panel = browser.tab, symmetry_panel(browser)
    tab.controls.time.value = 3
    pf_colour = tuple(tab.session.tracks["pf"].color)
    cloud = node(tab, "/filters/pf/cloud")
    assert tuple(np.asarray(cloud.batched_colors).reshape(-1, 3)[0]) == pf_colour
    panel.color_modes.value = True
    colours = np.asarray(node(tab, "/filters/pf/cloud").batched_colors)
    frame = tab.session.frame()
    pf = next(f for f in frame.filters if f.slot == "pf")
    modes = find_modes(torch.from_numpy(pf.particles), torch.from_numpy(pf.weights))
    assert int(modes.num_modes) >= 2  # an early cloud is spread over the world
    np.testing.assert_array_equal(colours, mode_colors(modes.assignment.numpy()))
    assert len(np.unique(colours, axis=0)) >= 2
    label = node(tab, "/ext/symmetrypanel/modes/pf/0")
    assert label.text == f"PF (200) 1: {modes.summary()[0].mass:.0%}"
    assert "/ext/symmetrypanel/modes/mkf/0" in names(tab)  # "all particle filters"
    # Stepping recolours with the new modes.
    tab.controls.time.value = 40
    pf = next(f for f in tab.session.frame().filters if f.slot == "pf")
    modes = find_modes(torch.from_numpy(pf.particles), torch.from_numpy(pf.weights))
    np.testing.assert_array_equal(
        node(tab, "/filters/pf/cloud").batched_colors, mode_colors(modes.assignment.numpy())
    )
    # Only the PF: the MKF gets its own colour back and loses its labels.
    panel.mode_filter.value = "PF (200)"
    mkf = np.asarray(node(tab, "/filters/mkf/cloud").batched_colors).reshape(-1, 3)
    assert (mkf == np.array(tab.session.tracks["mkf"].color)).all()
    assert not any(n.startswith("/ext/symmetrypanel/modes/mkf/") for n in names(tab))
    panel.color_modes.value = False
    pf_now = np.asarray(node(tab, "/filters/pf/cloud").batched_colors).reshape(-1, 3)
    assert (pf_now == np.array(pf_colour)).all()
    assert not any(n.startswith("/ext/symmetrypanel/modes/") for n in names(tab))


# --- ambiguity ------------------------------------------------------------------------------


def readout_rows(content: str) -> dict[str, tuple[int, float, float]]:
    """Parse the ambiguity table: filter name -> (modes, outside mass, entropy)."""
    rows = {}
    pattern = r"</span>([^<]+)</td><td[^>]*>(\d+)</td><td[^>]*>([\d.]+)</td><td[^>]*>([\d.]+)"
    for name, modes, outside, entropy in re.findall(pattern, content):
        rows[name] = (int(modes), float(outside), float(entropy))
    return rows


def test_ambiguity_readout_and_plot_follow_the_steps(browser: Browser) -> None:
    tab, panel = browser.tab, symmetry_panel(browser)
    # The app computes the figures of new steps of all filters in one padded batch; they must
    # equal the library's figures of each step's cloud alone (the readout rounds to 3 places).
    readouts = {}
    for t in (1, 30, 5):  # forward, then scrubbing back (cached)
        tab.controls.time.value = t
        content = panel.readout.content
        readouts[t] = content
        assert f"step <b>{t}</b>" in content
        rows = readout_rows(content)
        assert set(rows) == {track.label for track in tab.session.tracks.values()}, content
        for track in tab.session.tracks.values():
            amb = ambiguity(
                torch.from_numpy(track.particles[t - 1]), torch.from_numpy(track.weights[t - 1])
            )
            modes, outside, entropy = rows[track.label]
            assert modes == int(amb.num_modes), track.label
            assert outside == pytest.approx(float(amb.outside_mass), abs=6e-4), track.label
            assert entropy == pytest.approx(float(amb.entropy), abs=6e-4), track.label
        plot = panel.plot.handle
        assert plot is not None and len(plot.data) == 1 + 2  # step axis, PF, MKF
        assert all(len(series) == t for series in plot.data)
        pf = tab.session.tracks["pf"]
        curve = ambiguity(
            torch.from_numpy(pf.particles[:t]), torch.from_numpy(pf.weights[:t])
        )  # the whole history in one call
        np.testing.assert_allclose(plot.data[1], curve.outside_mass.numpy(), atol=1e-5)
    assert readouts[1] != readouts[30] != readouts[5]
    # Early the cloud is spread (ambiguous), later it has converged onto fewer modes.
    pf_label = tab.session.tracks["pf"].label
    assert readout_rows(readouts[1])[pf_label][0] > readout_rows(readouts[30])[pf_label][0]
    panel.figure.value = "entropy over modes (nats)"
    pf = tab.session.tracks["pf"]
    curve = ambiguity(torch.from_numpy(pf.particles[:5]), torch.from_numpy(pf.weights[:5]))
    np.testing.assert_allclose(panel.plot.handle.data[1], curve.entropy.numpy(), atol=1e-5)


# --- failures -------------------------------------------------------------------------------


class FlippedMotionPF(Filter):
    """A constructed failure: a PF fed the motions turned by 180 degrees. In a world with the
    rot180 symmetry the rot180 twin of the truth explains its inputs, the truth does not, so it
    settles on that twin."""

    kind = "flippf"

    def __init__(self, inner: Filter) -> None:
        super().__init__(inner.world, inner.sim, inner.device)
        self.inner = inner

    @property
    def num_particles(self) -> int:
        return self.inner.num_particles

    def reset(
        self, batch_size: int, *, seed: int | None = None, init_pose: torch.Tensor | None = None
    ) -> None:
        self.inner.reset(batch_size, seed=seed, init_pose=init_pose)

    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        self.inner.step(motion * torch.tensor([-1.0, -1.0, 1.0]), measurement)

    def estimate(self) -> torch.Tensor:
        return self.inner.estimate()

    def particles(self) -> torch.Tensor | None:
        return self.inner.particles()

    def weights(self) -> torch.Tensor | None:
        return self.inner.weights()


@pytest.fixture
def flipped(lab: Lab) -> Iterator[Browser]:
    """A tab that offers the flipped PF (registered only while this fixture lives)."""

    @registry.register_filter("flippf")
    def build(world, sim, particles, device):  # type: ignore[no-untyped-def]
        return FlippedMotionPF(build_filter(f"pf:{particles or 100}", world, sim, device))

    try:
        b = open_tab(lab)
        b.tab.player.prefetch = False
        try:
            yield b
        finally:
            b.client.close()
            wait_for(lambda: b.tab.client.client_id not in lab.tabs)
    finally:
        registry._FACTORIES.pop("flippf", None)


def test_a_failure_search_lists_failures_and_loads_one_at_its_commit_step(
    flipped: Browser,
) -> None:
    tab, panel = flipped.tab, failures_panel(flipped)
    assert "flippf" in tab.session.tracks
    panel.filter.value = "flippf (100)"
    panel.count.value = 12
    panel.seed.value = "3"
    panel.run.value = True
    job = panel.job
    assert job is not None and job.spec == "flippf:100"
    panel.run.value = True  # one search per tab at a time
    assert "already running" in last_notice(tab)
    tab.controls.stepper.value = FORWARD  # the GUI and the session stay responsive
    assert tab.session.time == 2
    assert wait_for(lambda: job.state is not SearchState.RUNNING, timeout=30)
    assert job.state is SearchState.DONE, job.error
    assert panel.progress.value == 100.0
    search = job.result
    assert search is not None and search.failures, search
    # The flipped PF tracks the rot180 twin (a truth near an axis may end nearer another).
    rot180 = [f for f in search.failures if f.twin == "rot180"]
    assert len(rot180) >= len(search.failures) / 2
    assert len(panel.buttons) == len(search.failures)
    assert "Failure search finished" in [n.title for n in tab.notices]
    button, failure = max(
        (b for b in panel.buttons if b[1].twin == "rot180"), key=lambda b: b[1].commit_step
    )
    assert f"#{failure.index}" in button.label and "rot180" in button.label

    tab.controls.time.value = 50
    tab.controls.slots["flippf"].particles.value = 50  # changed since the search ...
    button.value = True  # click: load it
    s = tab.session
    assert s.slots["flippf"].particles == 100  # ... and set back to what was searched
    assert s.time == failure.commit_step + 1, last_notice(tab)
    assert tab.controls.time.value == s.time
    # The trajectory is row `index` of the searched batch, regenerated exactly ...
    batch = simulate(s.world, search.n, s.sim, seed=search.batch_seed)
    np.testing.assert_allclose(s.trajectory.states, batch.states[failure.index].numpy())
    # ... and the filter replays exactly the run that failed: same final error.
    track = s.tracks["flippf"]
    track.advance_to(s.steps)
    assert track.error(s.steps) == pytest.approx(failure.final_error, rel=1e-4, abs=1e-5)
    # At the commit step the estimate sits on the rot180 twin of the truth.
    cx, cy = s.world.width / 2, s.world.height / 2
    truth = s.trajectory.states[s.time - 1]
    twin = np.array([2 * cx - truth[0], 2 * cy - truth[1]])
    estimate = track.estimates[s.time - 1, :2]
    assert np.linalg.norm(estimate - twin) < search.criteria.twin_radius
    assert "Failure loaded" in tab.notices[-1].title
    # Drawn for the researcher: estimate -> truth, and the wrong twin highlighted and named.
    line = node(tab, "/ext/failurespanel/overlay/error").points[0]
    np.testing.assert_allclose(line[0, :2], estimate, atol=1e-4)
    np.testing.assert_allclose(line[1, :2], truth[:2], atol=1e-4)
    marker = node(tab, "/ext/failurespanel/overlay/twin")
    np.testing.assert_allclose(marker.position[:2], twin, atol=1e-4)
    label = node(tab, "/ext/failurespanel/overlay/twin/label")
    assert label.text == f"wrong twin ({failure.twin})"
    tab.controls.seed.value = "5"
    tab.controls.new.value = True  # another trajectory: the overlay goes
    assert "/ext/failurespanel/overlay/error" not in names(tab)


def test_a_search_can_be_cancelled_and_nonsense_is_refused(flipped: Browser) -> None:
    tab, panel = flipped.tab, failures_panel(flipped)
    good = panel.count.value
    # Refused as typed (the field is text: the browser never rounds 2.5 or clamps 6000),
    # the reason shown, and the last good value back in the field.
    for bad in ("-3", "0", "2.5", "6000", "abc", "", str(10**6)):
        panel.count.value = bad
        panel.run.value = True
        assert "number of trajectories" in last_notice(tab), bad
        assert bad in last_notice(tab), bad
        assert not panel.running and panel.job is None
        assert panel.count.value == good
    panel.count.value = 20
    panel.seed.value = "abc"
    panel.run.value = True
    assert "seed" in last_notice(tab) and not panel.running
    assert panel.seed.value == "0"
    panel.seed.value = ""
    panel.run.value = True  # this tab has no Random button: the message does not name one
    assert "seed is empty" in last_notice(tab) and "Random" not in last_notice(tab)
    panel.seed.value = "0"
    panel.count.value = 4000
    panel.filter.value = "flippf (100)"
    panel.run.value = True
    job = panel.job
    assert job is not None and panel.running and not panel.cancel.disabled
    panel.cancel.value = True
    assert wait_for(lambda: job.state is not SearchState.RUNNING, timeout=15)
    assert job.state is SearchState.CANCELLED
    assert wait_for(lambda: not panel.running, timeout=5)
    assert panel.cancel.disabled and not panel.buttons
    # A world switch stops a running search and clears its results.
    panel.count.value = 4000
    panel.run.value = True
    job = panel.job
    assert job is not None
    tab.controls.world.value = "world18"
    assert job.cancel.is_set() and panel.job is None
    assert wait_for(lambda: not panel.running, timeout=15)
