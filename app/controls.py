"""The Lab tab's GUI: world, trajectory, time, filters, live numbers and the error plot.

Every callback runs through ``ctx.guarded`` (user errors become notifications, never crashes)
and under the session lock. While the controls mirror the session into the widgets
(``_syncing``), the widgets' own callbacks ignore the echo.

Typed values are applied on commit, not per keystroke: a browser sends a number field's value
on every key (2, 20, 200, 2000), so a value from a browser is applied once it has not changed
for :data:`SETTLE_S` seconds (:class:`Settler`); a refused value is reported once and the
widget shows the last good value again.
"""

from __future__ import annotations

import html
import math
import random
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

from mepfrnn.errors import MepfrnnError
from mepfrnn.explain import weight_histogram
from mepfrnn.kinds import title
from mepfrnn.lab.filters import particle_range
from mepfrnn.lab.keys import shortcuts_html
from mepfrnn.lab.legend import LegendFilter, legend_html
from mepfrnn.lab.panels import PanelContext
from mepfrnn.lab.playback import MAX_SPEED, MIN_SPEED
from mepfrnn.lab.plots import ErrorPlot, EssPlot, css
from mepfrnn.lab.scene import Layers
from mepfrnn.lab.session import MAX_SEED, RESAMPLING_SCHEMES, Frame, parse_seed
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

NO_CHECKPOINT = "(none fits this world: train one)"
NO_NATIVE = "(none trained on this world)"
BACK, FORWARD = "◀ Back", "Forward ▶"
#: The drive buttons and their turns (radians) before the step ahead.
DRIVE = {"↶ Left": math.radians(30.0), "↑ Ahead": 0.0, "↷ Right": -math.radians(30.0)}
_LEFT, _AHEAD, _RIGHT = DRIVE
#: Keyboard shortcuts (mepfrnn.lab.keys): a key clicks the button with one of these labels.
SHORTCUTS = {
    " ": ("Play", "Pause"),
    "ArrowLeft": (BACK,),
    "ArrowRight": (FORWARD,),
    "ArrowUp": (_AHEAD,),
    "w": (_AHEAD,),
    "a": (_LEFT,),
    "d": (_RIGHT,),
}
SHORTCUTS_HINT = "Keys: space play/pause · ← → step · ↑ or W drive ahead · A D turn"
#: The Symmetry tab's twin ghosts (the legend lists them while they are drawn).
TWINS_NODE = "/ext/symmetrypanel/twins"
#: A typed value is applied once it has not changed for this long (seconds).
SETTLE_S = 0.7
PHASE_COLORS = {"predict": "#2471a3", "weight": "#b9770e", "resample": "#1e8449"}
PHASE_OFF_TEXT = (
    "Off: each step is shown after all three phases. On: **Forward** shows one phase at a "
    "time for PF and MKF."
)
PHASE_TEXT = {
    "predict": "**1 predict**: every particle moved by the known motion plus noise; the "
    "weights are those it carried in (equal after a resampling).",
    "weight": "**2 weight**: the measurement reweights each particle by how well its "
    "distances to the beacons match the measured ranges (size and shade = weight).",
    "resample": "**3 resample**: K particles drawn by weight: heavy ones are copied, light "
    "ones die, all weights equal again. Then the next step predicts.",
}


class Settler:
    """Runs a widget's action once its value has settled: a value set by a browser (an event
    with a client) waits until no newer one came for ``delay`` seconds; one set from Python
    (tests, the app itself) runs at once. ``run`` gets the value the action should apply."""

    def __init__(self, run: Callable[[Callable[[], object]], None], delay: float = SETTLE_S):
        self.run = run
        self.delay = delay
        self._timers: dict[int, threading.Timer] = {}
        self._lock = threading.Lock()

    def watch(self, handle: object, action: Callable[[object], object]) -> None:
        def update(event: viser.GuiEvent) -> None:
            value = handle.value  # type: ignore[attr-defined]
            if event.client is None:
                self.run(lambda: action(value))
                return
            key = id(handle)
            timer = threading.Timer(self.delay, self._fire, (key, action, value))
            timer.daemon = True
            with self._lock:
                old = self._timers.pop(key, None)
                self._timers[key] = timer
            if old is not None:
                old.cancel()
            timer.start()

        handle.on_update(update)  # type: ignore[attr-defined]

    def _fire(self, key: int, action: Callable[[object], object], value: object) -> None:
        with self._lock:
            self._timers.pop(key, None)
        self.run(lambda: action(value))

    @property
    def pending(self) -> bool:
        with self._lock:
            return bool(self._timers)

    def close(self) -> None:
        with self._lock:
            timers, self._timers = list(self._timers.values()), {}
        for timer in timers:
            timer.cancel()


