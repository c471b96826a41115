"""The Symmetry tab: where a symmetric world can fool a filter, shown live.

* **Twin ghosts**: the true pose's twins under the world's symmetries
  (:func:`mepfrnn.symmetry.twin_poses`) as translucent oriented arrows in one batched node,
  exact twins darker, local (tiled-world) twins fainter and bluish.
* **Colour by mode**: a filter's particles recoloured by their mode
  (:func:`mepfrnn.modes.find_modes`, heaviest mode first) in a palette no filter uses, with a
  mass label at each mode; modes of several filters at the same place share one label
  (:func:`mode_labels`), so the labels do not pile up.
* **Ambiguity**: per particle filter, the mass outside its heaviest mode, the entropy over modes
  and the number of modes now, and one of them against time for every enabled particle filter.
  The curves come from the recorded history in one vectorised call per batch of new steps and
  are cached, so scrubbing and replays cost a lookup; while steps come fast they are redrawn
  at most every ``AMBIGUITY_INTERVAL_S`` (always once more after the last step).

All the maths is in the library; this module only calls it and draws the result.
"""

from __future__ import annotations

import html
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import viser
import viser.uplot as uplot

from mepfrnn.filters.base import Color
from mepfrnn.lab.geometry import yaw_wxyz
from mepfrnn.lab.history import FilterTrack, Trajectory
from mepfrnn.lab.panels import Panel, register_panel
from mepfrnn.lab.plots import _Chart, css
from mepfrnn.lab.scene import WALL_HEIGHT, Style, add_arrows, shaded
from mepfrnn.lab.session import FilterFrame, Frame
from mepfrnn.lab.throttle import Throttle
from mepfrnn.modes import DEFAULT_MAX_MODES, Modes, find_modes, mode_ambiguity, thin
from mepfrnn.symmetry import Symmetry, twin_poses, world_symmetries
from mepfrnn.text import counted, noun_for
from mepfrnn.world import World

#: Mode colours by mass rank (heaviest first); modes past the palette are grey. Hues no filter
#: colour (mepfrnn.kinds.COLORS: orange, purple, steel blue, pink, cyan, green, red, brown)
#: uses, from a greedy max-min search in CIELAB, lightness 28..75 (visible on the light
#: floor), and apart from the scene's beacon yellow, truth black and wall slate: each is at
#: least 30 CIELAB units (Delta E 1976) from every filter colour and from the others. The
#: earlier tab10 palette put mode 2 within 5 units of mePFRNN's blue and mode 1 within 14 of
#: HeavyGRU's red (tests/test_app_debug.py checks the distances against kinds.COLORS).
MODE_PALETTE: tuple[Color, ...] = (
    (255, 0, 255),  # magenta
    (120, 200, 0),  # lime
    (30, 40, 210),  # ultramarine
    (128, 128, 0),  # olive
    (0, 85, 51),  # forest green
    (204, 170, 238),  # lavender
)
TAIL_COLOR: Color = (160, 160, 160)
#: Ghost colour and opacity by symmetry kind: local twins are fainter.
GHOST_STYLE: dict[str, tuple[Color, float]] = {
    "exact": ((25, 25, 25), 0.55),
    "local": ((52, 101, 164), 0.22),
}
ALL_FILTERS = "all particle filters"
NO_PARTICLE_FILTER = "(no particle filter on)"
#: Labels are drawn for at most this many modes per filter, down to this mass.
MAX_LABELS, MIN_LABEL_MASS = 4, 0.05
#: Modes closer than this share of the world's longer side share one label: about the width
#: of a one-line label ("PF (200) 1: 62%") when the whole world is in view.
LABEL_MERGE_SHARE = 1 / 12
#: The ambiguity readout and plot are redrawn at most this often (seconds); a step in between
#: is caught up, with the ones before it, in one call at the interval's end. Why: the figures
#: cost about as much as all the filters' steps together, while 5 updates a second read as
#: live (playback runs at up to 60 steps/s).
AMBIGUITY_INTERVAL_S = 0.2
#: The figures the plot can show: label -> (curve attribute, fixed y range or None).
FIGURES: dict[str, tuple[str, tuple[float, float] | None]] = {
    "mass outside the heaviest mode": ("outside", (0.0, 1.0)),
    "entropy over modes (nats)": ("entropy", None),
    "number of modes": ("modes", None),
}


