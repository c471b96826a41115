"""uPlot charts in the GUI: error against time for the enabled filters, and a training job's
loss and validation MSE_c against epoch.

A chart is rebuilt (same place, same order) only when its series change; otherwise only its
data is replaced, which is cheap enough to do every step.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import viser
import viser.uplot as uplot

from mepfrnn.lab.session import Frame


def css(color: Sequence[int]) -> str:
    r, g, b = (int(c) for c in color[:3])
    return f"rgb({r}, {g}, {b})"


class _Chart:
    """A uPlot handle in a fixed container and order, recreated when its series change."""

    def __init__(self, gui: viser.GuiApi, container: object, order: float, height: int) -> None:
        self.gui = gui
        self.container = container  # a folder or tab handle, entered to place the chart
        self.order = order
        self.height = height
        self.handle: viser.GuiUplotHandle | None = None
        self._series_key: tuple[object, ...] | None = None

    def _show(
        self,
        key: tuple[object, ...],
        data: tuple[np.ndarray, ...],
        series: tuple[uplot.Series, ...],
        **options: object,
    ) -> None:
        if self.handle is not None and key == self._series_key:
            self.handle.data = data
            self.handle.visible = True
            return
        if self.handle is not None:
            self.handle.remove()
        with self.container:  # type: ignore[attr-defined]
            self.handle = self.gui.add_uplot(
                data,
                series,
                order=self.order,
                height=self.height,
                **options,  # type: ignore[arg-type]
            )
        self._series_key = key

    def hide(self) -> None:
        if self.handle is not None:
            self.handle.visible = False

    def remove(self) -> None:
        if self.handle is not None:
            self.handle.remove()
            self.handle = None
            self._series_key = None


def nice_ceiling(value: float) -> float:
    """The smallest of 1, 2, 2.5, 5 times a power of ten at or above ``value`` (> 0)."""
    if not np.isfinite(value) or value <= 0:
        return 1.0
    power = 10.0 ** np.floor(np.log10(value))
    for step in (1.0, 2.0, 2.5, 5.0, 10.0):
        if step * power >= value * (1 - 1e-9):
            return float(step * power)
    return float(10 * power)


NOW_COLOR = "rgb(120, 120, 120)"


class ErrorPlot(_Chart):
    """xy error of every enabled filter over steps 1..t, on fixed axes: x 1..T, y 0 to the
    largest error recorded in the whole run (rounded up), so the curve does not jump while
    scrubbing; a grey vertical line marks the shown step."""

    def update(self, frame: Frame) -> None:
        if not frame.filters:
            self.hide()
            return
        t = frame.t
        top = nice_ceiling(max(f.error_max for f in frame.filters))
        # The shown step appears twice on x: the marker runs from 0 to the top between the
        # two (uPlot draws a vertical segment; the filters' curves repeat their value there).
        x = np.concatenate([np.arange(1, t + 1), [t]]).astype(np.float64)
        ys = tuple(
            np.concatenate([np.asarray(f.errors, dtype=np.float64), [f.errors[-1]]])
            for f in frame.filters
        )
        now = np.full(t + 1, np.nan)
        now[-2:] = (0.0, top)
        series = tuple(
            uplot.Series(label=f.name, stroke=css(f.color), width=2) for f in frame.filters
        )
        key = (
            frame.steps,
            top,
            *(s["label"] for s in series),
            *(s["stroke"] for s in series),
        )
        self._show(
            key,
            (x, *ys, now),
            (
                uplot.Series(label="step"),
                *series,
                uplot.Series(label="now", stroke=NOW_COLOR, width=1, dash=(4.0, 3.0)),
            ),
            title="xy error per step",
            scales={
                "x": uplot.Scale(time=False, auto=False, range=(1.0, float(frame.steps))),
                "y": uplot.Scale(auto=False, range=(0.0, top)),
            },
            axes=(uplot.Axis(label="step"), uplot.Axis(label="xy error (world units)")),
            legend=uplot.Legend(show=True, live=False),
        )


class EssPlot(_Chart):
    """Effective sample size over K of every enabled particle filter, steps 1..t, on fixed
    axes (1..T, 0..1): 1 is a uniform cloud, near 0 a cloud one particle dominates."""

    def update(self, frame: Frame) -> None:
        shown = [f for f in frame.filters if f.ess_path is not None and f.particles is not None]
        if not shown:
            self.hide()
            return
        x = np.arange(1, frame.t + 1, dtype=np.float64)
        ys = tuple(
            np.asarray(f.ess_path, dtype=np.float64) / max(len(f.particles), 1) for f in shown
        )
        series = tuple(uplot.Series(label=f.name, stroke=css(f.color), width=2) for f in shown)
        key = (frame.steps, *(s["label"] for s in series), *(s["stroke"] for s in series))
        self._show(
            key,
            (x, *ys),
            (uplot.Series(label="step"), *series),
            title="ESS / K per step",
            scales={
                "x": uplot.Scale(time=False, auto=False, range=(1.0, float(frame.steps))),
                "y": uplot.Scale(auto=False, range=(0.0, 1.0)),
            },
            axes=(uplot.Axis(label="step"), uplot.Axis(label="ESS / K")),
            legend=uplot.Legend(show=True, live=False),
        )


class TrainingPlot(_Chart):
    """A training job's training loss and validation MSE_c per epoch."""

    def update(
        self, epochs: np.ndarray, train_loss: np.ndarray, val_mse: np.ndarray, label: str
    ) -> None:
        if len(epochs) == 0:  # nothing logged yet
            self.hide()
            return
        self._show(
            (label,),
            (epochs.astype(np.float64), train_loss.astype(np.float64), val_mse.astype(np.float64)),
            (
                uplot.Series(label="epoch"),
                uplot.Series(label="train loss", stroke="rgb(41, 128, 185)", width=2, scale="loss"),
                uplot.Series(label="val MSE_c", stroke="rgb(230, 126, 34)", width=2, scale="mse"),
            ),
            title=label,
            # Loss and MSE_c have different units and sizes: each its own axis (loss left,
            # MSE_c right); epochs are whole numbers.
            scales={
                "x": uplot.Scale(time=False, auto=True),
                "loss": uplot.Scale(auto=True),
                "mse": uplot.Scale(auto=True),
            },
            axes=(
                uplot.Axis(label="epoch", incrs=(1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)),
                uplot.Axis(scale="loss", label="train loss", stroke="rgb(41, 128, 185)"),
                uplot.Axis(
                    scale="mse",
                    label="val MSE_c",
                    side=1,
                    grid={"show": False},
                    stroke="rgb(230, 126, 34)",
                ),
            ),
            legend=uplot.Legend(show=True, live=False),
        )
