"""One browser tab: its session, scene, GUI, playback clock and extension panels, wired up.

The tab is the session's listener: every change arrives here and is drawn as ONE atomic batch
(scene, numbers, plot and extension panels), so the browser never shows half a step.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import viser

from mepfrnn.errors import MepfrnnError
from mepfrnn.lab.catalog import CheckpointCatalog, WorldCatalog
from mepfrnn.lab.config import LabConfig
from mepfrnn.lab.controls import LabControls
from mepfrnn.lab.export import ExportControls
from mepfrnn.lab.panels import Catalogs, Panel, PanelContext, panel_classes
from mepfrnn.lab.playback import Player
from mepfrnn.lab.scene import CameraFraming, SceneView, follow_camera, frame_camera
from mepfrnn.lab.session import Frame, Session, SessionListener
from mepfrnn.lab.training import JobManager, TrainingJob
from mepfrnn.lab.training_panel import TrainingPanel
from mepfrnn.world import World


class LabServices(Protocol):
    """What a tab needs of the server (:class:`mepfrnn.lab.server.Lab` provides it)."""

    config: LabConfig
    worlds: WorldCatalog
    checkpoints: CheckpointCatalog
    jobs: JobManager

    def default_world(self) -> str: ...


log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Notice:
    """A notification shown to the tab (kept for tests and logs)."""

    title: str
    body: str
    error: bool


class Tab(SessionListener):
    """Everything one connected browser tab owns."""

    def __init__(self, lab: LabServices, client: viser.ClientHandle) -> None:
        self.lab = lab
        self.client = client
        self.notices: list[Notice] = []
        self.frames_drawn = 0
        self._closed = False
        self.session = Session(lab.worlds, lab.checkpoints, lab.config.sim, lab.config.device)
        self.scene = SceneView(client.scene)
        self.player = Player(
            self.session, on_state=self._on_play_state, prefetch=lab.config.prefetch
        )
        self.panels: list[Panel] = []
        self._framing: CameraFraming | None = None
        with self.session.lock:
            client.gui.main_panel.dock_right()
            client.gui.main_panel.set_width(380)
            tabs = client.gui.add_tab_group()
            context = self.panel_context()
            with tabs.add_tab("Lab", viser.Icon.MAP):
                self.controls = LabControls(context)
                self.export = ExportControls(client.gui, client, self.session, self.guarded)
            with tabs.add_tab("Training", viser.Icon.BRAIN):
                self.training = TrainingPanel(context)
            self.session.listeners.append(self)
            client.camera.on_update(self._on_camera)
            self.guarded(lambda: self.session.set_world(lab.default_world()))
            self.controls.sync()
            # The extension panels come after the first drawn step, so the page shows it
            # sooner (their GUI is about 0.4 s of a first render in software WebGL); each is
            # then told the world, the slots and the step, as if it had been there.
            for cls in panel_classes():
                icon = getattr(viser.Icon, cls.icon) if cls.icon else None
                with tabs.add_tab(cls.title, icon):
                    panel = cls(context)
                    self.guarded(panel.build)
                    self.panels.append(panel)
                if self.session.world is not None:
                    self._panel_call(panel.on_world, self.session.world)
                self._panel_call(panel.on_slots)
            self.session.refresh()  # the step again, now with what the panels draw
            self._notify_bad_worlds()
            self._notify_bad_checkpoints(lab.checkpoints.errors())

    def panel_context(self) -> PanelContext:
        """The narrow view of this tab that its panels get."""
        lab = self.lab
        return PanelContext(
            session=self.session,
            gui=self.client.gui,
            scene=self.client.scene,
            atomic=self.client.atomic,
            view=self.scene,
            player=self.player,
            catalogs=Catalogs(lab.worlds, lab.checkpoints, lab.jobs),
            notify=self.notify,
            guarded=self.guarded,
            resync=lambda: self.controls.sync(),  # built after the context
        )

    # --- session events (all under the session lock) ----------------------------------------

    def on_world(self, session: Session, world: World) -> None:
        with self.client.atomic():
            self.scene.show_world(world)
            self.controls.show_world(world)
            self.training.show_world(world)
            for panel in self.panels:
                self._panel_call(panel.on_world, world)
        self._framing = frame_camera(self.client, world)

    def on_slots(self, session: Session) -> None:
        self.controls.sync_slots()
        for panel in self.panels:
            self._panel_call(panel.on_slots)
        self.player.wake()

    def on_frame(self, session: Session, frame: Frame) -> None:
        if self._closed:
            return
        with self.client.atomic():
            self.scene.draw(frame)
            self.controls.show_frame(frame)
            for panel in self.panels:
                self._panel_call(panel.on_frame, frame)
            self.controls.show_legend(frame)  # after the panels: it lists what they drew
            if self.controls.follow.value:
                follow_camera(self.client, frame.true_pose)
        self.frames_drawn += 1
        self.player.wake()

    def on_problem(self, session: Session, message: str) -> None:
        self.notify("Filter problem", message)

    def _on_camera(self, camera: viser.CameraHandle) -> None:
        """Keep the world framed when the canvas changes shape (panels docking, window resize)
        until the user moves the camera themselves."""
        framing, world = self._framing, self.session.world
        if framing is None or world is None or self._closed:
            return
        try:
            aspect = camera.aspect
        except (ZeroDivisionError, AssertionError):
            return
        if abs(aspect / framing.aspect - 1.0) > 0.02 and framing.untouched(camera):
            with self.session.lock:
                self._framing = frame_camera(self.client, world)

    def _on_play_state(self, playing: bool) -> None:
        with self.session.lock:
            self.controls.sync_play(playing)

    # --- services for controls and panels ---------------------------------------------------

    def notify(self, title: str, body: str, error: bool = True) -> None:
        """Show a notification in this tab (red for errors, closing by itself)."""
        self.notices.append(Notice(title, body, error))
        if error:
            log.info("tab %s: %s: %s", self.client.client_id, title, body)
        try:
            self.client.add_notification(
                title,
                body,
                color="red" if error else "blue",
                auto_close_seconds=8.0 if error else 4.0,
            )
        except Exception:  # a closed connection: nothing to show it on
            pass

    def guarded(self, fn: Callable[[], Any], title: str = "Not possible") -> Any:
        """Run a GUI action: user errors become notifications, bugs are logged and reported;
        the server keeps serving either way. A closed tab runs none (GUI events its browser
        sent before leaving may still be queued)."""
        if self._closed:
            return None
        try:
            return fn()
        except MepfrnnError as error:
            self.notify(title, str(error))
        except Exception as error:
            log.exception("GUI action failed")
            self.notify("Internal error", f"{type(error).__name__}: {error}")
        return None

    def _panel_call(self, fn: Callable[..., None], *args: object) -> None:
        try:
            fn(*args)
        except Exception as error:
            log.exception("panel %s failed", fn)
            self.notices.append(Notice("Panel error", str(error), True))

    def _notify_bad_worlds(self) -> None:
        for error in self.lab.worlds.errors().values():
            self.notify("World file skipped", error)

    def _notify_bad_checkpoints(self, errors: dict[Path, str]) -> None:
        """Checkpoints whose weights do not load: listed nowhere, announced once."""
        for error in errors.values():
            self.notify("Checkpoint skipped", error)

    # --- shared events from the server (any thread) -----------------------------------------

    def worlds_changed(self, new_errors: dict[str, str]) -> None:
        with self.session.lock:
            self.controls.sync()
            self.training.show_worlds()
            for error in new_errors.values():
                self.notify("World file skipped", error)

    def checkpoints_changed(self, new_errors: dict[Path, str] | None = None) -> None:
        with self.session.lock:
            self.guarded(self.session.refresh_checkpoints)
            self.training.show_jobs()
            self._notify_bad_checkpoints(new_errors or {})

    def jobs_changed(self, finished: list[TrainingJob]) -> None:
        with self.session.lock:
            self.training.show_jobs()
            for job in finished:
                self.training.announce(job)

    def close(self) -> None:
        """The browser tab went away: stop the clock and the panels."""
        self._closed = True
        self.player.close()
        self.controls.settler.close()
        for panel in self.panels:
            self._panel_call(panel.close)