def mode_colors(assignment: np.ndarray) -> np.ndarray:
    """Colours (K, 3) for particles from their mode ranks (K,)."""
    table = np.array([*MODE_PALETTE, TAIL_COLOR], dtype=np.uint8)
    return table[np.minimum(assignment, len(MODE_PALETTE))]


@dataclass(frozen=True)
class ModeLabel:
    """One mode label of the scene: one line per mode (of any filter) it stands for, drawn at
    (x, y), the heaviest of those modes."""

    text: str
    x: float
    y: float


@dataclass(frozen=True)
class _LabelledMode:
    mass: float
    order: int  # the filter's place in the frame
    rank: int  # the mode's rank in its filter, 0 = heaviest
    name: str
    x: float
    y: float

    @property
    def line(self) -> str:
        return f"{self.name} {self.rank + 1}: {self.mass:.0%}"


def label_radius(world: World) -> float:
    """Modes closer than this (world units) share one label."""
    return LABEL_MERGE_SHARE * max(world.width, world.height)


def mode_labels(clouds: list[tuple[str, Modes]], radius: float) -> list[ModeLabel]:
    """The mode labels of several filters' clouds (name, modes), so that co-located ones do
    not overlap: every labelled mode (at most MAX_LABELS per filter, down to MIN_LABEL_MASS),
    heaviest first, joins the first label whose anchor lies within ``radius`` or starts its
    own. A label lists its modes in filter order, then by rank, one line each."""
    modes = [
        _LabelledMode(mode.mass, order, rank, name, mode.x, mode.y)
        for order, (name, found) in enumerate(clouds)
        for rank, mode in enumerate(found.summary()[:MAX_LABELS])
        if mode.mass >= MIN_LABEL_MASS
    ]
    groups: list[list[_LabelledMode]] = []
    for mode in sorted(modes, key=lambda m: (-m.mass, m.order, m.rank)):
        home = next(
            (g for g in groups if math.hypot(g[0].x - mode.x, g[0].y - mode.y) <= radius), None
        )
        if home is None:
            groups.append([mode])
        else:
            home.append(mode)
    return [
        ModeLabel(
            "\n".join(m.line for m in sorted(group, key=lambda m: (m.order, m.rank))),
            group[0].x,
            group[0].y,
        )
        for group in groups
    ]


@dataclass
class AmbiguityCurve:
    """One track's ambiguity figures per recorded step, extended as its history grows."""

    track: FilterTrack
    source: np.ndarray | None = None  # the track's particle array the figures belong to
    done: int = 0
    outside: np.ndarray = field(default_factory=lambda: np.zeros(0))
    entropy: np.ndarray = field(default_factory=lambda: np.zeros(0))
    modes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    masses: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (T, M) by rank

    def pending(self) -> tuple[int, int] | None:
        """The recorded steps [lo, hi) without figures yet; None when the track has no
        particles."""
        track = self.track
        if track.particles is None or track.weights is None:
            return None
        steps = track.trajectory.steps
        if self.source is not track.particles:  # first call, or the track re-allocated
            self.source, self.done = track.particles, 0
            self.outside, self.entropy = np.zeros(steps), np.zeros(steps)
            self.modes, self.masses = np.zeros(steps), np.zeros((steps, DEFAULT_MAX_MODES))
        return self.done, track.horizon


def update_curves(curves: list[AmbiguityCurve]) -> None:
    """Fill in every curve's pending steps with ONE :func:`find_modes` call over all of them.

    Clouds of different sizes are padded to the largest K with zero-weight copies of their
    first particle: such a copy always falls into that particle's mode and carries no mass,
    so the figures are those of the unpadded cloud."""
    jobs = []
    for curve in curves:
        span = curve.pending()
        if span is not None and span[1] > span[0]:
            jobs.append((curve, *span))
    if not jobs:
        return
    # One call per cloud size: padding a 50-particle cloud to a 100 000-particle one would
    # make the small clouds cost as much as the large one.
    sizes = sorted({curve.track.particles.shape[1] for curve, _, _ in jobs})  # type: ignore[union-attr]
    if len(sizes) > 1 and sizes[-1] > PAD_LIMIT:
        for size in sizes:
            _update_group([job for job in jobs if job[0].track.particles.shape[1] == size])  # type: ignore[union-attr]
        return
    _update_group(jobs)


