"""The lab server: one viser server, shared catalogs and training jobs, one :class:`Tab` per
connected browser tab.

Shared state (world and checkpoint catalogs, the job manager) lives in :class:`Lab`; a monitor
thread polls jobs and the two folders twice a second and tells every tab what changed, so a
world file dropped into ``worlds/`` or a checkpoint written by a job shows up at once.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import weakref

import torch
import viser

from mepfrnn.errors import MepfrnnError
from mepfrnn.lab.catalog import CheckpointCatalog, WorldCatalog
from mepfrnn.lab.config import LabConfig
from mepfrnn.lab.filters import default_slots
from mepfrnn.lab.icons import warm_icons
from mepfrnn.lab.panels import panel_classes
from mepfrnn.lab.scene import configure_lighting, top_down_pose
from mepfrnn.lab.tab import Tab
from mepfrnn.lab.training import JobManager, JobState, TrainingJob
from mepfrnn.memory import release_free_memory
from mepfrnn.specs import build_filter
from mepfrnn.symmetry import world_symmetries

log = logging.getLogger(__name__)

#: Seconds between the collections that free closed tabs and hand their memory back, and how
#: many rounds to wait for a closed tab to become unreachable before reporting it as leaked.
RECLAIM_DELAY_S = 2.0
RECLAIM_ROUNDS = 30


class Reclaimer:
    """Frees closed tabs and hands their memory back to the system.

    A tab is a web of cycles (handles, callbacks) that only the cycle collector frees, and it
    stays reachable for a while after it closed: its threads finish their last step, and GUI
    events its browser sent before leaving may still wait in viser's thread pool (each holds
    the tab; a closed tab ignores them). So every ``RECLAIM_DELAY_S`` this collects and trims
    (``malloc_trim``) until every closed tab it watches is gone; one still reachable after
    ``RECLAIM_ROUNDS`` rounds is logged as a leak."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._closed: list[tuple[weakref.ref[Tab], int]] = []  # (tab, client id)
        self._rounds = 0
        self._timer: threading.Timer | None = None

    @property
    def pending(self) -> int:
        """Closed tabs not freed yet."""
        with self._lock:
            return sum(1 for ref, _ in self._closed if ref() is not None)

    def add(self, tab: Tab) -> None:
        with self._lock:
            self._closed.append((weakref.ref(tab), tab.client.client_id))
            self._rounds = 0
            if self._timer is None:
                self._schedule()

    def _schedule(self) -> None:  # under self._lock
        self._timer = threading.Timer(RECLAIM_DELAY_S, self._run)
        self._timer.daemon = True
        self._timer.start()

    def _run(self) -> None:
        gc.collect()
        release_free_memory()
        with self._lock:
            self._closed = [(ref, cid) for ref, cid in self._closed if ref() is not None]
            self._rounds += 1
            leaked = self._closed if self._rounds >= RECLAIM_ROUNDS else []
            if leaked:
                self._closed = []
            if self._closed:
                self._schedule()
            else:
                self._timer = None
        for _, cid in leaked:
            log.warning("the tab of client %s is still referenced after it closed", cid)

    def cancel(self) -> None:
        with self._lock:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = None


