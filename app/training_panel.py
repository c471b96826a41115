"""The Training tab: start a background training job, watch any job live, cancel it.

Jobs belong to the server (:class:`mepfrnn.lab.training.JobManager`), so every browser tab lists the
same jobs; each tab picks which one its progress bar and loss plot follow.
"""

from __future__ import annotations

import html
import math
import time
from collections.abc import Callable

import numpy as np
import viser

from mepfrnn.errors import MepfrnnError
from mepfrnn.kinds import title
from mepfrnn.lab.filters import neural_kinds
from mepfrnn.lab.panels import PanelContext
from mepfrnn.lab.plots import TrainingPlot
from mepfrnn.lab.training import JobState, TrainingJob, TrainRequest
from mepfrnn.world import World

NO_JOB = "(no jobs yet)"
STATE_COLORS = {
    JobState.RUNNING: "#2980b9",
    JobState.DONE: "#27ae60",
    JobState.FAILED: "#c0392b",
    JobState.CANCELLED: "#7f8c8d",
}


class TrainingPanel:
    """Widgets of the Training tab of one browser tab."""

    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        self.jobs = ctx.catalogs.jobs
        gui = ctx.gui
        self._syncing = False
        self._announced: set[int] = set()
        kinds = neural_kinds()
        with gui.add_folder("New job"):
            self.world = gui.add_dropdown("World", tuple(ctx.catalogs.worlds.names()) or ("-",))
            # The menu shows the models' names (mePFRNN), the request carries the kind.
            self._model_kinds = {title(k): k for k in kinds}
            self.model = gui.add_dropdown(
                "Model", tuple(self._model_kinds) or ("-",), hint="The model to train"
            )
            self.budget = gui.add_dropdown("Budget", ("epochs", "minutes"))
            # Text fields: a number field rounds and clamps in the browser (epochs 0 became 1
            # and started a job); here a nonsense value is refused with the reason.
            self.epochs = gui.add_text("Epochs", "5", hint="A whole number, 1..100000")
            self.minutes = gui.add_text(
                "Minutes", "2", visible=False, hint="Training time, 0.1..10080 minutes"
            )
            self.train_size = gui.add_text("Train trajectories", "1000", hint="A whole number")
            self.val_size = gui.add_text("Val trajectories", "200", hint="A whole number")
            self._good = {
                id(field): field.value
                for field in (self.epochs, self.minutes, self.train_size, self.val_size)
            }
            self.start = gui.add_button("Train", icon=viser.Icon.BARBELL)
        self.follow_folder = gui.add_folder("Job")
        with self.follow_folder:
            self.follow = gui.add_dropdown("Show job", (NO_JOB,))
            self.status = gui.add_markdown("")
            self.progress = gui.add_progress_bar(0.0, animated=False)
            self.cancel = gui.add_button(
                "Cancel job", icon=viser.Icon.PLAYER_STOP, color="red", disabled=True
            )
            # Charts are recreated in place: give this one the slot after the Cancel button.
            self.plot = TrainingPlot(
                gui, self.follow_folder, order=self.cancel.order + 0.01, height=200
            )
        with gui.add_folder("All jobs"):
            self.table = gui.add_html("")
        self._wire()
        self.show_jobs()

    def _wire(self) -> None:
        def on(handle: object, fn: Callable[[], object], event: str = "on_update") -> None:
            getattr(handle, event)(lambda _: self._callback(fn))

        on(self.budget, self._show_budget)
        on(self.start, self._start, "on_click")
        on(self.cancel, self._cancel, "on_click")
        on(self.follow, self.show_jobs)

    def _callback(self, fn: Callable[[], object]) -> None:
        with self.ctx.session.lock:
            if self._syncing:
                return
            self.ctx.guarded(fn)

    # --- actions ----------------------------------------------------------------------------

    def _show_budget(self) -> None:
        epochs = self.budget.value == "epochs"
        self.epochs.visible, self.minutes.visible = epochs, not epochs

    def _read(
        self, field: viser.GuiTextHandle, label: str, low: float, high: float, whole: bool
    ) -> float:
        """One field's number, or a refusal that says why (the field shows its last good
        value again)."""
        text = str(field.value).strip()
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        problem = None
        if not math.isfinite(value):
            problem = f"{label} must be a number, not '{text}'"
        elif whole and value != int(value):
            problem = f"{label} must be a whole number, not {text}"
        elif not low <= value <= high:
            problem = f"{label} must be between {low:g} and {high:g}, not {text}"
        if problem is not None:
            field.value = self._good[id(field)]
            raise MepfrnnError(problem)
        self._good[id(field)] = field.value
        return value

    def request(self) -> TrainRequest:
        """The form as a validated request (nonsense values raise one clear line)."""
        name = self.world.value
        try:
            self.ctx.catalogs.worlds.get(name)
            path = self.ctx.catalogs.worlds.path(name)
        except MepfrnnError as error:
            raise MepfrnnError(f"cannot train on '{name}': {error}") from None
        by_epochs = self.budget.value == "epochs"
        if by_epochs:
            epochs, minutes = int(self._read(self.epochs, "Epochs", 1, 100_000, True)), None
        else:
            epochs, minutes = None, self._read(self.minutes, "Minutes", 0.1, 10_080.0, False)
        train = int(self._read(self.train_size, "Train trajectories", 1, 1_000_000, True))
        val = int(self._read(self.val_size, "Val trajectories", 1, 1_000_000, True))
        model = self._model_kinds.get(self.model.value, self.model.value)
        if model not in neural_kinds():
            raise MepfrnnError(f"unknown model '{self.model.value}'")
        return TrainRequest.parse(
            world=name,
            world_path=path,
            model=model,
            epochs=epochs,
            minutes=minutes,
            train_size=train,
            val_size=val,
        )

    def _start(self) -> None:
        job = self.jobs.start(self.request())  # the monitor tells the other tabs
        self._follow(job)
        if job.state is JobState.FAILED:
            raise MepfrnnError(f"{job.label} could not start: {job.error}")
        self.ctx.notify("Training started", f"{job.label} ({job.budget})", error=False)

    def _cancel(self) -> None:
        job = self._followed()
        if job is None:
            raise MepfrnnError("no job selected")
        self.jobs.cancel(job.id)
        self.ctx.notify(
            "Cancelling", f"{job.label}: stopping (its best checkpoint so far stays)", error=False
        )

    # --- showing ----------------------------------------------------------------------------

    def _labels(self) -> dict[str, TrainingJob]:
        return {f"{j.label} ({j.state.value})": j for j in reversed(self.jobs.jobs())}

    def _followed(self) -> TrainingJob | None:
        value = self.follow.value
        for label, job in self._labels().items():
            if label == value or label.rsplit(" (", 1)[0] == value.rsplit(" (", 1)[0]:
                return job
        return None

    def _follow(self, job: TrainingJob) -> None:
        self.show_jobs(select=job)

    def show_world(self, world: World) -> None:
        """Default the form to the world the tab shows."""
        self.show_worlds()
        if world.name in self.world.options:
            self.world.value = world.name

    def show_worlds(self) -> None:
        names = tuple(self.ctx.catalogs.worlds.names()) or ("-",)
        if tuple(self.world.options) != names:
            self.world.options = names

    def show_jobs(self, select: TrainingJob | None = None) -> None:
        """Refresh the job menu, the followed job's status, bar and plot, and the table."""
        self._syncing = True
        try:
            followed = select or self._followed()
            labels = self._labels()
            options = tuple(labels) or (NO_JOB,)
            if tuple(self.follow.options) != options:
                self.follow.options = options
            if followed is None and labels:
                followed = next(iter(labels.values()))
            if followed is not None:
                self.follow.value = next(k for k, j in labels.items() if j is followed)
        finally:
            self._syncing = False
        self._show_job(followed)
        self.table.content = jobs_html(self.jobs.jobs())

    def _show_job(self, job: TrainingJob | None) -> None:
        if job is None:
            self.status.content = "No job yet: fill in the form and press **Train**."
            self.progress.value = 0.0
            self.cancel.disabled = True
            self.plot.hide()
            return
        best = job.best_val_mse
        best_text = "-" if best is None else f"{best:.4f}"
        elapsed = (job.finished or time.time()) - job.started
        lines = [
            f"**{html.escape(job.label)}** · {job.budget} · "
            f"<span style='color:{STATE_COLORS[job.state]}'>{job.state.value}</span>",
            f"epochs logged {len(job.metrics)} · best val MSE_c {best_text} · {elapsed:.0f} s",
        ]
        if job.error:
            lines.append(f"<span style='color:#c0392b'>{html.escape(job.error)}</span>")
        if job.state is not JobState.RUNNING and job.has_checkpoint:
            lines.append(f"checkpoint: `{job.out_dir.name}`")
        self.status.content = "<br/>".join(lines)
        self.progress.value = round(100.0 * job.progress, 1)
        self.progress.color = "red" if job.state is JobState.FAILED else None
        self.cancel.disabled = job.state is not JobState.RUNNING
        m = job.metrics

        def column(values: list[float | None]) -> np.ndarray:
            return np.array([np.nan if v is None else v for v in values], dtype=np.float64)

        self.plot.update(
            column([r.epoch for r in m]),
            column([r.train_loss for r in m]),
            column([r.val_mse_c for r in m]),
            job.label,
        )

    def announce(self, job: TrainingJob) -> None:
        """Tell this tab a job ended (once per job)."""
        if job.id in self._announced or job.state is JobState.RUNNING:
            return
        self._announced.add(job.id)
        if job.state is JobState.FAILED:
            self.ctx.notify("Training failed", f"{job.label}: {job.error}")
            return
        where = ""
        world = self.ctx.session.world
        if job.has_checkpoint and world is not None and world.name == job.request.world:
            where = f" Its checkpoint is in the {title(job.request.model)} menu."
        verb = "finished" if job.state is JobState.DONE else "cancelled"
        self.ctx.notify(f"Training {verb}", f"{job.label} {verb}.{where}", error=False)


def jobs_html(jobs: list[TrainingJob]) -> str:
    """All jobs as a compact table: state, progress, best validation MSE_c, error."""
    if not jobs:
        return "<i>no jobs yet</i>"
    rows = []
    for j in reversed(jobs):
        best = j.best_val_mse
        error = f"<br/><small>{html.escape(j.error)}</small>" if j.error else ""
        rows.append(
            f"<tr><td>{html.escape(j.label)}<br/><small>{html.escape(j.budget)}</small></td>"
            f"<td style='color:{STATE_COLORS[j.state]}'>{j.state.value}{error}</td>"
            f"<td style='text-align:right'>{100 * j.progress:.0f}%</td>"
            f"<td style='text-align:right'>{'-' if best is None else f'{best:.3f}'}</td></tr>"
        )
    return (
        "<table style='width:100%;font-size:0.8em;border-collapse:collapse'>"
        "<tr><th style='text-align:left'>job</th><th style='text-align:left'>state</th>"
        "<th style='text-align:right'>done</th><th style='text-align:right'>val MSE_c</th></tr>"
        + "".join(rows)
        + "</table>"
    )
