"""Progress of long commands: the library reports through callbacks, the commands draw bars.

Library functions (:func:`mepfrnn.simulate.simulate`, :func:`mepfrnn.evaluate.evaluate_filter`,
:func:`mepfrnn.train.train`, the failure search) take a ``progress`` callback and never draw.
The commands turn those calls into `tqdm <https://tqdm.github.io>`_ bars on stderr (rate, ETA),
drawn on a terminal and with ``--progress`` also when piped. tqdm comes with viser already; a
maintained bar beats a hand-written one (resizing, rate smoothing, notebooks).
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from tqdm import tqdm

#: ``progress(done, total, note)``: ``done`` of ``total`` units, with a short note (e.g. loss).
ProgressCallback = Callable[[int, int, str], None]


class Progress:
    """A tqdm bar on stderr; quiet when stderr is not a terminal unless ``force``."""

    def __init__(self, total: int, label: str = "", force: bool = False, unit: str = "it") -> None:
        self.enabled = force or sys.stderr.isatty()
        self._bar = tqdm(
            total=max(total, 1),
            desc=label,
            unit=unit,
            disable=not self.enabled,
            file=sys.stderr,
            dynamic_ncols=True,
            leave=True,
        )

    def update(self, done: int, suffix: str = "") -> None:
        """Set the bar to ``done`` units (absolute, not an increment) with a note."""
        self._bar.update(done - self._bar.n)
        if suffix:
            self._bar.set_postfix_str(suffix, refresh=False)

    def __call__(self, done: int, total: int, note: str = "") -> None:
        """The bar as a :data:`ProgressCallback` (or a ``progress(done, total)`` one)."""
        if total != self._bar.total:
            self._bar.total = max(total, 1)
        self.update(done, note)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self._bar.close()


class Bars:
    """A :data:`ProgressCallback` that opens a new bar whenever the count starts over (one bar
    per training epoch), labelled by ``label(n)`` for the n-th bar."""

    def __init__(self, label: Callable[[int], str], force: bool = False) -> None:
        self.label, self.force = label, force
        self._bar: Progress | None = None
        self._count = 0

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if self._bar is None or done <= self._bar._bar.n:
            self.close()
            self._count += 1
            self._bar = Progress(total, self.label(self._count), self.force, unit="batch")
        self._bar.update(done, note)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__()
            self._bar = None