#: Clouds are padded to one size for a single find_modes call only up to this many particles;
#: larger ones are thinned to it first (mepfrnn.modes.thin: mode masses within 1/5 000; with a
#: PF of 100 000 particles on world27 this tab's step took 11 ms instead of 39).
PAD_LIMIT = 5000


def _update_group(jobs: list[tuple[AmbiguityCurve, int, int]]) -> None:
    k = max(curve.track.particles.shape[1] for curve, _, _ in jobs)  # type: ignore[union-attr]
    poses, weights = [], []
    for curve, lo, hi in jobs:
        p, w = curve.track.particles[lo:hi], curve.track.weights[lo:hi]  # type: ignore[index]
        pad = k - p.shape[1]
        poses.append(np.concatenate([p, np.repeat(p[:, :1], pad, axis=1)], axis=1))
        weights.append(np.concatenate([w, np.zeros((len(w), pad), w.dtype)], axis=1))
    modes = find_modes(
        *thin(
            torch.from_numpy(np.concatenate(poses)),
            torch.from_numpy(np.concatenate(weights)),
            PAD_LIMIT,
        )
    )
    figures = mode_ambiguity(modes)
    outside, entropy = figures.outside_mass.numpy(), figures.entropy.numpy()
    count, mass = figures.num_modes.numpy(), modes.mass.numpy()
    row = 0
    for curve, lo, hi in jobs:
        rows = slice(row, row + hi - lo)
        curve.outside[lo:hi], curve.entropy[lo:hi] = outside[rows], entropy[rows]
        curve.modes[lo:hi], curve.masses[lo:hi] = count[rows], mass[rows]
        curve.done, row = hi, row + hi - lo


@dataclass(frozen=True)
class TrajectoryTwins:
    """The twins of every true pose of one trajectory."""

    trajectory: Trajectory
    poses: np.ndarray  # (T, S, 3), NaN where invalid
    valid: np.ndarray  # (T, S) bool
    names: np.ndarray  # (S,) symmetry names
    kinds: np.ndarray  # (S,) "exact" | "local"


class AmbiguityPlot(_Chart):
    """One ambiguity figure of every enabled particle filter over steps 1..t."""

    def update(self, frame: Frame, figure: str, curves: dict[str, AmbiguityCurve]) -> None:
        shown = [f for f in frame.filters if f.slot in curves]
        if not shown:
            self.hide()
            return
        attribute, y_range = FIGURES[figure]
        x = np.arange(1, frame.t + 1, dtype=np.float64)
        ys = tuple(
            np.asarray(getattr(curves[f.slot], attribute)[: frame.t], dtype=np.float64)
            for f in shown
        )
        series = tuple(uplot.Series(label=f.name, stroke=css(f.color), width=2) for f in shown)
        key = (figure, frame.steps, *(s["label"] for s in series), *(s["stroke"] for s in series))
        y_scale = uplot.Scale(auto=False, range=y_range) if y_range else uplot.Scale(auto=True)
        self._show(
            key,
            (x, *ys),
            (uplot.Series(label="step"), *series),
            title=figure,
            scales={
                "x": uplot.Scale(time=False, auto=False, range=(1.0, float(frame.steps))),
                "y": y_scale,
            },
            legend=uplot.Legend(show=True, live=False),
        )


