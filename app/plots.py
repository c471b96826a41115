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


class ErrorPlot(_Chart):
    """xy error of every enabled filter over steps 1..t, on a fixed 1..T axis."""

    def update(self, frame: Frame) -> None:
        if not frame.filters:
            self.hide()
            return
        x = np.arange(1, frame.t + 1, dtype=np.float64)
        ys = tuple(np.asarray(f.errors, dtype=np.float64) for f in frame.filters)
        series = tuple(
            uplot.Series(label=f.name, stroke=css(f.color), width=2) for f in frame.filters
        )
        key = (frame.steps, *(s["label"] for s in series), *(s["stroke"] for s in series))
        self._show(
            key,
            (x, *ys),
            (uplot.Series(label="step"), *series),
            title="xy error per step",
            scales={
                "x": uplot.Scale(time=False, auto=False, range=(1.0, float(frame.steps))),
                "y": uplot.Scale(auto=True),
            },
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
                uplot.Series(label="train loss", stroke="rgb(41, 128, 185)", width=2),
                uplot.Series(label="val MSE_c", stroke="rgb(230, 126, 34)", width=2),
            ),
            title=label,
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
            legend=uplot.Legend(show=True, live=False),
        )