class _SlotWidgets:
    """The widgets of one filter slot: a toggle and a particle slider or checkpoint menu."""

    def __init__(self, controls: LabControls, kind: str) -> None:
        gui = controls.gui
        slot = controls.session.slots[kind]
        self.kind = kind
        self.toggle = gui.add_checkbox(title(kind), slot.enabled, hint=f"Show {title(kind)}")
        self.particles: viser.GuiSliderHandle[int] | None = None
        self.checkpoint: viser.GuiDropdownHandle[str] | None = None
        self.paths: dict[str, Path] = {}
        if slot.classical:
            low, high, step = particle_range(kind)
            self.particles = gui.add_slider(
                f"{title(kind)} particles",
                low,
                high,
                step,
                slot.particles,
                hint="Particles of this filter (rebuilds it and replays to now)",
            )
        else:
            self.checkpoint = gui.add_dropdown(
                f"{title(kind)} ckpt", (NO_CHECKPOINT,), hint="Checkpoints that fit this world"
            )


class LabControls:
    """Builds the Lab tab and keeps it in sync with the session."""

    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        self.session = ctx.session
        self.gui = ctx.gui
        self._syncing = False
        self._picking = False
        gui = self.gui

        with gui.add_folder("World"):
            self.world = gui.add_dropdown("World", tuple(ctx.catalogs.worlds.names()) or ("-",))
            self.world_info = gui.add_markdown("")
            self.upload = gui.add_upload_button(
                "Add a world file",
                icon=viser.Icon.UPLOAD,
                mime_type="application/json",
                hint="A world .json: validated, then saved into the worlds folder",
            )
        with gui.add_folder("Trajectory"):
            self.seed = gui.add_text("Seed", "0", hint="A whole number; same seed, same run")
            self.new = gui.add_button("New trajectory", icon=viser.Icon.ROUTE)
            self.random = gui.add_button("Random seed", icon=viser.Icon.DICE)
            self.pick = gui.add_button(
                "Pick start on map",
                icon=viser.Icon.MAP_PIN,
                hint="Then click a free spot on the floor: the new trajectory starts there",
            )
        with gui.add_folder("Simulation", expand_by_default=False):
            paper = SimConfig()
            self.length = gui.add_slider(
                "Trajectory length", 10, 500, 10, self.session.sim.steps, hint="Steps T"
            )
            self.motion_noise = gui.add_slider(
                "Motion noise ×",
                0.0,
                5.0,
                0.25,
                1.0,
                hint=f"Times the paper's: speed ±{paper.speed_noise:g}, heading "
                f"±{paper.heading_noise:g} turns per step",
            )
            self.range_noise = gui.add_slider(
                "Range noise ±",
                0.0,
                1.0,
                0.05,
                self.session.sim.measurement_noise,
                hint="Half-width of the uniform noise on every measured range (paper: 0.1)",
            )
            gui.add_markdown("<small>A change starts a new trajectory (same seed) with it.</small>")
        with gui.add_folder("Time"):
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.stepper = gui.add_button_group("", (BACK, FORWARD))
            self.time = gui.add_slider("Time step", 1, self.session.steps, 1, 1)
            self.speed = gui.add_slider(
                "Speed (steps/s)", MIN_SPEED, MAX_SPEED, 0.5, ctx.player.speed
            )
            self.keys = gui.add_html(shortcuts_html(SHORTCUTS, SHORTCUTS_HINT))
        with gui.add_folder("Kidnap & drive"):
            self.kidnap = gui.add_button(
                "Kidnap the robot",
                icon=viser.Icon.GHOST,
                hint="Teleport the true pose to a random free spot; the filters are not told "
                "and keep running: watch which ones recover",
            )
            self.drive = gui.add_button_group(
                "Drive", tuple(DRIVE), hint="One step by hand: turn, then move ahead (or bump)"
            )
            gui.add_markdown(
                "<small>Driving replaces the rest of the trajectory: the robot waits for the "
                "next command.</small>"
            )
        with gui.add_folder("Phases (PF, MKF)"):
            self.phases = gui.add_checkbox(
                "Phase stepping",
                False,
                hint="Forward and Back go predict -> weight -> resample within each step",
            )
            self.phase_info = gui.add_markdown(PHASE_OFF_TEXT)
            classical = [k for k, slot in self.session.slots.items() if slot.classical]
            self.resampling = {
                kind: gui.add_dropdown(
                    f"{title(kind)} resampling",
                    RESAMPLING_SCHEMES,
                    hint="multinomial: K independent draws; systematic: K evenly spaced "
                    "draws with one random offset (less noise)",
                )
                for kind in classical
            }
            self.ess_threshold = {
                kind: gui.add_slider(
                    f"{title(kind)} ESS threshold",
                    0.05,
                    1.0,
                    0.05,
                    1.0,
                    hint="Resample only when the effective sample size falls below this "
                    "share of K (1: every step)",
                )
                for kind in classical
            }
        with gui.add_folder("Filters"):
            self.slots = {kind: _SlotWidgets(self, kind) for kind in self.session.slots}
        with gui.add_folder("Show"):
            self.show_measurement = gui.add_checkbox(
                "Measurement",
                ctx.view.show_measurement,
                hint="Lines from the true pose to the beacons measured now, with the noisy "
                "ranges the filters are given",
            )
            self.show_paths = gui.add_checkbox("Estimated paths", True)
            self.show_clouds = gui.add_checkbox("Particle clouds", True)
            self.show_estimates = gui.add_checkbox("Estimates", True)
            self.trail = gui.add_slider(
                "Trail (steps)",
                0,
                100,
                5,
                0,
                hint="Show only the last steps of every path (0: the whole path)",
            )
            self.follow = gui.add_checkbox(
                "Follow the robot",
                False,
                hint="Keep the camera centred on the true pose (zoom in first: scroll)",
            )
            self.show_heatmap = gui.add_checkbox(
                "Likelihood heat map",
                ctx.view.show_heatmap,
                hint="How likely this measurement is at every point of the map (the PF's "
                "range likelihood): where the particles will gain weight",
            )
        # Live numbers and the error plot sit in their own panel on the left, always in view.
        self.numbers_panel = gui.add_panel()
        self.numbers_tab = self.numbers_panel.add_tab("Live numbers", viser.Icon.CHART_LINE)
        with self.numbers_tab:
            self.numbers = gui.add_html("")
            # The plot takes the slot above the table (order 10: before the default orders).
            self.plot = ErrorPlot(gui, self.numbers_tab, order=10.0, height=260)
            with gui.add_folder("Legend"):
                self.legend = gui.add_html("")
            self.weights_folder = gui.add_folder("Particle weights")
            with self.weights_folder:
                self.weight_table = gui.add_html("")
            self.ess_plot = EssPlot(gui, self.weights_folder, order=1.0, height=200)
        self._legend_key: tuple[object, ...] | None = None
        self._legend_frame: Frame | None = None
        self.numbers_panel.dock_left()
        self.numbers_panel.set_width(330)
        self._wire()

    # --- callbacks --------------------------------------------------------------------------

    def _wire(self) -> None:
        ctx, s = self.ctx, self.session
        self.settler = Settler(self._callback)

        def on(handle: object, fn: Callable[[], object], event: str = "on_update") -> None:
            getattr(handle, event)(lambda _: self._callback(fn))

        on(self.world, lambda: s.set_world(self.world.value))
        on(self.upload, self._upload, "on_upload")
        on(self.new, lambda: s.new_trajectory(self._seed()), "on_click")
        on(self.random, self._random_seed, "on_click")
        on(self.pick, self._toggle_pick, "on_click")
        on(self.play, ctx.player.toggle, "on_click")
        on(self.stepper, self._step, "on_click")
        on(self.kidnap, self._kidnap, "on_click")
        for handle in (self.length, self.motion_noise, self.range_noise):
            self.settler.watch(handle, lambda _v: self._set_sim())
        on(self.drive, self._drive, "on_click")
        on(self.time, lambda: s.seek(int(self.time.value)))
        on(self.show_measurement, self._show_layers)
        on(self.phases, lambda: s.set_phase_stepping(bool(self.phases.value)))
        for kind, menu in self.resampling.items():
            on(menu, lambda k=kind, m=menu: s.configure(k, resampling=m.value))
        for kind, slider in self.ess_threshold.items():
            self.settler.watch(
                slider,
                lambda v, k=kind: s.configure(
                    k,
                    ess_threshold=None if float(v) >= 1.0 else float(v),  # type: ignore[arg-type]
                ),
            )
        on(self.show_heatmap, self._show_layers)
        for handle in (self.show_paths, self.show_clouds, self.show_estimates):
            on(handle, self._show_layers)
        on(self.trail, self._show_layers)
        on(self.follow, self.session.refresh)
        self.settler.watch(self.speed, lambda v: ctx.player.set_speed(float(v)))  # type: ignore[arg-type]
        for kind, w in self.slots.items():
            on(w.toggle, lambda k=kind, w=w: s.configure(k, enabled=w.toggle.value))
            if w.particles is not None:
                self.settler.watch(w.particles, lambda v, k=kind: self._particles(k, v))
            if w.checkpoint is not None:
                on(w.checkpoint, lambda k=kind, w=w: self._checkpoint(k, w))

    def _callback(self, fn: Callable[[], object]) -> None:
        with self.session.lock:
            if self._syncing:
                return
            self.ctx.guarded(fn)
            self.sync()  # whatever happened, show the session's real state

    def _show_layers(self) -> None:
        """A show/hide option changed: tell the scene and draw the step again."""
        self.ctx.view.show_measurement = bool(self.show_measurement.value)
        self.ctx.view.show_heatmap = bool(self.show_heatmap.value)
        trail = self.trail.value
        if not (isinstance(trail, (int, float)) and math.isfinite(trail) and trail >= 0):
            raise MepfrnnError(f"the trail must be a number of steps, not {trail}")
        self.ctx.view.layers = Layers(
            paths=bool(self.show_paths.value),
            clouds=bool(self.show_clouds.value),
            estimates=bool(self.show_estimates.value),
            trail=int(trail),
        )
        self.session.refresh()

    def _set_sim(self) -> None:
        paper = SimConfig()
        scale = float(self.motion_noise.value)
        self.session.set_sim(
            steps=int(self.length.value),
            speed_noise=paper.speed_noise * scale,
            heading_noise=paper.heading_noise * scale,
            measurement_noise=float(self.range_noise.value),
        )

    def _kidnap(self) -> None:
        self.ctx.player.pause()
        self.session.kidnap(random.SystemRandom().randrange(0, MAX_SEED))
        t = self.session.time
        self.ctx.notify(
            "Kidnapped",
            f"The robot was teleported at step {t}; the filters were not told.",
            error=False,
        )

    def _drive(self) -> None:
        self.ctx.player.pause()
        self.session.drive(DRIVE[self.drive.value])

    def _step(self) -> None:
        self.ctx.player.pause()
        self.session.step(-1 if self.stepper.value == BACK else +1)

    def _particles(self, kind: str, value: object) -> None:
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise MepfrnnError(f"{title(kind)} particle count must be a number")
        if value != int(value):
            raise MepfrnnError(f"{title(kind)} particle count must be a whole number")
        self.session.configure(kind, particles=int(value))

    def _checkpoint(self, kind: str, w: _SlotWidgets) -> None:
        assert w.checkpoint is not None
        path = w.paths.get(w.checkpoint.value)
        if path is None:
            return
        self.session.configure(kind, checkpoint=path)
        other = self.session.checkpoint_world(kind)
        if other is not None:
            world = self.session.world.name if self.session.world else "?"
            self.ctx.notify(
                "Checkpoint of another world",
                f"{title(kind)} now runs a checkpoint trained on '{other}', not on '{world}'. "
                "Its parameters fit any map, its knowledge does not: on an unseen map it can "
                "do worse than guessing the middle of the free space.",
            )

    def _seed(self) -> int:
        return parse_seed(self.seed.value, random_button="Random seed")

    def _random_seed(self) -> None:
        seed = random.SystemRandom().randrange(0, MAX_SEED)
        self.seed.value = str(seed)  # echo ignored: we are inside a callback (_syncing off)
        self.session.new_trajectory(seed)

    def _upload(self) -> None:
        upload = self.upload.value
        world = self.ctx.catalogs.worlds.add_file(
            upload.name, upload.content
        )  # other tabs: monitor
        self.session.set_world(world.name)
        self.ctx.notify(
            "World added", f"{upload.name} saved; now showing '{world.name}'.", error=False
        )

    def _toggle_pick(self) -> None:
        self.set_picking(not self._picking)

    def set_picking(self, picking: bool) -> None:
        """Arm (or disarm) one click on the map that chooses the next start."""
        scene = self.ctx.scene
        if picking == self._picking:
            return
        self._picking = picking
        if picking:
            scene.on_click()(self._on_map_click)
            self.ctx.notify("Pick a start", "Click a free spot on the floor.", error=False)
        else:
            scene.remove_click_callback(self._on_map_click)
        self.pick.label = "Cancel picking" if picking else "Pick start on map"

    def _on_map_click(self, event: viser.SceneClickEvent) -> None:
        def pick() -> None:
            origin = np.asarray(event.ray_origin, dtype=np.float64)
            direction = np.asarray(event.ray_direction, dtype=np.float64)
            if abs(direction[2]) < 1e-9:
                raise MepfrnnError("that click did not hit the floor")
            hit = origin - direction * (origin[2] / direction[2])
            self.set_picking(False)
            self.session.new_trajectory(self._seed(), (hit[0], hit[1]))

        self._callback(pick)

    # --- mirroring the session --------------------------------------------------------------

    def sync(self) -> None:
        """Show the session's state in every widget (no callbacks fire meanwhile)."""
        with self.session.lock:
            self._syncing = True
            try:
                s = self.session
                names = tuple(self.ctx.catalogs.worlds.names())
                if s.world is not None:
                    options = names if s.world.name in names else (*names, s.world.name)
                    if tuple(self.world.options) != options:
                        self.world.options = options
                    self.world.value = s.world.name
                if s.trajectory is not None:
                    self.seed.value = str(s.trajectory.seed)
                self.time.max = s.steps
                self.time.value = s.time
                self.length.value = s.sim.steps
                self.range_noise.value = s.sim.measurement_noise
                self.motion_noise.value = s.sim.speed_noise / SimConfig().speed_noise
                self.speed.value = self.ctx.player.speed
                self.sync_slots()
                self.sync_play(self.ctx.player.playing)
                self.phases.value = s.phase is not None
                for kind, menu in self.resampling.items():
                    menu.value = s.slots[kind].resampling
                    threshold = s.slots[kind].ess_threshold
                    self.ess_threshold[kind].value = 1.0 if threshold is None else threshold
                self.show_legend()
            finally:
                self._syncing = False

    def sync_slots(self) -> None:
        with self.session.lock:
            syncing, self._syncing = self._syncing, True
            roots = self.ctx.catalogs.checkpoints.roots()
            try:
                for kind, w in self.slots.items():
                    slot = self.session.slots[kind]
                    w.toggle.value = slot.enabled
                    if w.particles is not None:
                        w.particles.value = slot.particles
                    if w.checkpoint is not None:
                        choices = self.session.checkpoint_choices(kind)
                        w.paths = {c.label(roots, self.session.world): c.path for c in choices}
                        labels = tuple(w.paths) or (NO_CHECKPOINT,)
                        if choices and self.session.native_checkpoint(kind) is None:
                            labels = (NO_NATIVE, *labels)  # others only on explicit choice
                        if tuple(w.checkpoint.options) != labels:
                            w.checkpoint.options = labels
                        current = next(
                            (label for label, p in w.paths.items() if p == slot.checkpoint),
                            labels[0],
                        )
                        w.checkpoint.value = current
                        w.checkpoint.disabled = not choices
            finally:
                self._syncing = syncing

    def sync_play(self, playing: bool) -> None:
        self.play.label = "Pause" if playing else "Play"
        self.play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY

    def show_world(self, world: World) -> None:
        desc = f"<br/>{html.escape(world.description)}" if world.description else ""
        self.world_info.content = (
            f"**{world.width}×{world.height}**, {len(world.beacons)} beacons, "
            f"{world.free_area} free cells{desc}"
        )

    def show_frame(self, frame: Frame) -> None:
        """Per-step widgets: the time slider, the numbers table and the error plot."""
        with self.session.lock:
            syncing, self._syncing = self._syncing, True
            try:
                self.time.value = frame.t
            finally:
                self._syncing = syncing
        self.numbers.content = numbers_html(frame)
        self.plot.update(frame)
        self.ess_plot.update(frame)
        self.weight_table.content = weights_html(frame)
        self.phase_info.content = phase_text(frame)

    def show_legend(self, frame: Frame | None = None) -> None:
        """The legend for what is drawn now (rebuilt only when that changes): the frame's
        filters, the twin ghosts while the Symmetry tab draws them, the measurement lines."""
        frame = frame or self._legend_frame
        if frame is None:
            return
        self._legend_frame = frame
        filters = tuple(
            LegendFilter(
                f.name,
                tuple(int(c) for c in f.color[:3]),
                f.particles is not None and self.ctx.view.layers.clouds,
            )
            for f in frame.filters
        )
        twins = self.ctx.scene.get_handle_by_name(TWINS_NODE) is not None
        measurement = self.ctx.view.measurement_shown
        key = (filters, twins, measurement)
        if key != self._legend_key:
            self._legend_key = key
            self.legend.content = legend_html(filters, twins=twins, measurement=measurement)


