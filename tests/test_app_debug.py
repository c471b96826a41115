"""The app's symmetric-world debugging (issue 7), in-process like tests/test_app.py: twin ghosts,
mode colouring, the ambiguity readout and plot, and the background failure search."""

from __future__ import annotations

import math
import re
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from constructed_filters import SHIFT, SHIFT_AFTER, registered
from lab_client import Browser, headless_tab, wait_for
from test_app import last_notice, names, node

from mepfrnn.lab.controls import FORWARD
from mepfrnn.lab.failures_panel import (
    FailuresPanel,
    SearchState,
    shown_step,
)
from mepfrnn.lab.scene import FLOOR_COLOR, shaded, weight_glyphs
from mepfrnn.lab.server import Lab
from mepfrnn.lab.symmetry_panel import (
    GHOST_STYLE,
    MODE_PALETTE,
    SymmetryPanel,
    label_radius,
    mode_colors,
    mode_labels,
)
from mepfrnn.modes import Modes, ambiguity, find_modes
from mepfrnn.simulate import simulate

TWINS = "/ext/symmetrypanel/twins"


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
        # All exact: one faint style, a shade of the exact twins' colour over the floor.
        exact = shaded(*[np.array([value]) for value in GHOST_STYLE["exact"]])
        assert (np.asarray(ghosts.batched_colors) == exact).all()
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
    shades = {tuple(c) for c in np.asarray(ghosts.batched_colors)}
    exact, local = (shaded(np.array([c]), np.array([a]))[0] for c, a in GHOST_STYLE.values())
    assert shades == {tuple(exact), tuple(local)}
    floor = np.array(FLOOR_COLOR)
    assert np.abs(local - floor).sum() < np.abs(exact - floor).sum()  # local twins are fainter


# --- modes ----------------------------------------------------------------------------------


def test_colour_by_mode_recolours_the_clouds_and_labels_the_masses(browser: Browser) -> None:
    tab, panel = browser.tab, symmetry_panel(browser)
    tab.controls.time.value = 3
    pf_colour = tuple(tab.session.tracks["pf"].color)
    cloud = node(tab, "/filters/pf/cloud")
    assert (np.asarray(cloud.batched_colors) == own_shades(tab, "pf")).all()
    panel.color_modes.value = True
    colours = np.asarray(node(tab, "/filters/pf/cloud").batched_colors)
    frame = tab.session.frame()
    pf = next(f for f in frame.filters if f.slot == "pf")
    modes = find_modes(torch.from_numpy(pf.particles), torch.from_numpy(pf.weights))
    assert int(modes.num_modes) >= 2  # an early cloud is spread over the world
    # each particle in its mode's colour, shaded by its weight as always
    alpha = weight_glyphs(pf.weights)[1]
    np.testing.assert_array_equal(colours, shaded(mode_colors(modes.assignment.numpy()), alpha))
    assert len(np.unique(colours, axis=0)) >= 2
    lines = mode_label_lines(tab)
    assert f"PF (200) 1: {modes.summary()[0].mass:.0%}" in lines
    assert any(line.startswith("MKF (50) 1: ") for line in lines)  # "all particle filters"
    # Stepping recolours with the new modes.
    tab.controls.time.value = 40
    pf = next(f for f in tab.session.frame().filters if f.slot == "pf")
    modes = find_modes(torch.from_numpy(pf.particles), torch.from_numpy(pf.weights))
    np.testing.assert_array_equal(
        node(tab, "/filters/pf/cloud").batched_colors,
        shaded(mode_colors(modes.assignment.numpy()), weight_glyphs(pf.weights)[1]),
    )
    # Both clouds have converged on the truth: their heaviest modes share one label, and no
    # two labels are drawn within the merge radius of each other.
    mkf = next(f for f in tab.session.frame().filters if f.slot == "mkf")
    mkf_modes = find_modes(torch.from_numpy(mkf.particles), torch.from_numpy(mkf.weights))
    top_pf, top_mkf = modes.summary()[0], mkf_modes.summary()[0]
    radius = label_radius(tab.session.world)
    assert math.hypot(top_pf.x - top_mkf.x, top_pf.y - top_mkf.y) < radius
    labels = [node(tab, n) for n in names(tab) if n.startswith("/ext/symmetrypanel/modes/")]
    merged = [label.text.split("\n") for label in labels if "PF (200) 1: " in label.text]
    assert len(merged) == 1 and any(line.startswith("MKF (50) 1: ") for line in merged[0])
    anchors = np.array([label.position[:2] for label in labels])
    gaps = np.linalg.norm(anchors[:, None] - anchors[None], axis=-1)
    gaps = gaps[np.triu_indices(len(labels), 1)]
    assert (gaps > radius).all(), gaps
    # Only the PF: the MKF gets its own colour back and loses its labels.
    panel.mode_filter.value = "PF (200)"
    mkf = np.asarray(node(tab, "/filters/mkf/cloud").batched_colors).reshape(-1, 3)
    assert (mkf == own_shades(tab, "mkf")).all()
    assert mode_label_lines(tab) and not any("MKF" in line for line in mode_label_lines(tab))
    panel.color_modes.value = False
    pf_now = np.asarray(node(tab, "/filters/pf/cloud").batched_colors).reshape(-1, 3)
    assert (pf_now == own_shades(tab, "pf")).all()
    assert (own_shades(tab, "pf") == np.array(pf_colour)).all(axis=1).any()  # the heaviest
    assert not any(n.startswith("/ext/symmetrypanel/modes/") for n in names(tab))


