"""The Failures tab: search trajectories on which a filter settled on a wrong twin, and load
any of them into the viewer with one click.

**Run search** starts :func:`mepfrnn.failures.find_failures` for the chosen enabled filter (its
current configuration, a fresh instance of it) in the current world on N trajectories, in a
background thread of this tab: the GUI and the session stay responsive (the thread never holds
the session lock while it computes), a progress bar follows the finder's progress callback,
**Cancel** stops it at its next chunk, and one tab runs one search at a time. Each failure found
becomes a button (trajectory index, final error, the twin's symmetry, commit step), and so does
each run *lost elsewhere* (a large final error near no twin; the first :data:`MAX_LISTED` are
replayed alone by the finder, those lost alone too are listed). Clicking one regenerates that
trajectory exactly (:func:`mepfrnn.failures.failure_trajectory`), replays every enabled filter on
it with the run's filter seed (so the searched filter fails the same way) and shows the step at
which the filter committed to the twin, or from which its error stayed large.
"""

from __future__ import annotations

import html
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import torch
import viser

from mepfrnn.errors import MepfrnnError
from mepfrnn.failures import (
    Failure,
    FailureSearch,
    LostRun,
    failure_trajectory,
    find_failures,
)
from mepfrnn.lab.filters import SlotConfig
from mepfrnn.lab.history import Trajectory
from mepfrnn.lab.panels import Panel, register_panel
from mepfrnn.lab.scene import WALL_HEIGHT
from mepfrnn.lab.session import Frame, parse_seed
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.symmetry import world_symmetries
from mepfrnn.world import World

log = logging.getLogger(__name__)

MAX_TRAJECTORIES = 5000
DEFAULT_TRAJECTORIES = 100
#: Trajectories per filter chunk: small enough for a lively progress bar and a quick cancel.
CHUNK_SIZE = 32
#: At most this many failures, and this many lost runs, get a button (the counts say how many
#: there are); the finder replays at most this many lost runs alone.
MAX_LISTED = 40
NO_FILTER = "(enable a filter in the Lab tab)"
FAILURE_COLOR = (192, 41, 66)


class SearchState(Enum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class SearchCancelled(Exception):
    """Raised from the progress callback to stop the finder."""


@dataclass
class SearchJob:
    """One background failure search of one tab."""

    slot: SlotConfig  # the searched filter's slot as it was when the search started
    spec: str
    label: str
    world: World
    sim: SimConfig
    n: int
    seed: int
    cancel: threading.Event = field(default_factory=threading.Event)
    state: SearchState = SearchState.RUNNING
    progress: float = 0.0
    started: float = field(default_factory=time.monotonic)
    finished: float | None = None
    result: FailureSearch | None = None
    error: str | None = None

    @property
    def elapsed(self) -> float:
        return (self.finished or time.monotonic()) - self.started


def parse_count(value: object) -> int:
    """The number of trajectories typed by the user: a whole number in 1..MAX_TRAJECTORIES
    (the field is text, so the browser never rounds or clamps what was typed)."""
    if isinstance(value, str):
        text = value.strip()
        try:
            value = int(text)
        except ValueError:
            try:
                value = float(text)
            except ValueError:
                raise MepfrnnError(
                    f"the number of trajectories must be a whole number, not '{text}'"
                ) from None
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or int(value) != value
    ):
        raise MepfrnnError(f"the number of trajectories must be a whole number, not {value}")
    if not 1 <= value <= MAX_TRAJECTORIES:
        raise MepfrnnError(
            f"the number of trajectories must be between 1 and {MAX_TRAJECTORIES}, not {value}"
        )
    return int(value)


def shown_step(run: Failure | LostRun) -> int:
    """The viewer's time step (1..T) a loaded run opens at: a failure's commit step; a lost
    run's lost step, or its last step when it never came near the truth (lost step 0, where
    step 1 would show nothing yet). Both index the estimates from 0, the viewer's step t
    shows the pose after t steps: hence the + 1."""
    if isinstance(run, Failure):
        return run.commit_step + 1
    return run.lost_from or run.steps


def _error_text(error: float | None) -> str:
    return "diverged" if error is None else f"error {error:.2f}"


