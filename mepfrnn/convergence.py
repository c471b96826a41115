"""Convergence of training runs: validation MSE_c against CPU-minutes, one line per run, so a
reader sees whether a model had stopped improving when its budget ran out.

``write_convergence`` reads ``<root>/<world>/<model>/metrics.jsonl`` for every model kind and
writes ``<out>/<world>-convergence.png`` and the data beside it, ``<world>-convergence.csv``
(model, epoch, cpu_minutes, val_mse_c, best_val_mse_c, machine). Runs logged before CPU time was
recorded fall back to wall-clock seconds. A CPU-minute buys different work on different
machines, so the data says where each epoch ran (empty where the log predates that field).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from mepfrnn.atomic import atomic_write_text
from mepfrnn.kinds import COLORS
from mepfrnn.models import MODEL_CLASSES
from mepfrnn.plots import Series, plot_lines
from mepfrnn.train import METRICS_NAME, EpochMetrics, read_metrics


@dataclass(frozen=True)
class Curve:
    """One run's validation curve."""

    label: str
    kind: str
    epochs: list[int]
    cpu_minutes: list[float]
    val_mse_c: list[float]
    best_val_mse_c: list[float]
    machines: list[str]  # where each epoch ran ("" where the log does not say)


def curve(label: str, kind: str, lines: list[EpochMetrics]) -> Curve:
    kept = [line for line in lines if line.val_mse_c is not None]
    minutes = [(line.cpu_seconds or line.seconds) / 60.0 for line in kept]
    return Curve(
        label,
        kind,
        [line.epoch for line in kept],
        minutes,
        [float(line.val_mse_c or 0.0) for line in kept],
        [float(line.best_val_mse_c or line.val_mse_c or 0.0) for line in kept],
        [line.machine or "" for line in kept],
    )


def world_curves(root: Path, world: str) -> list[Curve]:
    """The curves of every model kind trained on ``world`` under ``root`` (missing: left out)."""
    found = []
    for kind in MODEL_CLASSES:
        lines = read_metrics(Path(root) / world / kind / METRICS_NAME)
        if lines:
            found.append(curve(kind, kind, lines))
    return found


def curves_csv(curves: list[Curve]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["model", "epoch", "cpu_minutes", "val_mse_c", "best_val_mse_c", "machine"])
    for c in curves:
        rows = zip(c.epochs, c.cpu_minutes, c.val_mse_c, c.best_val_mse_c, c.machines, strict=True)
        for epoch, minutes, val, best, machine in rows:
            numbers = [f"{minutes:.3f}", f"{val:.5g}", f"{best:.5g}"]
            writer.writerow([c.label, epoch, *numbers, machine])
    return out.getvalue()


PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]


def plot_curves(curves: list[Curve], path: Path, title: str) -> None:
    """Models in their lab colours; variants of one model in a palette."""
    by_kind = len({c.kind for c in curves}) == len(curves)
    series = [
        Series(
            c.label,
            c.cpu_minutes,
            c.val_mse_c,
            COLORS.get(c.kind, (127, 127, 127)) if by_kind else PALETTE[i % len(PALETTE)],
        )
        for i, c in enumerate(curves)
    ]
    plot_lines(series, path, title, "training CPU-minutes (1 thread)", "validation MSE_c (log)")


def write_convergence(root: Path, world: str, out_dir: Path) -> list[Path]:
    """The figure and its data for one world; nothing is written when no run has logged."""
    curves = world_curves(root, world)
    if not curves:
        return []
    out_dir = Path(out_dir)
    png, table = out_dir / f"{world}-convergence.png", out_dir / f"{world}-convergence.csv"
    atomic_write_text(table, curves_csv(curves))
    plot_curves(curves, png, f"{world}: validation MSE_c against training time")
    return [png, table]


def best_within(c: Curve, minutes: float) -> float | None:
    """The best validation MSE_c a run had reached after ``minutes`` CPU-minutes (None: it
    logged no epoch by then). The epoch a budget cut ends a little past it (its validation
    runs after the cut), so 3 % of slack is allowed."""
    limit = minutes * 1.03
    reached = [v for m, v in zip(c.cpu_minutes, c.val_mse_c, strict=True) if m <= limit]
    return min(reached) if reached else None