def own_shades(tab, slot: str) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A filter's particles in its own colour, shaded by weight (what the scene draws)."""
    f = next(f for f in tab.session.frame().filters if f.slot == slot)
    return shaded(f.color, weight_glyphs(f.weights)[1])


def mode_label_lines(tab) -> list[str]:  # type: ignore[no-untyped-def]
    """Every line of every mode label in the tab's scene."""
    labels = [node(tab, n) for n in names(tab) if n.startswith("/ext/symmetrypanel/modes/")]
    return [line for label in labels for line in label.text.split("\n")]


def srgb_to_lab(rgb: tuple[int, int, int]) -> np.ndarray:
    """CIELAB (D65) of an sRGB colour 0-255, written out from the standard formulas."""
    c = np.asarray(rgb, dtype=np.float64) / 255
    c = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = m @ c / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > 216 / 24389, np.cbrt(xyz), (24389 / 27 * xyz + 16) / 116)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def test_the_mode_palette_is_far_from_every_filter_colour() -> None:
    from mepfrnn.kinds import COLORS

    palette = [srgb_to_lab(c) for c in MODE_PALETTE]
    for colour in MODE_PALETTE:
        for kind, other in COLORS.items():
            distance = np.linalg.norm(srgb_to_lab(colour) - srgb_to_lab(other))
            assert distance >= 30, (colour, kind, distance)
    pairs = [np.linalg.norm(a - b) for i, a in enumerate(palette) for b in palette[i + 1 :]]
    assert min(pairs) >= 30
    assert 28 <= min(lab[0] for lab in palette) and max(lab[0] for lab in palette) <= 75
    # Sanity of the conversion: white, black, and tab10's blue next to mePFRNN's.
    np.testing.assert_allclose(srgb_to_lab((255, 255, 255)), [100, 0, 0], atol=0.05)
    np.testing.assert_allclose(srgb_to_lab((0, 0, 0)), [0, 0, 0], atol=1e-9)
    near = np.linalg.norm(srgb_to_lab((31, 119, 180)) - srgb_to_lab(COLORS["mepfrnn"]))
    assert near < 10


def _cloud(centres: list[tuple[float, float]], masses: list[float]) -> Modes:
    """The modes of a synthetic cloud: 50 particles tightly around each centre."""
    gen = torch.Generator().manual_seed(0)
    parts, weights = [], []
    for (x, y), mass in zip(centres, masses, strict=True):
        xy = torch.tensor([x, y]) + 0.05 * torch.randn(50, 2, generator=gen)
        parts.append(torch.cat([xy, torch.zeros(50, 1)], dim=1))
        weights.append(torch.full((50,), mass / 50))
    return find_modes(torch.cat(parts), torch.cat(weights))


def test_mode_labels_of_co_located_modes_are_merged_not_stacked() -> None:
    pf = _cloud([(2.0, 2.0), (7.0, 7.0)], [0.6, 0.4])
    mkf = _cloud([(7.1, 7.0), (2.0, 2.1)], [0.7, 0.3])
    labels = mode_labels([("PF", pf), ("MKF", mkf)], radius=1.0)
    assert len(labels) == 2  # one per place, not one per mode
    by_place = {(round(label.x), round(label.y)): label.text.split("\n") for label in labels}
    assert by_place == {(2, 2): ["PF 1: 60%", "MKF 2: 30%"], (7, 7): ["PF 2: 40%", "MKF 1: 70%"]}
    positions = {(label.x, label.y) for label in labels}
    assert len(positions) == len(labels)
    # Apart by more than the radius: a label each; the anchor is the heaviest mode.
    apart = mode_labels([("PF", pf), ("MKF", mkf)], radius=0.05)
    assert len(apart) == 4
    heavy = next(label for label in labels if label.x > 5)
    assert heavy.x == pytest.approx(mkf.summary()[0].x)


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
        # Steps closer together than AMBIGUITY_INTERVAL_S are shown at the interval's end.
        assert wait_for(lambda t=t: f"step <b>{t}</b>" in panel.readout.content)
        with tab.session.lock:  # the deferred update holds it until readout and plot are set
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
    entropy = curve.entropy.numpy()
    assert wait_for(lambda: np.allclose(panel.plot.handle.data[1], entropy, atol=1e-5))