@register_panel
class SymmetryPanel(Panel):
    """Twin ghosts, mode colouring and the ambiguity readout and plot of one browser tab."""

    title = "Symmetry"
    icon = "GHOST"

    def build(self) -> None:
        gui = self.ctx.gui
        self._symmetries: list[Symmetry] = []
        self._ghosts: viser.BatchedMeshHandle | None = None
        self._twins: TrajectoryTwins | None = None
        self._labels: dict[str, viser.LabelHandle] = {}
        self._recolored: set[str] = set()
        self._curves: dict[str, AmbiguityCurve] = {}
        self._closed = False
        self._ambiguity_clock = Throttle(
            lambda: self._callback(self._show_latest_ambiguity), AMBIGUITY_INTERVAL_S
        )
        self._mode_kinds: dict[str, str] = {}
        self.modes_now: dict[str, Modes] = {}  # the modes drawn at the current step
        self._syncing = False
        with gui.add_folder("Twins of the true pose"):
            # Off by default: on a first look the ghosts read as extra robots (issue 12).
            self.ghosts = gui.add_checkbox(
                "Twin ghosts",
                False,
                hint="Translucent arrows where the world looks the same as at the true pose",
            )
            self.twin_info = gui.add_markdown("")
        with gui.add_folder("Modes"):
            self.color_modes = gui.add_checkbox(
                "Colour by mode",
                False,
                hint="Recolour particles by mode (heaviest first) and label each mode's mass",
            )
            self.mode_filter = gui.add_dropdown("Modes of", (ALL_FILTERS,))
            self.mode_legend = gui.add_html(_legend_html())
        self.ambiguity_folder = gui.add_folder("Ambiguity")
        with self.ambiguity_folder:
            self.live = gui.add_checkbox(
                "Live ambiguity",
                True,
                hint="Compute the figures while stepping (off: a little faster playback)",
            )
            self.readout = gui.add_html("")
            self.figure = gui.add_dropdown("Plot", tuple(FIGURES))
            self.plot = AmbiguityPlot(
                gui, self.ambiguity_folder, order=self.figure.order + 0.01, height=220
            )
        for handle in (self.ghosts, self.color_modes, self.mode_filter, self.live, self.figure):
            handle.on_update(lambda _: self._callback(self._redraw))

    # --- events -----------------------------------------------------------------------------

    def on_world(self, world: World) -> None:
        # The scene was cleared, /ext included: forget the handles.
        self._ghosts, self._labels, self._twins = None, {}, None
        self._recolored.clear()
        self._curves.clear()
        self._symmetries = world_symmetries(world)

    def on_slots(self) -> None:
        tracks = self.ctx.session.tracks
        self._mode_kinds = {t.label: kind for kind, t in tracks.items() if t.particles is not None}
        options = (ALL_FILTERS, *self._mode_kinds) if self._mode_kinds else (NO_PARTICLE_FILTER,)
        if tuple(self.mode_filter.options) != options:
            self._syncing = True  # a frame follows: no redraw from the menu's echo
            try:
                self.mode_filter.options = options  # keeps the value if still offered
            finally:
                self._syncing = False

    def on_frame(self, frame: Frame) -> None:
        self._draw_ghosts(frame)
        self._draw_modes(frame)
        self._show_ambiguity(frame)

    # --- twins ------------------------------------------------------------------------------

    def _draw_ghosts(self, frame: Frame) -> None:
        others = [s for s in self._symmetries if not s.is_identity]
        if not others:
            self.twin_info.content = "This world has no symmetry but the identity: no twins."
            self._remove_ghosts()
            return
        twins = self._trajectory_twins(frame.world)
        t = min(frame.t, len(twins.valid)) - 1
        valid = twins.valid[t]
        poses = twins.poses[t][valid]
        kinds = [str(k) for k in twins.kinds[valid]]
        names = [str(n) for n in twins.names[valid]]
        self.twin_info.content = _twin_text(names, kinds, len(others))
        if not self.ghosts.value or not len(poses):
            self._remove_ghosts()
            return
        style = Style.for_world(frame.world)
        z = WALL_HEIGHT + 0.2  # above the beacons and the truth's path
        positions = np.concatenate([poses[:, :2], np.full((len(poses), 1), z)], axis=1)
        wxyzs = yaw_wxyz(poses[:, 2])
        colors = shaded(
            np.array([GHOST_STYLE[k][0] for k in kinds]),
            np.array([GHOST_STYLE[k][1] for k in kinds]),
        )
        if self._ghosts is not None and len(self._ghosts.batched_positions) == len(poses):
            self._ghosts.batched_positions = positions
            self._ghosts.batched_wxyzs = wxyzs
            self._ghosts.batched_colors = colors
            return
        self._remove_ghosts()
        self._ghosts = add_arrows(
            self.ctx.scene, self.node("twins"), style.marker * 1.15, wxyzs, positions, colors
        )

    def _trajectory_twins(self, world: World) -> TrajectoryTwins:
        """The twins of every true pose of the shown trajectory, in one vectorised call per
        trajectory (scrubbing and replays then cost a lookup)."""
        trajectory = self.ctx.session.trajectory
        assert trajectory is not None
        cached = self._twins
        if cached is None or cached.trajectory is not trajectory:
            states = torch.as_tensor(trajectory.states, dtype=torch.float32)
            twins = twin_poses(world, states, self._symmetries, unique=True)
            cached = TrajectoryTwins(
                trajectory=trajectory,
                poses=twins.poses.numpy().astype(np.float64),
                valid=twins.valid.numpy(),
                names=np.array(twins.names),
                kinds=np.array(twins.kinds),
            )
            self._twins = cached
        return cached

    def _remove_ghosts(self) -> None:
        if self._ghosts is not None:
            self._ghosts.remove()
            self._ghosts = None

    # --- modes ------------------------------------------------------------------------------

    def _mode_slots(self, frame: Frame) -> list[FilterFrame]:
        """The filters whose particles are coloured by mode now."""
        if not self.color_modes.value:
            return []
        with_particles = [f for f in frame.filters if f.particles is not None]
        choice = self.mode_filter.value
        if choice == ALL_FILTERS:
            return with_particles
        kind = self._mode_kinds.get(choice)
        return [f for f in with_particles if f.slot == kind]

    def _draw_modes(self, frame: Frame) -> None:
        scene = self.ctx.view
        coloured = self._mode_slots(frame)
        for kind in self._recolored - {f.slot for f in coloured}:
            scene.recolor_cloud(kind, None)
        self._recolored = set()
        self.modes_now = {}
        for f in coloured:
            assert f.particles is not None and f.weights is not None
            modes = find_modes(torch.from_numpy(f.particles), torch.from_numpy(f.weights))
            self.modes_now[f.slot] = modes
            if scene.recolor_cloud(f.slot, mode_colors(modes.assignment.numpy())):
                self._recolored.add(f.slot)
        clouds = [(f.name, self.modes_now[f.slot]) for f in coloured]
        self._draw_labels(mode_labels(clouds, label_radius(frame.world)))

    def _draw_labels(self, labels: list[ModeLabel]) -> None:
        """The mode labels as scene labels modes/0, modes/1, ... (updated in place)."""
        z = WALL_HEIGHT + 0.25
        wanted = {str(i): label for i, label in enumerate(labels)}
        for key in [k for k in self._labels if k not in wanted]:
            self._labels.pop(key).remove()
        for key, label in wanted.items():
            position = (label.x, label.y, z)
            handle = self._labels.get(key)
            if handle is None:
                self._labels[key] = self.ctx.scene.add_label(
                    self.node(f"modes/{key}"),
                    label.text,
                    position=position,
                    anchor="bottom-center",
                    font_screen_scale=0.8,
                )
            else:
                handle.text = label.text
                handle.position = position

    # --- ambiguity --------------------------------------------------------------------------

    def curves(self, frame: Frame) -> dict[str, AmbiguityCurve]:
        """Up-to-date ambiguity curves of the frame's particle filters, by slot."""
        tracks = self.ctx.session.tracks
        out: dict[str, AmbiguityCurve] = {}
        for f in frame.filters:
            track = tracks.get(f.slot)
            if track is None:
                continue
            curve = self._curves.get(f.slot)
            if curve is None or curve.track is not track:
                curve = AmbiguityCurve(track)
            if track.particles is not None:
                out[f.slot] = curve
        update_curves(list(out.values()))
        self._curves = out
        return out

    def _show_ambiguity(self, frame: Frame) -> None:
        if not self.live.value:
            self.readout.content = "<i>Live ambiguity is off.</i>"
            self.plot.hide()
            return
        if not self._ambiguity_clock.ready():
            return  # shown with the latest step at the interval's end
        self._draw_ambiguity(frame)

    def _draw_ambiguity(self, frame: Frame) -> None:
        curves = self.curves(frame)
        self.readout.content = _readout_html(frame, curves)
        self.plot.update(frame, self.figure.value, curves)

    def _show_latest_ambiguity(self) -> None:
        session = self.ctx.session
        if self._closed or session.world is None or session.trajectory is None:
            return
        frame = session.frame()
        if not self.live.value:
            return
        with self.ctx.atomic():
            self._draw_ambiguity(frame)  # the throttle's own run: not asked again

    def close(self) -> None:
        self._closed = True  # a deferred update already waiting for the lock draws nothing
        self._ambiguity_clock.close()

    # --- GUI --------------------------------------------------------------------------------

    def _callback(self, fn: Callable[[], None]) -> None:
        with self.ctx.session.lock:
            if not self._syncing:
                self.ctx.guarded(fn)

    def _redraw(self) -> None:
        session = self.ctx.session
        if session.world is None or session.trajectory is None:
            return
        frame = session.frame()
        with self.ctx.atomic():
            self.on_frame(frame)
            self.ctx.resync()  # the Lab tab's legend lists the ghosts while they are drawn