def numbers_html(frame: Frame) -> str:
    """The live-numbers table: per filter its colour, current xy error and running MSE_c."""
    rows = []
    for f in frame.filters:
        swatch = (
            f'<span style="display:inline-block;width:0.8em;height:0.8em;'
            f'border-radius:2px;background:{css(f.color)};margin-right:0.4em"></span>'
        )
        source = (
            f'<br/><small style="color:#777">{html.escape(f.source)}</small>' if f.source else ""
        )
        rows.append(
            f"<tr><td>{swatch}{html.escape(f.name)}{source}</td>"
            f'<td style="text-align:right">{f.error:.3f}</td>'
            f'<td style="text-align:right">{f.mse:.3f}</td></tr>'
        )
    if not rows:
        rows.append('<tr><td colspan="3"><i>no filter enabled</i></td></tr>')
    phase = ""
    if frame.phase is not None:
        color = PHASE_COLORS[frame.phase]
        phase = f' · <b style="color:{color}">{frame.phase}</b>'
    return (
        '<div style="font-size:0.85em">'
        f"<div>step <b>{frame.t}</b> / {frame.steps}{phase} · seed {frame.seed} · "
        f"true pose ({frame.true_pose[0]:.2f}, {frame.true_pose[1]:.2f})</div>"
        '<table style="width:100%;border-collapse:collapse">'
        '<tr><th style="text-align:left">filter</th><th style="text-align:right">error</th>'
        '<th style="text-align:right">MSE_c</th></tr>' + "".join(rows) + "</table></div>"
    )