def test_fast_steps_redraw_the_ambiguity_less_often_and_end_on_the_last_step(
    browser: Browser,
) -> None:
    tab, panel = browser.tab, symmetry_panel(browser)
    clock = panel._ambiguity_clock
    skipped = clock.skipped
    for _ in range(20):  # far faster than AMBIGUITY_INTERVAL_S apart
        tab.session.step(+1)
    assert clock.skipped > skipped  # most of the 20 were not drawn one by one...
    last = tab.session.time
    # A GUI callback of the last step may ask once more after the deferred run has drawn, so
    # wait for the throttle to go quiet, then check the figures show the last step.
    assert wait_for(lambda: not clock.pending)
    assert wait_for(lambda: f"step <b>{last}</b>" in panel.readout.content)  # ...but the last is
    with tab.session.lock:
        assert all(len(series) == last for series in panel.plot.handle.data)


# --- failures -------------------------------------------------------------------------------


@pytest.fixture
def flipped(lab: Lab) -> Iterator[Browser]:
    """A tab that offers the constructed failing filters flippf and shiftpf (registered only
    while this fixture lives; tests/constructed_filters.py)."""
    with registered(), headless_tab(lab) as b:
        yield b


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


def test_lost_elsewhere_runs_are_listed_and_replay_where_the_error_grew(
    flipped: Browser,
) -> None:
    tab, panel = flipped.tab, failures_panel(flipped)
    panel.filter.value = "shiftpf (100)"
    panel.count.value = "8"
    panel.seed.value = "1"
    panel.run.value = True
    job = panel.job
    assert job is not None and job.spec == "shiftpf:100"
    assert wait_for(lambda: job.state is not SearchState.RUNNING, timeout=30)
    assert job.state is SearchState.DONE, job.error
    search = job.result
    assert search is not None and search.lost_runs, search
    # Every run is 3 away at the end; those not by chance on a twin are lost elsewhere, and
    # each lost one was replayed alone (at most MAX_LISTED of them).
    assert search.num_wrong == 8 and len(search.lost) + len(search.failures) <= 8
    assert search.num_lost_tried == len(search.lost)
    listed = [run for _, run in panel.lost_buttons]
    assert listed == search.lost_runs
    assert f"**{len(search.lost)}** lost elsewhere" in panel.status.content
    assert "near no twin" in panel.lost_summary.content
    for button, run in panel.lost_buttons:
        assert f"#{run.index} · lost elsewhere · error {run.final_error:.2f}" in button.label
    # Converged before the shift: the error grew at the shift step.
    button, run = max(panel.lost_buttons, key=lambda b: b[1].lost_step)
    assert run.lost_step == SHIFT_AFTER and f"lost from step {SHIFT_AFTER + 1}" in button.label

    tab.controls.time.value = 70
    button.value = True  # click: load it
    s = tab.session
    assert s.time == shown_step(run) == SHIFT_AFTER + 1, last_notice(tab)
    assert tab.notices[-1].title == "Lost run loaded"
    batch = simulate(s.world, search.n, s.sim, seed=search.batch_seed)
    np.testing.assert_allclose(s.trajectory.states, batch.states[run.index].numpy())
    track = s.tracks["shiftpf"]
    threshold = search.criteria.error_threshold
    assert track.error(s.time) > threshold >= track.error(s.time - 1)
    track.advance_to(s.steps)
    assert track.error(s.steps) == pytest.approx(run.final_error, rel=1e-4, abs=1e-5)
    # Drawn: estimate -> truth, the estimate labelled, no twin marker.
    estimate, truth = track.estimates[s.time - 1, :2], s.trajectory.states[s.time - 1, :2]
    np.testing.assert_allclose(estimate - truth, SHIFT, atol=threshold)
    line = node(tab, "/ext/failurespanel/overlay/error").points[0]
    np.testing.assert_allclose(line[0, :2], estimate, atol=1e-4)
    np.testing.assert_allclose(line[1, :2], truth, atol=1e-4)
    label = node(tab, "/ext/failurespanel/overlay/lost")
    assert label.text == "lost elsewhere"
    np.testing.assert_allclose(label.position[:2], estimate, atol=1e-4)
    assert "/ext/failurespanel/overlay/twin" not in names(tab)
    # A new search clears both lists.
    panel.count.value = "2"
    panel.run.value = True
    assert not panel.lost_buttons and not panel.buttons
    assert wait_for(lambda: not panel.running, timeout=30)


def test_not_reproduced_alone_is_explained_in_plain_words(flipped: Browser) -> None:
    panel = failures_panel(flipped)
    panel.filter.value = "flippf (100)"
    panel.count.value = "2"
    panel.run.value = True
    job = panel.job
    assert job is not None and wait_for(lambda: job.state is SearchState.DONE, timeout=30)
    search = job.result
    assert search is not None
    job.result = search.model_copy(
        update={"num_unreproduced": 2, "num_lost_unreproduced": 3, "num_lost_tried": 5}
    )
    text = panel._status(job)  # the status line shown under the search
    assert "Not reproduced alone: 2 twin endings and 3 of the 5 lost runs replayed" in text
    assert "rerun of that trajectory alone did not" in text and "random numbers" in text
    job.result = search.model_copy(update={"num_unreproduced": 0, "num_lost_unreproduced": 0})
    assert "Not reproduced" not in panel._status(job)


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