class Lab:
    """The running lab: viser server, shared catalogs and jobs, and the open tabs."""

    def __init__(self, config: LabConfig | None = None) -> None:
        self.config = config or LabConfig()
        # Every lab step is a batch of one: a second torch thread has nothing to share and
        # only spins against the browser and training jobs on the same cores (20 steps of
        # all filters took 7.7 s with 2 threads, 1.2 s with 1; docs/app.md).
        torch.set_num_threads(1)
        if not self.config.worlds_dir.is_dir() and not self.config.read_only_worlds:
            raise MepfrnnError(f"worlds folder not found: {self.config.worlds_dir}")
        self.worlds = WorldCatalog(
            self.config.worlds_dir,
            min_beacons=self.config.sim.num_beacons,
            read_only=self.config.read_only_worlds,
        )
        if not self.worlds.names():
            raise MepfrnnError(f"no valid world file in {self.config.worlds_dir}")
        self.checkpoints = CheckpointCatalog(
            self.config.checkpoints_dir, read_only=self.config.read_only_checkpoints
        )
        self.jobs = JobManager(
            self.config.checkpoints_dir,
            self.config.logs_dir,
            data_dir=self.config.data_dir,
            max_running=self.config.max_jobs,
        )
        self.tabs: dict[int, Tab] = {}
        self._tabs_lock = threading.Lock()
        self._opening: set[int] = set()  # clients whose tab is being built
        self._left: set[int] = set()  # ... of those, the ones whose browser already left
        self.reclaimer = Reclaimer()
        self._stop = threading.Event()
        self._known_world_errors = dict(self.worlds.errors())
        self._known_checkpoint_errors = dict(self.checkpoints.errors())
        self._seen_versions = (self.worlds.version, self.checkpoints.version)
        self.server = viser.ViserServer(
            host=self.config.host,
            port=self.config.port,
            label="mePFRNN lab",
            verbose=self.config.verbose,
        )
        self.server.gui.configure_theme(show_share_button=False, control_width="large")
        configure_lighting(self.server.scene)
        # Where a new tab's camera starts (and "reset view" returns): above the default world.
        position, look_at = top_down_pose(
            self.worlds.get(self.default_world()), math.radians(75.0), 1.0
        )
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._monitor = threading.Thread(target=self._watch, name="lab-monitor", daemon=True)
        self._monitor.start()
        self.warm = threading.Event()  # set when _warm_up is done (the first tab is fast)
        threading.Thread(target=self._warm_up, name="lab-warm-up", daemon=True).start()

    # --- addresses --------------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.config.host
        shown = "localhost" if host in ("0.0.0.0", "::") else host
        return f"http://{shown}:{self.port}"

    def default_world(self) -> str:
        names = self.worlds.names()
        return self.config.default_world if self.config.default_world in names else names[0]

    def _warm_up(self) -> None:
        """Do now what the first tab would wait for: read viser's icons, import the panels,
        find the default world's symmetries and build its classical filters, whose tables are
        cached per process (together about 3.5 s of a first tab on world27; docs/app.md)."""
        try:
            warm_icons()
            panel_classes()  # imports the panel modules
            world = self.worlds.get(self.default_world())
            world_symmetries(world)  # cached per world, as the filter tables
            for slot in default_slots():
                if slot.classical and slot.spec is not None and not self._stop.is_set():
                    build_filter(slot.spec, world, self.config.sim, device=self.config.device)
        except Exception:  # only a head start: the tab reports what fails when it builds
            log.debug("warming up failed", exc_info=True)
        finally:
            self.warm.set()

    # --- tabs -------------------------------------------------------------------------------

    # Both run on viser's event loop, in the order the connection opened and closed: viser
    # runs plain callbacks on its thread pool, where a disconnect waits behind every GUI event
    # still queued there (a browser that stepped fast leaves hundreds) and can even overtake
    # the tab's construction, which then outlived its browser for good. Building and closing
    # a tab block, so each gets a thread of its own.

    async def _connect(self, client: viser.ClientHandle) -> None:
        with self._tabs_lock:
            self._opening.add(client.client_id)
        threading.Thread(
            target=self._open_tab, args=(client,), name="lab-open-tab", daemon=True
        ).start()

    async def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._tabs_lock:
            tab = self.tabs.pop(client.client_id, None)
            if tab is None and client.client_id in self._opening:
                self._left.add(client.client_id)  # _open_tab closes it once built
        if tab is not None:
            self._retire(tab)

    def _open_tab(self, client: viser.ClientHandle) -> None:
        tab = None
        try:
            tab = Tab(self, client)
        except Exception:
            log.exception("could not set up a tab for client %s", client.client_id)
        with self._tabs_lock:
            self._opening.discard(client.client_id)
            left = client.client_id in self._left
            self._left.discard(client.client_id)
            if tab is not None and not left:
                self.tabs[client.client_id] = tab
        if tab is not None and left:
            self._close_tab(tab)

    def _retire(self, tab: Tab) -> None:
        threading.Thread(
            target=self._close_tab, args=(tab,), name="lab-close-tab", daemon=True
        ).start()

    def _close_tab(self, tab: Tab) -> None:
        tab.close()
        self.reclaimer.add(tab)

    def tab_list(self) -> list[Tab]:
        with self._tabs_lock:
            return list(self.tabs.values())

    # --- shared changes ---------------------------------------------------------------------

    def worlds_changed(self) -> None:
        errors = self.worlds.errors()
        new = {k: v for k, v in errors.items() if self._known_world_errors.get(k) != v}
        self._known_world_errors = dict(errors)
        for tab in self.tab_list():
            tab.worlds_changed(new)

    def checkpoints_changed(self) -> None:
        errors = self.checkpoints.errors()
        new = {k: v for k, v in errors.items() if self._known_checkpoint_errors.get(k) != v}
        self._known_checkpoint_errors = dict(errors)
        for tab in self.tab_list():
            tab.checkpoints_changed(new)

    def jobs_changed(self, jobs: list[TrainingJob]) -> None:
        finished = [j for j in jobs if j.state is not JobState.RUNNING]
        if finished:
            # A finished job's checkpoint must be in every menu before anyone is told.
            self.checkpoints.rescan(force=True)
            self._check_catalogs()
        for tab in self.tab_list():
            tab.jobs_changed(finished)

    def _check_catalogs(self) -> None:
        """Tell every tab about catalog changes, whoever made them (a job, an upload, a file
        copied into a folder)."""
        self.worlds.rescan()
        self.checkpoints.rescan()
        worlds, checkpoints = self.worlds.version, self.checkpoints.version
        seen_worlds, seen_checkpoints = self._seen_versions
        self._seen_versions = (worlds, checkpoints)
        if worlds != seen_worlds:
            self.worlds_changed()
        if checkpoints != seen_checkpoints:
            self.checkpoints_changed()

    def _watch(self) -> None:
        """The monitor thread: the only place that fans shared changes out to the tabs (it
        takes one tab's lock at a time, so tabs never wait on each other)."""
        while not self._stop.wait(self.config.poll_interval):
            try:
                changed = self.jobs.poll()
                if changed:
                    self.jobs_changed(changed)
                self._check_catalogs()
            except Exception:
                log.exception("lab monitor failed; continuing")

    # --- lifecycle --------------------------------------------------------------------------

    def stop(self, end_jobs: bool = True) -> None:
        """Stop serving. Running training jobs are terminated (SIGTERM: the trainer stops
        cleanly and the best checkpoint it already wrote stays valid)."""
        self._stop.set()
        for tab in self.tab_list():
            tab.close()
        if end_jobs:
            self.jobs.shutdown()
        self.server.stop()
        self.reclaimer.cancel()
        self._monitor.join(timeout=5)