def phase_text(frame: Frame) -> str:
    """What the shown phase is (phase stepping), and whether this step's cloud is resampled."""
    if frame.phase is None:
        return PHASE_OFF_TEXT
    text = f"Step **{frame.t}**, " + PHASE_TEXT[frame.phase]
    if frame.phase == "resample":
        kept = [f.name for f in frame.filters if f.phased and f.resampled is False]
        if kept:
            text += (
                f"<br/>Not resampled ({', '.join(kept)}): the ESS stayed above the threshold, "
                "the weights carry over."
            )
        if frame.t == frame.steps:
            text += "<br/>(The last step: nothing follows to resample for.)"
    return text


def weights_html(frame: Frame) -> str:
    """Per particle filter: its effective sample size at the shown step (and phase) and a
    histogram of its particles' weights in units of the uniform weight 1/K."""
    blocks = []
    for f in frame.filters:
        if f.weights is None or f.particles is None or not f.phased and f.ess_path is None:
            continue
        k = len(f.weights)
        counts, labels = weight_histogram(f.weights)
        top = max(int(counts.max()), 1)
        bars = "".join(
            '<div style="display:flex;align-items:center;height:11px">'
            f'<span style="width:4.2em;text-align:right;margin-right:4px">{label}</span>'
            f'<span style="display:inline-block;height:9px;width:{70 * count / top:.1f}%;'
            f'background:{css(f.color)}"></span>'
            f'<span style="margin-left:3px">{count}</span></div>'
            for label, count in zip(labels, counts.tolist(), strict=True)
        )
        blocks.append(
            f"<div style='margin-bottom:6px'><b>{html.escape(f.name)}</b>: ESS "
            f"<b>{f.ess:.0f}</b> of {k} ({f.ess / k:.0%})"
            f"<div style='color:#666'>particles per weight, in units of 1/K:</div>{bars}</div>"
        )
    if not blocks:
        return "<i>no particle filter enabled</i>"
    return '<div style="font-size:0.75em">' + "".join(blocks) + "</div>"