def _twin_text(names: list[str], kinds: list[str], symmetries: int) -> str:
    exact = [n for n, k in zip(names, kinds, strict=True) if k == "exact"]
    local = len(names) - len(exact)
    listed = ", ".join(f"`{n}`" for n in exact) or "none"
    return (
        f"**{len(names)}** {noun_for(len(names), 'twin')} of the true pose "
        f"({counted(symmetries, 'symmetry')}): "
        f"{len(exact)} exact ({listed}), {local} local (fainter, blue)."
    )


def _legend_html() -> str:
    swatches = "".join(
        f'<span style="display:inline-block;width:0.9em;height:0.9em;border-radius:2px;'
        f'background:{css(c)};margin-right:2px" title="mode {i + 1}"></span>'
        for i, c in enumerate([*MODE_PALETTE, TAIL_COLOR])
    )
    return (
        f'<div style="font-size:0.8em">{swatches}<br/>modes by mass, heaviest first; '
        f"later ones grey</div>"
    )


def _readout_html(frame: Frame, curves: dict[str, AmbiguityCurve]) -> str:
    """Per filter: modes now, mass outside the heaviest, entropy, and the top mode masses."""
    rows = []
    t = frame.t - 1
    for f in frame.filters:
        swatch = (
            f'<span style="display:inline-block;width:0.8em;height:0.8em;'
            f'border-radius:2px;background:{css(f.color)};margin-right:0.4em"></span>'
        )
        curve = curves.get(f.slot)
        if curve is None:
            cells = '<td colspan="4"><i>no particles</i></td>'
        else:
            masses = curve.masses[t][: int(curve.modes[t])][:3]
            top = " · ".join(f"{m:.0%}" for m in masses)
            cells = (
                f'<td style="text-align:right">{int(curve.modes[t])}</td>'
                f'<td style="text-align:right">{curve.outside[t] + 0.0:.3f}</td>'
                f'<td style="text-align:right">{curve.entropy[t] + 0.0:.3f}</td>'
                f'<td style="text-align:right">{top}</td>'
            )
        rows.append(f"<tr><td>{swatch}{html.escape(f.name)}</td>{cells}</tr>")
    if not rows:
        rows.append('<tr><td colspan="5"><i>no filter enabled</i></td></tr>')
    return (
        '<div style="font-size:0.85em">'
        f"<div>step <b>{frame.t}</b> / {frame.steps}</div>"
        '<table style="width:100%;border-collapse:collapse">'
        '<tr><th style="text-align:left">filter</th><th style="text-align:right">modes</th>'
        '<th style="text-align:right">outside</th><th style="text-align:right">entropy</th>'
        '<th style="text-align:right">top masses</th></tr>' + "".join(rows) + "</table>"
        "<div><small>outside: weight outside the heaviest mode; entropy over mode masses in "
        "nats</small></div></div>"
    )
