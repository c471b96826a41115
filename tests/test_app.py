"""The viser lab in-process: a real server on a free 127.0.0.1 port, a headless websocket client
per browser tab, GUI handles driven from Python and the scene read back from the tab's handles.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import urllib.request
import weakref
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from lab_client import (
    Browser,
    HeadlessClient,
    open_tab,
    running_lab,
    untrained_checkpoint,
    wait_for,
)
from viser import GuiEvent, UploadedFile
from viser._scene_handles import SceneClickEvent

from mepfrnn.lab.controls import BACK, FORWARD, NO_CHECKPOINT, NO_NATIVE
from mepfrnn.lab.icons import lab_icons, warm_icons
from mepfrnn.lab.panels import _PANELS, Panel
from mepfrnn.lab.server import Lab
from mepfrnn.lab.session import Frame
from mepfrnn.lab.tab import Tab
from mepfrnn.lab.training import JobState
from mepfrnn.world import get_world

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """One lab for the module: private copies of the worlds, untrained checkpoints for
    world10 (mePFRNN fits any world, PFRNN only world10)."""
    root = tmp_path_factory.mktemp("lab")
    world10 = get_world("world10")
    untrained_checkpoint(root / "checkpoints" / "mepfrnn-untrained", "mepfrnn", world10)
    untrained_checkpoint(root / "checkpoints" / "pfrnn-untrained", "pfrnn", world10)
    with running_lab(root) as lab:
        yield lab


def node(tab: Tab, name: str):  # type: ignore[no-untyped-def]
    handle = tab.client.scene.get_handle_by_name(name)
    assert handle is not None, f"no scene node {name}"
    return handle


def names(tab: Tab) -> set[str]:
    return set(tab.client.scene._handle_from_node_name)


def snapshot(tab: Tab) -> dict[str, np.ndarray | str]:
    """What the tab shows now: truth pose, paths, every cloud, the numbers table."""
    shot: dict[str, np.ndarray | str] = {
        "truth": np.array(node(tab, "/truth/pose").position),
        "truth_path": np.array(node(tab, "/truth/path").points),
        "numbers": tab.controls.numbers.content,
    }
    for kind in tab.session.tracks:
        shot[f"{kind}/estimate"] = np.array(node(tab, f"/filters/{kind}/estimate").position)
        shot[f"{kind}/path"] = np.array(node(tab, f"/filters/{kind}/path").points)
        cloud = tab.client.scene.get_handle_by_name(f"/filters/{kind}/cloud")
        if cloud is not None:
            shot[f"{kind}/cloud"] = np.array(cloud.batched_positions)
            shot[f"{kind}/shade"] = np.array(cloud.batched_colors)
    return shot


def upload(tab: Tab, name: str, content: bytes) -> None:
    """What viser does when a browser finishes an upload: set the value, run the callbacks."""
    handle = tab.controls.upload
    handle._impl.value = UploadedFile(name, content)
    for callback in handle._impl.update_cb:
        callback(GuiEvent(client=tab.client, client_id=tab.client.client_id, target=handle))


def last_notice(tab: Tab) -> str:
    assert tab.notices, "no notification was shown"
    return f"{tab.notices[-1].title}: {tab.notices[-1].body}"


# --- scene ----------------------------------------------------------------------------------


def test_world_is_drawn_as_few_batched_nodes(browser: Browser) -> None:
    tab = browser.tab
    world = tab.session.world
    assert world is not None and world.name == "world10"
    present = names(tab)
    for name in (
        "/world/floor",
        "/world/obstacles",
        "/world/beacons",
        "/world/border",
        "/truth/path",
        "/truth/pose",
    ):
        assert name in present
    # Obstacles are one mesh and beacons one batch, never a node per cell or beacon.
    assert len([n for n in present if n.startswith("/world/")]) <= 6
    obstacles = node(tab, "/world/obstacles")
    iy, ix = np.nonzero(world.blocked)
    assert obstacles.vertices[:, 0].max() == pytest.approx(ix.max() + 1)
    assert obstacles.vertices[:, 1].min() == pytest.approx(iy.min())
    assert len(node(tab, "/world/beacons").batched_positions) == len(world.beacons)
    # Classical filters are on by default, each with a cloud, a marker and a path.
    assert {"pf", "mkf"} <= set(tab.session.tracks)
    for kind in tab.session.tracks:
        for part in ("cloud", "estimate", "path"):
            assert f"/filters/{kind}/{part}" in present
    pf_cloud = node(tab, "/filters/pf/cloud")
    assert len(pf_cloud.batched_positions) == tab.session.slots["pf"].particles


def test_stepping_moves_truth_estimates_and_clouds(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.slots["mepfrnn"].toggle.value = True  # the untrained checkpoint: a latent cloud
    assert "mepfrnn" in tab.session.tracks, tab.notices
    before = snapshot(tab)
    assert "mepfrnn/cloud" in before
    for _ in range(5):
        controls.stepper.value = FORWARD
    assert tab.session.time == 6 and controls.time.value == 6
    after = snapshot(tab)
    assert not np.allclose(before["truth"], after["truth"])
    assert len(after["truth_path"]) == len(before["truth_path"]) + 5
    for kind in ("pf", "mkf", "mepfrnn"):
        assert not np.allclose(before[f"{kind}/cloud"], after[f"{kind}/cloud"]), kind
        assert len(after[f"{kind}/path"]) == 5  # 6 estimates joined by 5 segments
    # Live numbers and the error plot follow: one row and one series per filter, t points.
    plot = controls.plot.handle
    # x, one series per filter, and the "now" marker; the shown step appears twice on x
    # (the marker's vertical segment), so each series has t + 1 points.
    assert plot is not None and len(plot.data) == len(tab.session.tracks) + 2
    assert all(len(series) == 7 for series in plot.data)
    assert "step <b>6</b>" in controls.numbers.content
    for track in tab.session.tracks.values():
        assert f"{track.running_mse(6):.3f}" in controls.numbers.content
    controls.stepper.value = BACK
    assert tab.session.time == 5


def test_scrubbing_back_restores_without_recomputing(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.time.value = 4
    early = snapshot(tab)
    controls.time.value = 60
    assert tab.session.time == 60
    late = snapshot(tab)
    assert not np.allclose(early["truth"], late["truth"])
    calls = 0
    for track in tab.session.tracks.values():
        original = track.filter.step

        def counting(*args, _original=original, **kwargs):  # type: ignore[no-untyped-def]
            nonlocal calls
            calls += 1
            return _original(*args, **kwargs)

        track.filter.step = counting  # type: ignore[method-assign]
    controls.time.value = 4
    restored = snapshot(tab)
    assert calls == 0, "scrubbing back re-ran a filter"
    assert restored.keys() == early.keys()
    for key, value in early.items():
        if isinstance(value, str):
            assert restored[key] == value, key
        else:
            np.testing.assert_allclose(restored[key], value, err_msg=key)


def test_switching_worlds_clears_the_old_one(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.slots["pfrnn"].toggle.value = True  # world-specific: fits world10 only
    controls.slots["mepfrnn"].toggle.value = True  # sees no map: fits any world
    assert {"pfrnn", "mepfrnn"} <= set(tab.session.tracks)
    controls.world.value = "world27"
    world = tab.session.world
    assert world is not None and world.name == "world27"
    assert node(tab, "/world/obstacles").vertices[:, 0].max() == pytest.approx(
        np.nonzero(world.blocked)[1].max() + 1
    )
    assert node(tab, "/world/floor").vertices[:, 0].max() == pytest.approx(27)
    assert len(node(tab, "/world/beacons").batched_positions) == len(world.beacons)
    assert "pfrnn" not in tab.session.tracks and "/filters/pfrnn/cloud" not in names(tab)
    assert controls.slots["pfrnn"].checkpoint.value == NO_CHECKPOINT
    assert not controls.slots["pfrnn"].toggle.value
    assert any("PFRNN switched off" in n.body for n in tab.notices), tab.notices
    # The mePFRNN fits any map but was trained on world10: off until chosen explicitly.
    assert "mepfrnn" not in tab.session.tracks
    assert any("mePFRNN switched off" in n.body for n in tab.notices), tab.notices
    menu = controls.slots["mepfrnn"].checkpoint
    assert menu.value == NO_NATIVE and menu.options[0] == NO_NATIVE
    assert all("trained on world10" in label for label in menu.options[1:])
    # Everything shown is in the new world.
    truth = node(tab, "/truth/pose").position
    assert 0 <= truth[0] <= 27 and 0 <= truth[1] <= 27
    assert tab.session.time == 1 and controls.time.value == 1


def test_new_trajectory_from_seed_and_from_a_map_click(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.seed.value = "7"
    controls.new.value = True
    assert tab.session.trajectory is not None and tab.session.trajectory.seed == 7
    first = tab.session.trajectory.start.copy()
    controls.seed.value = "7"
    controls.new.value = True
    np.testing.assert_allclose(tab.session.trajectory.start, first)  # same seed, same run
    controls.random.value = True
    assert controls.seed.value == str(tab.session.trajectory.seed)

    controls.pick.value = True  # arm the map click
    world = tab.session.world
    assert world is not None
    iy, ix = np.argwhere(~world.blocked)[0]
    target = (ix + 0.5, iy + 0.5)
    click = SceneClickEvent(
        client=tab.client,
        client_id=tab.client.client_id,
        ray_origin=(target[0], target[1] - 1.0, 10.0),
        ray_direction=(0.0, 0.1, -1.0),
        screen_pos=(0.5, 0.5),
        modifier=None,
    )
    controls._on_map_click(click)
    np.testing.assert_allclose(tab.session.trajectory.start[:2], target, atol=1e-6)


def test_nonsense_values_notify_and_the_server_keeps_serving(lab: Lab, browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    seed_before = tab.session.trajectory.seed
    for bad in ("", "  ", "abc", "-3", "1.5"):
        controls.seed.value = bad
        controls.new.value = True
        assert "seed" in last_notice(tab).lower()
    assert tab.session.trajectory.seed == seed_before
    pf = controls.slots["pf"].particles
    pf.value = -5
    assert "particle count" in last_notice(tab)
    assert tab.session.slots["pf"].particles == 200 and pf.value == 200
    controls.speed.value = 0.0
    assert "speed" in last_notice(tab)
    # A neural filter without a checkpoint for this world.
    controls.world.value = "labyrinth"
    controls.slots["heavygru"].toggle.value = True
    assert "checkpoint" in last_notice(tab) and "heavygru" not in tab.session.tracks
    assert controls.slots["heavygru"].toggle.value is False
    # A world file that fails validation, uploaded ...
    bad_world = {
        "name": "broken",
        "width": 3,
        "height": 2,
        "grid": ["...", ".."],
        "beacons": [[1, 1]],
    }
    upload(tab, "broken.json", json.dumps(bad_world).encode())
    assert "broken.json" in last_notice(tab) and "grid" in last_notice(tab)
    assert not (lab.worlds.directory / "broken.json").exists()
    upload(tab, "x.json", b"\xff\xfe not json")
    assert "x.json" in last_notice(tab)
    # ... or dropped into the folder: every tab is told, the menu does not offer it.
    (lab.worlds.directory / "dropped.json").write_text(json.dumps(bad_world))
    try:
        assert wait_for(lambda: any("dropped.json" in n.body for n in tab.notices), timeout=5)
        assert "dropped" not in controls.world.options
    finally:
        (lab.worlds.directory / "dropped.json").unlink()
    # Still serving: stepping works and a new tab opens.
    controls.stepper.value = FORWARD
    assert tab.session.time == 2
    other = open_tab(lab)
    other.client.close()


def test_a_valid_uploaded_world_is_saved_and_shown(lab: Lab, browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    world = get_world("world10").model_copy(update={"name": "uploaded10"})
    target = lab.worlds.directory / "uploaded10.json"
    try:
        upload(tab, "uploaded10.json", world.to_json().encode())
        assert target.is_file()
        assert tab.session.world is not None and tab.session.world.name == "uploaded10"
        assert "uploaded10" in controls.world.options
        # Never overwritten.
        upload(tab, "uploaded10.json", world.to_json().encode())
        assert "already exists" in last_notice(tab)
    finally:
        target.unlink(missing_ok=True)


def test_tabs_are_independent(lab: Lab, browser: Browser) -> None:
    other = open_tab(lab)
    try:
        a, b = browser.tab, other.tab
        a.controls.time.value = 30
        a.controls.world.value = "world18"
        a.controls.slots["pf"].particles.value = 400
        assert b.session.time == 1 and b.session.world.name == "world10"
        assert b.session.slots["pf"].particles == 200
        assert len(node(b, "/filters/pf/cloud").batched_positions) == 200
        assert len(node(a, "/filters/pf/cloud").batched_positions) == 400
    finally:
        other.client.close()


def test_playback_advances_and_stops_at_the_end(browser: Browser) -> None:
    tab, controls = browser.tab, browser.tab.controls
    controls.speed.value = 60.0
    controls.time.value = tab.session.steps - 8
    controls.play.value = True
    assert controls.play.label == "Pause"
    assert wait_for(lambda: tab.session.time == tab.session.steps, timeout=10)
    assert wait_for(lambda: not tab.player.playing, timeout=2)
    assert controls.play.label == "Play"
    controls.play.value = True  # at the end, Play starts over
    assert wait_for(lambda: 1 < tab.session.time < tab.session.steps, timeout=5)
    controls.play.value = True
    assert not tab.player.playing


def test_extension_panels_get_frames_in_the_same_batch(lab: Lab) -> None:
    seen: list[int] = []

    class Probe(Panel):
        title = "Probe"

        def build(self) -> None:
            self.text = self.ctx.gui.add_markdown("probe")

        def on_frame(self, frame: Frame) -> None:
            seen.append(frame.t)
            self.ctx.scene.add_label(self.node("now"), f"t={frame.t}")

    _PANELS.append(Probe)
    try:
        b = open_tab(lab)
        try:
            b.tab.controls.time.value = 9
            assert seen and seen[-1] == 9
            assert b.tab.client.scene.get_handle_by_name("/ext/probe/now") is not None
        finally:
            b.client.close()
    finally:
        _PANELS.remove(Probe)


# --- closing tabs ---------------------------------------------------------------------------


def test_a_closed_tab_is_freed(lab: Lab) -> None:
    """Nothing keeps a tab alive once its browser left: the reclaimer collects it."""
    b = open_tab(lab)
    tab, client_id = weakref.ref(b.tab), b.tab.client.client_id
    b.tab.controls.stepper.value = FORWARD  # a step, so the tab has drawn and recorded some
    b.client.close()
    del b
    assert wait_for(lambda: client_id not in lab.tabs)
    assert wait_for(lambda: tab() is None, timeout=30), "the closed tab is still referenced"


def test_a_tab_whose_browser_left_while_it_was_built_is_closed(lab: Lab) -> None:
    """A browser that leaves before its tab is built (a reload during a slow start) must not
    leave a tab, its threads and its memory behind for good."""
    building, release, closed = threading.Event(), threading.Event(), threading.Event()

    class Slow(Panel):
        title = "Slow"

        def build(self) -> None:
            building.set()
            release.wait(30)

        def close(self) -> None:
            closed.set()

    before = set(lab.tabs)
    _PANELS.append(Slow)
    try:
        clients = set(lab.server.get_clients())
        client = HeadlessClient("127.0.0.1", lab.port)
        assert building.wait(30), "the tab was never built"
        ours = set(lab.server.get_clients()) - clients
        client.close()
        assert wait_for(lambda: not ours & set(lab.server.get_clients())), "still connected"
        release.set()
        assert closed.wait(15), "the tab of a browser that left was never closed"
        assert wait_for(lambda: set(lab.tabs) <= before)
    finally:
        release.set()
        _PANELS.remove(Slow)


# --- training -------------------------------------------------------------------------------


def test_a_training_job_runs_and_its_checkpoint_shows_up(lab: Lab, browser: Browser) -> None:
    tab, panel = browser.tab, browser.tab.training
    other = open_tab(lab)
    try:
        panel.model.value = "mePFRNN"
        panel.world.value = "world10"
        panel.epochs.value = 1
        panel.train_size.value = 16
        panel.val_size.value = 8
        before = {c.path for c in tab.session.checkpoint_choices("mepfrnn")}
        panel.start.value = True
        assert "Training started" in last_notice(tab), tab.notices
        job = lab.jobs.jobs()[-1]
        assert wait_for(lambda: job.state is not JobState.RUNNING, timeout=180), job
        assert job.state is JobState.DONE, job.error
        assert job.metrics and job.progress == 1.0
        after = {c.path for c in tab.session.checkpoint_choices("mepfrnn")}
        assert after - before == {job.out_dir}
        w = tab.controls.slots["mepfrnn"]
        assert wait_for(lambda: any(p == job.out_dir for p in w.paths.values()), timeout=5)
        assert wait_for(lambda: any("finished" in n.title for n in tab.notices), timeout=5)
        # Every tab lists the job; the checkpoint can be selected live.
        assert wait_for(lambda: job.label in other.tab.training.table.content, timeout=5)
        label = next(label for label, p in w.paths.items() if p == job.out_dir)
        w.checkpoint.value = label
        w.toggle.value = True
        assert tab.session.tracks["mepfrnn"].spec == str(job.out_dir)
        # A nonsense request is refused with a notification.
        panel.train_size.value = -4
        panel.start.value = True
        assert "Train trajectories" in last_notice(tab)
    finally:
        other.client.close()


def test_a_running_job_can_be_cancelled(lab: Lab, browser: Browser) -> None:
    panel = browser.tab.training
    panel.model.value = "mePFRNN"
    panel.budget.value = "minutes"
    panel.minutes.value = 10.0
    panel.train_size.value = 16
    panel.val_size.value = 8
    panel.start.value = True
    job = lab.jobs.jobs()[-1]
    assert job.state is JobState.RUNNING
    assert not panel.cancel.disabled
    panel.cancel.value = True
    assert wait_for(lambda: job.state is not JobState.RUNNING, timeout=60)
    assert job.state is JobState.CANCELLED
    assert wait_for(lambda: "cancelled" in panel.table.content, timeout=5)


def test_failed_job_reports_its_last_stderr_line(lab: Lab) -> None:
    from mepfrnn.lab.training import TrainRequest

    request = TrainRequest.parse(
        world="world10", model="no-such-model", epochs=1, train_size=4, val_size=4
    )
    job = lab.jobs.start(request)
    assert wait_for(lambda: job.state is not JobState.RUNNING, timeout=60)
    assert job.state is JobState.FAILED
    assert job.error and "no-such-model" in job.error


def test_jobs_started_in_the_same_second_get_their_own_folders(tmp_path: Path) -> None:
    """Run folders are created atomically when a job starts: two managers (two servers) sharing
    a checkpoints folder, starting jobs at once, never share one."""
    from mepfrnn.lab.training import JobManager, TrainRequest

    request = TrainRequest.parse(
        world="world10", model="mepfrnn", epochs=1, train_size=4, val_size=4
    )
    managers = [
        JobManager(tmp_path / "ckpt", tmp_path / "logs", python="/bin/true", max_running=9)
        for _ in range(2)
    ]
    jobs = [manager.start(request) for _ in range(3) for manager in managers]
    folders = {job.out_dir for job in jobs}
    assert len(folders) == len(jobs) and all(folder.is_dir() for folder in folders)


# --- the command ----------------------------------------------------------------------------


def test_serve_prints_the_url_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mepfrnn",
            "serve",
            "--port",
            "0",
            "--checkpoints",
            str(tmp_path / "ckpt"),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        assert process.stdout is not None
        while url is None and time.monotonic() < deadline:
            line = process.stdout.readline()
            if "mePFRNN lab: http://" in line:
                url = line.split("lab: ", 1)[1].split()[0]
        assert url and url.startswith("http://127.0.0.1:")
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "<html" in page.lower()
        process.send_signal(2)  # SIGINT, what Ctrl-C sends
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()


def test_serve_rejects_a_bad_port() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "mepfrnn", "serve", "--port", "-1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "port" in result.stderr and "Traceback" not in result.stderr


def test_checkpoints_trained_on_the_world_are_offered_first(tmp_path: Path) -> None:
    """A world-independent mePFRNN trained on a small world has a small validation MSE_c there;
    on another world the catalog still lists that world's own checkpoints first, each group
    best validation MSE_c first."""
    from mepfrnn.lab.catalog import CheckpointCatalog

    small, large = get_world("world10"), get_world("world18")
    made = {
        "small": (small, 0.5),
        "large-good": (large, 3.0),
        "large-bad": (large, 9.0),
    }
    for name, (world, mse) in made.items():
        directory = untrained_checkpoint(tmp_path / name, "mepfrnn", world)
        manifest_path = directory / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        manifest["best"]["val_mse_c"] = mse
        manifest_path.write_text(json.dumps(manifest))
    catalog = CheckpointCatalog(tmp_path)
    assert [c.path.name for c in catalog.for_world(large, "mepfrnn")] == [
        "large-good",
        "large-bad",
        "small",
    ]
    assert [c.path.name for c in catalog.for_world(small, "mepfrnn")] == [
        "small",
        "large-good",
        "large-bad",
    ]


def test_drawn_estimates_are_the_current_steps(browser: Browser) -> None:
    """At every shown step the drawn marker of each filter is that step's estimate: its
    distance to the drawn true pose is the xy error the numbers table reports (a marker one
    step late fails this), and the PF's marker is its own estimate at that step."""
    tab = browser.tab
    for t in (5, 6, 30):
        tab.controls.time.value = t
        frame = tab.session.frame()
        assert frame.t == t
        truth = np.array(tab.scene._truth_marker.frame.position[:2])
        assert np.allclose(truth, frame.true_pose[:2], atol=1e-5)
        for f in frame.filters:
            drawn = np.array(tab.scene._filters[f.slot].marker.frame.position[:2])
            assert np.allclose(drawn, tab.session.tracks[f.slot].estimates[t - 1][:2], atol=1e-5)
            assert abs(float(np.linalg.norm(drawn - truth)) - f.error) < 1e-4, (f.slot, t)


def test_counts_use_the_right_noun_form() -> None:
    from mepfrnn.lab.symmetry_panel import _twin_text
    from mepfrnn.text import counted

    assert [counted(n, "epoch") for n in (0, 1, 2)] == ["0 epochs", "1 epoch", "2 epochs"]
    assert counted(1, "symmetry") == "1 symmetry" and counted(4, "symmetry") == "4 symmetries"
    text = _twin_text(["identity"], ["exact"], 1)
    assert "**1** twin of" in text and "(1 symmetry)" in text


def test_the_server_warms_up_icons_tables_and_one_thread(lab: Lab) -> None:
    # Names in both forms are found (``Icon.PLAYER_PLAY`` in code, ``icon = "BUG"`` in a
    # panel class), every one is a real viser icon, and the warm-up has finished.
    names = lab_icons()
    assert {"PLAYER_PLAY", "CHART_LINE", "BUG", "PENCIL"} <= names
    assert warm_icons() == len(names)
    assert lab.warm.wait(60)
    assert torch.get_num_threads() == 1  # a lab step is a batch of one
