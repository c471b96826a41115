"""Issue 12 in-process (like tests/test_app.py): the bugs a new user hit (checkpoints per world,
broken checkpoints, refused uploads, values applied on commit) and the teaching features."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from lab_client import Browser, running_lab, untrained_checkpoint, wait_for
from test_app import last_notice, node, upload
from viser import GuiEvent

from mepfrnn.lab.catalog import CheckpointCatalog, WorldCatalog
from mepfrnn.lab.controls import NO_NATIVE, SETTLE_S
from mepfrnn.lab.scene import MAX_DRAWN_PARTICLES
from mepfrnn.lab.server import Lab
from mepfrnn.lab.session import Session
from mepfrnn.world import get_world


def _checkpoint(root: Path, name: str, world: str, mse: float) -> Path:
    directory = untrained_checkpoint(root / name, "mepfrnn", get_world(world))
    manifest = json.loads((directory / "manifest.json").read_text())
    manifest["best"]["val_mse_c"] = mse
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return directory


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """mePFRNN checkpoints for world10 and world18, and a broken one for world18 whose
    manifest is valid (and best: it would be preselected if listed) but whose weights are not."""
    root = tmp_path_factory.mktemp("lab-teaching")
    checkpoints = root / "checkpoints"
    _checkpoint(checkpoints, "w10", "world10", 3.0)
    _checkpoint(checkpoints, "w18", "world18", 5.0)
    broken = _checkpoint(checkpoints, "w18-broken", "world18", 0.1)
    (broken / "weights.pt").write_bytes(b"not a torch file")
    with running_lab(root) as lab:
        yield lab


def type_into(browser: Browser, handle, values: list[object]) -> None:  # type: ignore[no-untyped-def]
    """What a browser sends while someone types: one update per keystroke, from the client."""
    tab = browser.tab
    for value in values:
        handle._impl.value = value
        for callback in handle._impl.update_cb:
            callback(GuiEvent(client=tab.client, client_id=tab.client.client_id, target=handle))
        time.sleep(0.05)


# --- bugs -------------------------------------------------------------------------------------


def test_a_world_switch_runs_the_new_worlds_own_checkpoint(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    assert s.slots["mepfrnn"].enabled and s.slots["mepfrnn"].checkpoint.name == "w10"
    assert "w10" in controls.numbers.content  # the table says which checkpoint runs
    controls.world.value = "world18"
    assert s.slots["mepfrnn"].checkpoint.name == "w18", s.slots["mepfrnn"]
    assert "mepfrnn" in s.tracks and s.tracks["mepfrnn"].spec.endswith("w18")
    menu = controls.slots["mepfrnn"].checkpoint
    assert menu.value.startswith("w18 ") and menu.options[0] == menu.value
    assert "w18" in controls.numbers.content and "w10" not in controls.numbers.content
    # world27 has no checkpoint of its own: off, and the others are offered labelled.
    controls.world.value = "world27"
    assert "mepfrnn" not in s.tracks and not controls.slots["mepfrnn"].toggle.value
    assert menu.value == NO_NATIVE
    assert [o.split(" ")[0] for o in menu.options[1:]] == ["w10", "w18"]  # best MSE_c first
    assert "trained on world10" in menu.options[1] and "trained on world18" in menu.options[2]
    controls.slots["mepfrnn"].toggle.value = True  # no checkpoint chosen: refused, says why
    assert "trained on this world" in last_notice(tab) and "mepfrnn" not in s.tracks
    menu.value = menu.options[1]  # an explicit choice of another world's checkpoint ...
    assert "Checkpoint of another world" in tab.notices[-1].title
    assert "world10" in tab.notices[-1].body
    controls.slots["mepfrnn"].toggle.value = True
    assert "mepfrnn" in s.tracks
    assert "w10 (trained on world10)" in controls.numbers.content


def test_new_tabs_enable_only_checkpoints_of_their_world(lab: Lab) -> None:
    for world, expected in (("world10", "w10"), ("world18", "w18"), ("world27", None)):
        session = Session(lab.worlds, lab.checkpoints)
        session.set_world(world)
        slot = session.slots["mepfrnn"]
        assert (slot.checkpoint.name if slot.checkpoint else None) == expected, world
        assert slot.enabled == (expected is not None)
        # A world-specific model of another world is never offered; mePFRNNs are.
        offered = [c.path.name for c in session.checkpoint_choices("mepfrnn")]
        assert "w18-broken" not in offered and set(offered) == {"w10", "w18"}


def test_a_checkpoint_with_broken_weights_is_listed_nowhere_and_announced(
    lab: Lab, browser: Browser, tmp_path: Path
) -> None:
    errors = lab.checkpoints.errors()
    assert [p.name for p in errors] == ["w18-broken"]
    announced = [n for n in browser.tab.notices if n.title == "Checkpoint skipped"]
    assert len(announced) == 1 and "w18-broken" in announced[0].body
    for world in ("world10", "world18", "world27"):
        listed = [c.path.name for c in lab.checkpoints.for_world(get_world(world))]
        assert "w18-broken" not in listed
    # A checkpoint that breaks later is dropped at the next scan; mended, it is back.
    catalog_root = tmp_path / "ckpt"
    good = _checkpoint(catalog_root, "good", "world10", 1.0)
    catalog = CheckpointCatalog(catalog_root)
    assert [c.path.name for c in catalog.for_world(get_world("world10"))] == ["good"]
    weights = (good / "weights.pt").read_bytes()
    (good / "weights.pt").write_bytes(weights[: len(weights) // 2])
    assert catalog.rescan()
    assert catalog.for_world(get_world("world10")) == [] and list(catalog.errors()) == [good]
    (good / "weights.pt").write_bytes(weights)
    assert catalog.rescan() and catalog.errors() == {}
    assert [c.path.name for c in catalog.for_world(get_world("world10"))] == ["good"]


def test_an_uploaded_world_the_filters_refuse_is_not_saved(lab: Lab, browser: Browser) -> None:
    tab = browser.tab
    world = get_world("world10").model_copy(
        update={"name": "twobeacons", "beacons": [(1.5, 1.5), (8.5, 8.5)]}
    )
    upload(tab, "twobeacons.json", world.to_json().encode())
    assert "fewer than the 5 nearest" in last_notice(tab)
    assert not (lab.worlds.directory / "twobeacons.json").exists()
    assert "twobeacons" not in tab.controls.world.options
    # Dropped into the folder instead: reported, never offered.
    catalog = WorldCatalog(lab.worlds.directory, min_beacons=5)
    (lab.worlds.directory / "twobeacons.json").write_text(world.to_json())
    try:
        catalog.rescan()
        assert "twobeacons" not in catalog.names()
        assert "fewer than the 5" in catalog.errors()["twobeacons.json"]
    finally:
        (lab.worlds.directory / "twobeacons.json").unlink()


def test_typed_numbers_are_applied_once_on_commit(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    rebuilt: list[int] = []
    original = tab.session._rebuild

    def counting(kind: str) -> None:
        if kind == "pf":
            rebuilt.append(tab.session.slots["pf"].particles)
        original(kind)

    tab.session._rebuild = counting  # type: ignore[method-assign]
    notices = len(tab.notices)
    type_into(browser, controls.slots["pf"].particles, [2, 20, 200, 2000])
    assert tab.session.slots["pf"].particles == 200  # nothing applied while typing
    tracks = tab.session.tracks

    def built() -> bool:
        with tab.session.lock:  # the settled value is applied on a timer thread
            return "pf" in tracks and tracks["pf"].filter.num_particles == 2000

    assert wait_for(built, timeout=SETTLE_S + 5)
    assert not controls.settler.pending
    assert rebuilt == [2000], rebuilt  # one rebuild, for the committed value only
    assert len(tab.notices) == notices, tab.notices[notices:]  # no "2 is outside 10..2000"
    assert tab.session.slots["pf"].particles == 2000


def test_a_refused_speed_keeps_and_shows_the_last_good_one(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.speed.value = 12.0
    assert tab.player.speed == 12.0
    type_into(browser, controls.speed, [0.0])
    assert wait_for(lambda: not controls.settler.pending, timeout=SETTLE_S + 3)
    assert wait_for(lambda: "speed" in last_notice(tab), timeout=2)
    # The refusal is notified inside the callback, which shows the good value again (sync)
    # before it lets the session's lock go: read the widget after that, not in between.
    with tab.session.lock:
        assert tab.player.speed == 12.0 and controls.speed.value == 12.0


def test_training_numbers_are_refused_as_typed(lab: Lab, browser: Browser) -> None:
    tab, panel = browser.tab, browser.tab.training
    jobs = len(lab.jobs.jobs())
    for field, bad, words in (
        (panel.epochs, "0", "Epochs must be between 1"),
        (panel.epochs, "2.5", "Epochs must be a whole number"),
        (panel.epochs, "many", "Epochs must be a number"),
        (panel.train_size, "-4", "Train trajectories must be between 1"),
    ):
        good = field.value
        field.value = bad
        panel.start.value = True
        assert words in last_notice(tab), (bad, last_notice(tab))
        assert field.value == good  # the last good value is back in the field
    assert len(lab.jobs.jobs()) == jobs  # no job started
    assert panel.model.options[0] == "mePFRNN"  # the model's name, not its kind


def test_names_are_one_form_everywhere(browser: Browser) -> None:
    tab = browser.tab
    failures = next(p for p in tab.panels if type(p).__name__ == "FailuresPanel")
    assert "PF (200)" in failures.filter.options
    assert "PF (200)" in tab.controls.numbers.content
    from mepfrnn.lab.training import TrainingJob, TrainRequest

    request = TrainRequest.parse(
        world="world10", model="mepfrnn", epochs=1, train_size=4, val_size=4
    )
    job = TrainingJob(
        id=7,
        request=request,
        out_dir=Path("x"),
        stdout_path=Path("y"),
        stderr_path=Path("z"),
        process=None,
    )
    assert job.label == "#7 mePFRNN on world10" and job.budget == "1 epoch"
    assert np.isfinite(tab.session.tracks["pf"].error(1))


# --- features ---------------------------------------------------------------------------------


def test_the_legend_lists_what_is_drawn(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    legend = controls.legend.content
    for words in ("true pose", "PF (200)", "MKF (50)", "mePFRNN", "beacon", "obstacle"):
        assert words in legend, words
    assert "particle <b>size</b>" in legend and "<b>shade</b>" in legend
    assert "rgb(230, 126, 34)" in legend  # PF's own colour
    ghosts = next(p for p in tab.panels if type(p).__name__ == "SymmetryPanel").ghosts
    ghosts.value = True
    assert "<b>twin</b>" in controls.legend.content
    ghosts.value = False
    assert "<b>twin</b>" not in controls.legend.content
    controls.slots["pf"].toggle.value = False
    assert "PF (200)" not in controls.legend.content and "MKF (50)" in controls.legend.content
    controls.slots["pf"].toggle.value = True


def test_the_measurement_is_drawn_with_its_noisy_ranges(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    for t in (1, 7):
        controls.time.value = t
        lines = node(tab, "/measurement/lines").points  # (k, 2, 3)
        truth, world = s.trajectory.states[t - 1], s.world
        assert len(lines) == s.sim.num_beacons
        np.testing.assert_allclose(lines[:, 0, :2], np.tile(truth[:2], (len(lines), 1)), atol=1e-5)
        # The far ends are the k nearest beacons, nearest first.
        distances = np.linalg.norm(world.beacon_array - truth[:2], axis=1)
        nearest = world.beacon_array[np.argsort(distances)[: len(lines)]]
        np.testing.assert_allclose(lines[:, 1, :2], nearest, atol=1e-5)
        ranges = s.trajectory.measurements[0, t - 1].numpy()
        labels = [node(tab, f"/measurement/ranges/{i}").text for i in range(len(lines))]
        assert labels == [f"{r:.2f}" for r in ranges]
    assert "<b>measurement</b>" in controls.legend.content
    controls.show_measurement.value = False
    assert tab.client.scene.get_handle_by_name("/measurement/lines") is None
    assert "<b>measurement</b>" not in controls.legend.content
    controls.show_measurement.value = True
    assert tab.client.scene.get_handle_by_name("/measurement/lines") is not None


def test_the_likelihood_heat_map_lights_up_the_truth(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    assert tab.client.scene.get_handle_by_name("/heat") is None  # off by default
    controls.show_heatmap.value = True
    controls.time.value = 12
    world, truth = tab.session.world, tab.session.trajectory.states[11]
    image = np.asarray(node(tab, "/heat").image)
    per_cell = image.shape[0] // world.height
    assert image.shape == (world.height * per_cell, world.width * per_cell, 4)
    row = image.shape[0] - 1 - int(truth[1] * per_cell)  # image rows run top-down
    alpha = image[..., 3].astype(float)
    assert alpha[row, int(truth[0] * per_cell)] >= 0.7 * alpha.max()
    assert (alpha < 0.1 * alpha.max()).mean() > 0.5  # most of the map is dark
    controls.show_heatmap.value = False
    assert tab.client.scene.get_handle_by_name("/heat") is None


def drawn_cloud(tab, kind: str) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    cloud = node(tab, f"/filters/{kind}/cloud")
    return np.array(cloud.batched_positions)[:, :2], np.array(cloud.batched_colors, dtype=float)


def test_phase_stepping_shows_predict_weight_and_resample(browser: Browser) -> None:
    from mepfrnn.lab.controls import FORWARD

    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    controls.phases.value = True
    assert s.phase == "weight" and s.time == 1
    seen = []
    for _ in range(4):
        controls.stepper.value = FORWARD
        seen.append((s.time, s.phase))
    assert seen == [(1, "resample"), (2, "predict"), (2, "weight"), (2, "resample")]
    track = s.tracks["pf"]
    particles, weights = track.particles, track.weights
    # resample (step 2): copies of step 2's particles, chosen by weight, all in one shade.
    positions, shade = drawn_cloud(tab, "pf")
    ancestors = track.ancestors[2]
    assert (ancestors >= 0).all()
    np.testing.assert_allclose(positions, particles[1][ancestors, :2], atol=1e-5)
    assert np.ptp(shade, axis=0).max() == 0
    heavy = np.argsort(weights[1])[-5:]
    assert np.isin(heavy, ancestors).any()  # the heaviest survive ...
    assert len(np.unique(ancestors)) < len(ancestors)  # ... as copies, and some die
    assert "resample" in controls.phase_info.content
    # predict (step 3): those copies moved by the motion (plus a little noise), weights equal.
    controls.stepper.value = FORWARD
    positions, shade = drawn_cloud(tab, "pf")
    motion = s.trajectory.motions[0, 2, :2].numpy()
    assert np.abs(positions - (particles[1][ancestors, :2] + motion)).max() < 0.25
    assert np.ptp(shade, axis=0).max() == 0
    # weight (step 3): the filter's recorded cloud after the measurement.
    controls.stepper.value = FORWARD
    positions, shade = drawn_cloud(tab, "pf")
    np.testing.assert_allclose(positions, particles[2][:, :2], atol=1e-5)
    assert np.ptp(shade, axis=0).max() > 10
    assert f"ESS <b>{track.ess[2]:.0f}</b>" in controls.weight_table.content
    # Back goes through the phases too; off shows whole steps again.
    controls.stepper.value = "◀ Back"
    assert (s.time, s.phase) == (3, "predict")
    controls.phases.value = False
    assert s.phase is None and s.time == 3


def test_resampling_scheme_and_ess_threshold_are_controls(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    controls.resampling["pf"].value = "systematic"
    controls.ess_threshold["pf"].value = 0.3
    assert s.slots["pf"].resampling == "systematic" and s.slots["pf"].ess_threshold == 0.3
    filt = s.tracks["pf"].filter
    assert filt.config.resampling == "systematic" and filt.config.ess_threshold == 0.3
    controls.time.value = 40
    track = s.tracks["pf"]
    done = [track.resampled(t) for t in range(1, 39)]
    # Resampled exactly where the ESS after the step fell below 30% of K.
    expected = [bool(track.ess[t - 1] < 0.3 * 200) for t in range(1, 39)]
    assert done == expected and not all(done)
    # The ESS plot shows ESS / K of every particle filter, on a fixed 0..1 axis.
    plot = controls.ess_plot.handle
    clouds = [k for k, t in s.tracks.items() if t.particles is not None]
    assert plot is not None and len(plot.data) == 1 + len(clouds)
    np.testing.assert_allclose(plot.data[1 + clouds.index("pf")], track.ess[:40] / 200)
    assert plot.scales["y"]["range"] == (0.0, 1.0)
    kept = next(t for t in range(1, 39) if not done[t - 1])
    controls.phases.value = True
    controls.time.value = kept
    while s.phase != "resample":
        controls.stepper.value = "Forward ▶"
    assert "Not resampled" in controls.phase_info.content
    positions, _ = drawn_cloud(tab, "pf")
    np.testing.assert_allclose(positions, track.particles[kept - 1][:, :2], atol=1e-5)
    controls.phases.value = False
    controls.ess_threshold["pf"].value = 1.0  # every step again
    assert s.slots["pf"].ess_threshold is None


def test_kidnapping_teleports_the_truth_and_the_filters_keep_running(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    controls.time.value = 10
    before = s.trajectory
    estimates = {k: t.estimates[:10].copy() for k, t in s.tracks.items()}
    controls.kidnap.value = True
    after = s.trajectory
    assert s.time == 11 and after.kidnaps == (11,)
    np.testing.assert_array_equal(after.states[:10], before.states[:10])
    jump = np.linalg.norm(after.states[10, :2] - after.states[9, :2])
    assert jump > 2.5  # teleported ...
    told = float(np.linalg.norm(after.motions[0, 10, :2].numpy()))
    assert told <= s.sim.speed + s.sim.speed_noise + 1e-5  # ... but the motion does not say so
    assert set(s.tracks) == set(estimates)  # every filter keeps running
    for kind, track in s.tracks.items():
        np.testing.assert_array_equal(track.estimates[:10], estimates[kind])
        assert track.horizon >= 11 and track.trajectory is after
    np.testing.assert_allclose(
        node(tab, "/truth/pose").position[:2], after.states[10, :2], atol=1e-5
    )
    assert "Kidnapped" in tab.notices[-1].title
    controls.time.value = s.steps
    controls.kidnap.value = True  # nothing follows the last step
    assert "last step" in last_notice(tab)


def test_driving_by_hand_moves_the_truth_step_by_step(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    controls.time.value = 5
    tracks = dict(s.tracks)
    for label, turn in (("↑ Ahead", 0.0), ("↶ Left", 30.0), ("↷ Right", -30.0)):
        t = s.time
        pose = s.trajectory.states[t - 1].copy()
        controls.drive.value = label
        assert s.time == t + 1 and s.driving
        new = s.trajectory.states[t]
        step = np.linalg.norm(new[:2] - pose[:2])
        heading = np.degrees(np.angle(np.exp(1j * (new[2] - pose[2]))))
        assert abs(heading - turn) < 1e-3, (label, heading)
        assert step == pytest.approx(s.sim.speed, abs=1e-5) or step < 1e-6  # moved or bumped
        np.testing.assert_allclose(
            s.trajectory.motions[0, t, :2].numpy(), new[:2] - pose[:2], atol=1e-5
        )
    # The filters followed step by step (no rebuild, no replay) and nothing ran ahead.
    assert all(s.tracks[k] is tracks[k] for k in tracks)
    assert all(track.horizon == s.time for track in s.tracks.values())
    assert not s.prefetch()
    controls.seed.value = "3"
    controls.new.value = True  # a new trajectory ends driving
    assert not s.driving


def test_paths_clouds_and_estimates_hide_separately_and_trails_shorten(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.time.value = 30
    assert node(tab, "/filters/pf/path").visible and node(tab, "/filters/pf/estimate").visible
    controls.show_clouds.value = False
    assert tab.client.scene.get_handle_by_name("/filters/pf/cloud") is None
    assert node(tab, "/filters/pf/path").visible  # the others stay
    assert "particle <b>size</b>" not in controls.legend.content
    controls.show_paths.value = False
    assert not node(tab, "/filters/pf/path").visible
    assert node(tab, "/filters/pf/estimate").visible
    controls.show_estimates.value = False
    assert not node(tab, "/filters/pf/estimate").visible
    for handle in (controls.show_clouds, controls.show_paths, controls.show_estimates):
        handle.value = True
    assert node(tab, "/filters/pf/cloud") is not None and node(tab, "/filters/pf/path").visible
    assert len(node(tab, "/truth/path").points) == 30  # the start and 30 steps: 30 segments
    controls.trail.value = 10
    assert len(node(tab, "/truth/path").points) == 10
    assert len(node(tab, "/filters/pf/path").points) == 10
    np.testing.assert_allclose(
        node(tab, "/truth/path").points[-1, 1, :2], tab.session.trajectory.states[29, :2], atol=1e-5
    )
    controls.trail.value = 0
    assert len(node(tab, "/truth/path").points) == 30


def test_the_error_plot_has_labels_a_now_marker_and_a_stable_range(browser: Browser) -> None:
    from mepfrnn.lab.plots import TrainingPlot, nice_ceiling

    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    controls.time.value = s.steps  # the whole run recorded
    top = controls.plot.handle.scales["y"]["range"]
    for t in (50, 7):
        controls.time.value = t
        plot = controls.plot.handle
        assert plot.scales["y"]["range"] == top  # the same axis while scrubbing
        x, now = plot.data[0], plot.data[-1]
        assert x[-1] == x[-2] == t and (now[-2], now[-1]) == (0.0, top[1])
        assert np.isnan(now[:-2]).all()
        assert [a["label"] for a in plot.axes] == ["step", "xy error (world units)"]
    largest = max(float(np.sqrt(tr.sq_errors.max())) for tr in s.tracks.values())
    assert top == (0.0, nice_ceiling(largest)) and top[1] >= largest
    assert [nice_ceiling(v) for v in (0.3, 1.0, 3.1, 7.0, 42.0)] == [0.5, 1.0, 5.0, 10.0, 50.0]
    # The training plot: loss and validation MSE_c on their own axes, whole-number epochs.
    chart = TrainingPlot(tab.client.gui, tab.training.follow_folder, order=99.0, height=100)
    chart.update(np.array([1.0, 2.0]), np.array([0.5, 0.4]), np.array([30.0, 20.0]), "job")
    assert [series.get("scale") for series in chart.handle.series[1:]] == ["loss", "mse"]
    assert chart.handle.axes[0]["incrs"][0] == 1.0
    assert {a.get("scale") for a in chart.handle.axes[1:]} == {"loss", "mse"}
    chart.remove()


def test_simulation_sliders_start_a_new_trajectory_with_them(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    s = tab.session
    seed = s.trajectory.seed
    controls.length.value = 40
    assert s.sim.steps == 40 and s.trajectory.steps == 40 and s.trajectory.seed == seed
    assert controls.time.max == 40 and all(t.trajectory is s.trajectory for t in s.tracks.values())
    controls.range_noise.value = 0.5
    noise = s.trajectory.measurements[0].numpy() - np.stack(
        [
            np.sort(np.linalg.norm(s.world.beacon_array - p[:2], axis=1))[:5]
            for p in s.trajectory.states
        ]
    )
    assert s.sim.measurement_noise == 0.5 and np.abs(noise).max() <= 0.5 + 1e-4
    assert np.abs(noise).max() > 0.3  # wider than the paper's 0.1
    controls.motion_noise.value = 0.0  # no engine or heading noise: a straight, even walk
    steps = np.linalg.norm(np.diff(s.trajectory.states[:, :2], axis=0), axis=1)
    assert s.sim.speed_noise == 0.0 and s.sim.heading_noise == 0.0
    assert np.allclose(steps[steps > 1e-6], s.sim.speed, atol=1e-4)
    controls.motion_noise.value = 1.0
    controls.range_noise.value = 0.1
    controls.length.value = 100
    assert s.sim == type(s.sim)()  # back to the paper's


def test_a_pf_with_100000_particles_runs_and_draws(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.slots["pf"].particles.value = 100_000
    assert tab.session.slots["pf"].particles == 100_000, tab.notices[-1:]
    controls.time.value = 3
    track = tab.session.tracks["pf"]
    assert track.particles is not None and track.particles.shape[1] == 100_000
    # The scene draws every 20th particle (5 000): the same shape at a 20th of the cost.
    drawn = node(tab, "/filters/pf/cloud").batched_positions
    assert len(drawn) == MAX_DRAWN_PARTICLES == 5000
    np.testing.assert_allclose(drawn[:, :2], track.particles[2, ::20, :2], atol=1e-5)
    assert "PF (100000)" in controls.numbers.content
    controls.slots["pf"].particles.value = 200


def test_the_camera_follows_the_robot(browser: Browser, monkeypatch: pytest.MonkeyPatch) -> None:
    import mepfrnn.lab.tab as tab_module

    followed: list[np.ndarray] = []
    original = tab_module.follow_camera
    monkeypatch.setattr(
        tab_module,
        "follow_camera",
        lambda client, pose: (followed.append(np.array(pose)), original(client, pose)),
    )
    tab, controls = browser.tab, browser.tab.controls
    controls.follow.value = True
    for t in (5, 20):
        controls.time.value = t
        np.testing.assert_allclose(followed[-1], tab.session.trajectory.states[t - 1])
    controls.follow.value = False
    count = len(followed)
    controls.time.value = 40
    assert len(followed) == count  # off: the camera stays where the user put it


def test_the_run_exports_as_csv(browser: Browser) -> None:
    import csv
    import io

    tab = browser.tab
    s = tab.session
    text = tab.export.send_csv()
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0][0].startswith(f"# world {s.world.name}, seed {s.trajectory.seed}")
    header, body = rows[1], rows[2:]
    assert header[:4] == ["step", "true_x", "true_y", "true_heading"]
    assert len(body) == s.steps and body[-1][0] == str(s.steps)
    values = np.array(body, dtype=float)
    np.testing.assert_allclose(values[:, 1:4], s.trajectory.states, atol=1e-5)
    for track in s.tracks.values():
        name = track.label.replace(" ", "")
        column = header.index(f"{name}_x")
        np.testing.assert_allclose(values[:, column : column + 3], track.estimates, atol=1e-5)
        np.testing.assert_allclose(
            values[:, header.index(f"{name}_error")], track.errors(s.steps), atol=1e-5
        )