def lost_label(run: LostRun) -> str:
    """A lost run's button text: trajectory index, final error and the step from which the
    error stayed large (seeds in the hint)."""
    when = "never localized" if run.lost_from is None else f"lost from step {run.lost_from}"
    return f"#{run.index} · lost elsewhere · {_error_text(run.final_error)} · {when}"


def failure_label(failure: Failure) -> str:
    """A failure's button text: trajectory index, twin, final error and commit step (as the
    viewer's time step 1..T; the twin's kind and seeds are in the button's hint)."""
    return (
        f"#{failure.index} · {failure.twin} · error {failure.final_error:.2f} · "
        f"step {failure.commit_step + 1}"
    )


@register_panel
class FailuresPanel(Panel):
    """The failure search of one browser tab and its list of loadable failures."""

    title = "Failures"
    icon = "BUG"

    def build(self) -> None:
        gui = self.ctx.gui
        self.job: SearchJob | None = None
        self._thread: threading.Thread | None = None
        self._kinds: dict[str, str] = {}
        self.buttons: list[tuple[viser.GuiButtonHandle, Failure]] = []
        self.lost_buttons: list[tuple[viser.GuiButtonHandle, LostRun]] = []
        self.loaded: Failure | LostRun | None = None
        with gui.add_folder("Search"):
            gui.add_markdown(
                "Runs the filter on N fresh trajectories of this world and lists those where "
                "it ended on a wrong **twin** of the true pose, and those where it got "
                "**lost elsewhere** (far from the truth and from every twin)."
            )
            self.filter = gui.add_dropdown("Filter", (NO_FILTER,))
            # Text, not a number field: a number field rounds and clamps in the browser
            # (0 became 1, 2.5 became 2, 6000 became 5000) where the value must be refused.
            self.count = gui.add_text(
                "Trajectories",
                str(DEFAULT_TRAJECTORIES),
                hint=f"How many trajectories to search (one batch), 1..{MAX_TRAJECTORIES}",
            )
            self._good_count, self._good_seed = str(DEFAULT_TRAJECTORIES), "0"
            self.seed = gui.add_text(
                "Search seed", "0", hint="Seed of the batch: same seed, same trajectories"
            )
            self.run = gui.add_button("Run search", icon=viser.Icon.SEARCH)
            self.cancel = gui.add_button(
                "Cancel search", icon=viser.Icon.PLAYER_STOP, color="red", disabled=True
            )
            self.progress = gui.add_progress_bar(0.0, animated=False)
            self.status = gui.add_markdown("No search yet.")
        self.results = gui.add_folder("Failures found")
        with self.results:
            self.summary = gui.add_markdown("")
        self.lost_folder = gui.add_folder("Lost elsewhere")
        with self.lost_folder:
            self.lost_summary = gui.add_markdown("")
        self.run.on_click(lambda _: self._callback(self.start))
        self.cancel.on_click(lambda _: self._callback(self.stop))

    # --- events -----------------------------------------------------------------------------

    def on_world(self, world: World) -> None:
        """Failures belong to their world: a world switch stops the search and clears them."""
        if self.job is not None:
            self.job.cancel.set()
        self.job = None
        self.loaded = None
        self._clear_results()
        self.progress.value = 0.0
        self.cancel.disabled = True
        self.status.content = f"No search yet in **{html.escape(world.name)}**."

    def on_slots(self) -> None:
        tracks = self.ctx.session.tracks
        self._kinds = {track.label: kind for kind, track in tracks.items()}
        options = tuple(self._kinds) or (NO_FILTER,)
        if tuple(self.filter.options) != options:
            self.filter.options = options

    def close(self) -> None:
        if self.job is not None:
            self.job.cancel.set()

    def on_frame(self, frame: Frame) -> None:
        """While a loaded run is shown: the searched filter's estimate -> truth as a line;
        for a twin failure the wrong twin it settled on as a highlighted marker with its
        name, for a run lost elsewhere the estimate labelled so."""
        scene = self.ctx.scene
        run, estimate = self._shown_run(frame)
        if run is None or estimate is None or not np.isfinite(estimate[:2]).all():
            scene.remove_by_name(self.node("overlay"))
            return
        z = WALL_HEIGHT + 0.2
        scene.add_line_segments(
            self.node("overlay/error"),
            np.array([[[*estimate[:2], z], [*frame.true_pose[:2], z]]]),
            FAILURE_COLOR,
            thickness=0.08,
        )
        if isinstance(run, Failure):
            scene.remove_by_name(self.node("overlay/lost"))
            self._draw_twin(frame, run, z)
        else:
            scene.remove_by_name(self.node("overlay/twin"))
            scene.add_label(
                self.node("overlay/lost"),
                "lost elsewhere",
                position=(float(estimate[0]), float(estimate[1]), z),
                anchor="bottom-center",
            )

    def _shown_run(self, frame: Frame) -> tuple[Failure | LostRun | None, np.ndarray | None]:
        """The loaded run if the viewer still shows its trajectory, and the searched filter's
        estimate (x, y, heading) at the frame (None when that filter is off)."""
        run, job = self.loaded, self.job
        trajectory = self.ctx.session.trajectory
        if (
            run is None
            or job is None
            or trajectory is None
            or trajectory.filter_seed != run.filter_seed
            or trajectory.seed != run.batch_seed
        ):
            return None, None
        estimate = next((f.estimate for f in frame.filters if f.slot == job.slot.kind), None)
        return run, None if estimate is None else np.asarray(estimate, dtype=np.float64)

    def _draw_twin(self, frame: Frame, failure: Failure, z: float) -> None:
        """The wrong twin of the shown true pose (the failure's symmetry), highlighted."""
        scene = self.ctx.scene
        symmetry = next(s for s in world_symmetries(frame.world) if s.name == failure.twin)
        twin = symmetry.apply(torch.as_tensor(frame.true_pose, dtype=torch.float32)).numpy()
        scene.add_icosphere(
            self.node("overlay/twin"),
            radius=0.35,
            color=FAILURE_COLOR,
            opacity=0.45,
            position=(float(twin[0]), float(twin[1]), z),
        )
        scene.add_label(
            self.node("overlay/twin/label"),
            f"wrong twin ({failure.twin})",
            position=(0.0, 0.45, 0.0),
            anchor="bottom-center",
        )

    # --- actions (GUI callbacks, under the session lock) ------------------------------------

    def _callback(self, fn: Callable[[], None]) -> None:
        with self.ctx.session.lock:
            self.ctx.guarded(fn)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start a search with the form's values (one per tab at a time)."""
        if self.running:
            raise MepfrnnError("a failure search is already running in this tab: cancel it first")
        try:
            n = parse_count(self.count.value)
        except MepfrnnError:
            self.count.value = self._good_count  # the last good value, shown again
            raise
        self._good_count = str(n)
        try:
            seed = parse_seed(self.seed.value)
        except MepfrnnError:
            self.seed.value = self._good_seed
            raise
        self._good_seed = str(seed)
        session = self.ctx.session
        kind = self._kinds.get(self.filter.value)
        track = session.tracks.get(kind) if kind is not None else None
        if kind is None or track is None or session.world is None:
            raise MepfrnnError("enable the filter to search in the Lab tab first")
        job = SearchJob(
            slot=session.slots[kind],
            spec=track.spec,
            label=track.label,
            world=session.world,
            sim=session.sim,
            n=n,
            seed=seed,
        )
        self.job = job
        self._clear_results()
        self.progress.value = 0.0
        self.cancel.disabled = False
        self.status.content = self._status(job)
        self._thread = threading.Thread(
            target=self._work, args=(job,), name="failure-search", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Cancel the running search (it stops at its next chunk)."""
        if not self.running or self.job is None:
            raise MepfrnnError("no failure search is running")
        self.job.cancel.set()
        self.cancel.disabled = True
        self.status.content = f"Cancelling {html.escape(self.job.label)} ..."

    def load(self, run: Failure | LostRun) -> None:
        """Show one listed run (a twin failure or a lost one): its trajectory regenerated,
        every filter replayed on it with the run's filter seed, at :func:`shown_step`."""
        job = self.job
        session = self.ctx.session
        if job is None or job.result is None or session.world is None:
            raise MepfrnnError("this run belongs to an old search: run the search again")
        search = job.result
        world = session.world
        if world.fingerprint() != search.world_fingerprint:
            raise MepfrnnError(f"this run was found in world '{search.world}', not '{world.name}'")
        self._restore_slot(job)
        sims = failure_trajectory(world, search, run)
        trajectory = Trajectory.from_batch(sims, seed=run.batch_seed, filter_seed=run.filter_seed)
        self.ctx.player.pause()
        self.loaded = run
        session.show_trajectory(trajectory, time=shown_step(run))
        self.ctx.resync()
        if isinstance(run, Failure):
            title = "Failure loaded"
            what = f"on the {run.twin} twin from step {run.commit_step + 1}"
        else:
            title = "Lost run loaded"
            what = f"lost elsewhere, {_error_text(run.final_error)} at the end"
            if run.lost_from is not None:
                what += f", error large from step {run.lost_from}"
        self.ctx.notify(
            title,
            f"{job.label}, trajectory #{run.index}: {what} (step {shown_step(run)} shown).",
            error=False,
        )

    def _restore_slot(self, job: SearchJob) -> None:
        """Set the searched filter's slot back to the searched configuration if it was
        changed or switched off, so the replay is the run that was found."""
        session = self.ctx.session
        slot = session.slots.get(job.slot.kind)
        if slot is None or not slot.enabled or slot.spec != job.spec:
            session.configure(
                job.slot.kind,
                enabled=True,
                particles=job.slot.particles if job.slot.classical else None,
                checkpoint=job.slot.checkpoint if not job.slot.classical else "",
            )

    # --- the background search --------------------------------------------------------------

    def _work(self, job: SearchJob) -> None:
        """The search thread: never holds the session lock while computing."""

        def progress(done: int, total: int) -> None:
            if job.cancel.is_set():
                raise SearchCancelled
            job.progress = done / max(total, 1)
            if job is self.job:
                self.progress.value = round(100.0 * job.progress, 1)
                self.status.content = self._status(job)

        result: FailureSearch | None = None
        error: str | None = None
        try:
            filt = build_filter(job.spec, job.world, job.sim, device=self.ctx.session.device)
            result = find_failures(
                filt,
                job.n,
                seed=job.seed,
                max_lost=MAX_LISTED,
                progress=progress,
                chunk_size=CHUNK_SIZE,
            )
            state = SearchState.DONE
        except SearchCancelled:
            state = SearchState.CANCELLED
        except MepfrnnError as problem:
            state, error = SearchState.FAILED, str(problem)
        except Exception as problem:  # a bug: report it, keep serving
            log.exception("failure search failed")
            state, error = SearchState.FAILED, f"{type(problem).__name__}: {problem}"
        with self.ctx.session.lock:  # the job ends once its results are shown
            job.result, job.error, job.finished = result, error, time.monotonic()
            if job is self.job:  # not superseded by a world switch
                self._finish(job, state)
            job.state = state  # last: whoever polls the state sees the results shown

    def _finish(self, job: SearchJob, state: SearchState) -> None:
        self.cancel.disabled = True
        self.status.content = self._status(job, state)
        if state is SearchState.DONE:
            self.progress.value = 100.0
            assert job.result is not None
            self._show_results(job, job.result)
            found, lost = len(job.result.failures), len(job.result.lost)
            self.ctx.notify(
                "Failure search finished",
                f"{job.label}: {found} of {job.n} trajectories ended on a wrong twin, "
                f"{lost} lost elsewhere.",
                error=False,
            )
        elif state is SearchState.FAILED:
            self.progress.value = 0.0
            self.ctx.notify("Failure search failed", job.error or "unknown error")
        else:
            self.ctx.notify("Failure search cancelled", job.label, error=False)

    # --- showing ----------------------------------------------------------------------------

    def _status(self, job: SearchJob, state: SearchState | None = None) -> str:
        state = state or job.state
        head = (
            f"**{html.escape(job.label)}** in {html.escape(job.world.name)} · {job.n} "
            f"trajectories · seed {job.seed}"
        )
        if state is SearchState.RUNNING:
            return f"{head}<br/>searching ... {100 * job.progress:.0f}% ({job.elapsed:.0f} s)"
        if state is SearchState.FAILED:
            return f"{head}<br/><span style='color:#c0392b'>{html.escape(job.error or '')}</span>"
        if state is SearchState.CANCELLED:
            return f"{head}<br/>cancelled after {job.elapsed:.1f} s"
        search = job.result
        assert search is not None
        return (
            f"{head}<br/>done in {job.elapsed:.1f} s: {search.num_wrong} wrong at the end, "
            f"**{len(search.failures)}** on a wrong twin, **{len(search.lost)}** lost elsewhere "
            f"(far from every twin){_unreproduced_text(search)}"
        )

    def _show_results(self, job: SearchJob, search: FailureSearch) -> None:
        self._clear_results()
        self._show_failures(job, search)
        self._show_lost(search)

    def _show_failures(self, job: SearchJob, search: FailureSearch) -> None:
        failures = search.failures
        if not failures:
            self.summary.content = "No trajectory ended on a wrong twin."
            return
        listed = f" The first {MAX_LISTED} are listed." if len(failures) > MAX_LISTED else ""
        self.summary.content = (
            f"{_count(len(failures), 'failure')} of {html.escape(job.label)} (trajectory, "
            f"twin, final error, commit step); click one to load it at its commit step.{listed}"
        )
        with self.results:
            for failure in failures[:MAX_LISTED]:
                hint = (
                    f"trajectory {failure.index} of batch seed {failure.batch_seed}: "
                    f"on the {failure.twin_kind} twin '{failure.twin}' from step "
                    f"{failure.commit_step + 1}, final error {failure.final_error:.2f}, "
                    f"filter seed {failure.filter_seed}"
                )
                button = self._button(failure_label(failure), hint, failure)
                self.buttons.append((button, failure))

    def _show_lost(self, search: FailureSearch) -> None:
        self.lost_summary.content = _lost_text(search)
        threshold = search.criteria.error_threshold
        with self.lost_folder:
            for run in search.lost_runs[:MAX_LISTED]:
                hint = (
                    f"trajectory {run.index} of batch seed {run.batch_seed}: error above "
                    f"{threshold:g} from step {run.lost_from or 1} to the end, "
                    f"{_error_text(run.final_error)} at the end, near no twin; filter seed "
                    f"{run.filter_seed}; opens at step {shown_step(run)}"
                )
                button = self._button(lost_label(run), hint, run)
                self.lost_buttons.append((button, run))

    def _button(self, label: str, hint: str, run: Failure | LostRun) -> viser.GuiButtonHandle:
        """One listed run's button (in the current folder): a click loads it."""
        button = self.ctx.gui.add_button(label, icon=viser.Icon.ARROW_RIGHT, hint=hint)
        button.on_click(lambda _: self._callback(lambda: self.load(run)))
        return button

    def _clear_results(self) -> None:
        for button, _ in [*self.buttons, *self.lost_buttons]:
            button.remove()
        self.buttons, self.lost_buttons = [], []
        self.summary.content = ""
        self.lost_summary.content = ""


def _unreproduced_text(search: FailureSearch) -> str:
    """The status line's "not reproduced alone" part, explained in plain words (empty when
    every replayed run reproduced)."""
    parts = []
    if search.num_unreproduced:
        parts.append(_count(search.num_unreproduced, "twin ending"))
    if search.num_lost_unreproduced:
        parts.append(
            f"{search.num_lost_unreproduced} of the {search.num_lost_tried} lost runs replayed"
        )
    if not parts:
        return ""
    return (
        f".<br/>Not reproduced alone: {' and '.join(parts)}. The batch pass saw such a run "
        "end wrong, but a rerun of that trajectory alone did not: the filter draws different "
        "random numbers in a batch than in a single run, so that ending was chance, and it "
        "is not listed (a listed run fails the same way every time it is loaded)."
    )


def _lost_text(search: FailureSearch) -> str:
    """What the "Lost elsewhere" list holds."""
    lost = len(search.lost)
    if not lost:
        return "No run was lost elsewhere."
    what = (
        f"{_count(lost, 'run')} ended more than {search.criteria.error_threshold:g} units from "
        "the truth and near no twin: the filter lost the robot rather than mistaking it for a "
        "twin."
    )
    tried = search.num_lost_tried
    scope = "all" if tried == lost else f"the first {tried}"
    listed = len(search.lost_runs)
    if search.verified:
        replayed = f" Replayed alone: {scope}; {listed} stayed lost"
    else:
        replayed = f" Listed as the batch pass saw them: {scope}"
    if not listed:
        return f"{what}{replayed}, so none is listed."
    return (
        f"{what}{replayed} (trajectory, final error, the step from which the error stayed "
        "large); click one to replay it there."
    )


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"
