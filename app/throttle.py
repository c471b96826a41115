"""A rate limit that never drops the last call: for live figures too costly to redraw at the
playback rate (the Symmetry tab's ambiguity readout and plot)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable


class Throttle:
    """At most one run per ``interval`` seconds, and always one after the last call.

    A caller asks :meth:`ready` before doing the work: True means "do it now" (and restarts
    the clock); False means a run came less than ``interval`` ago, so the work is skipped
    and ``run_later`` is scheduled for the interval's end (calls in between merge into that
    one). ``run_later`` runs on a timer thread and should redo the work for the state as it
    is then (the latest step), under whatever lock that state needs, without asking
    :meth:`ready` again (a timer may fire a hair early, and the run would be put off).
    """

    def __init__(self, run_later: Callable[[], None], interval: float) -> None:
        self.run_later = run_later
        self.interval = interval
        self.skipped = 0  # calls answered False so far (tests, benchmarks)
        self._last = -math.inf
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()

    def ready(self) -> bool:
        now = time.monotonic()
        with self._lock:
            wait = self._last + self.interval - now
            if wait <= 0:
                self._last = now
                if self._timer is not None:  # this run supersedes the deferred one
                    self._timer.cancel()
                    self._timer = None
                return True
            self.skipped += 1
            if self._timer is None:
                self._timer = threading.Timer(wait, self._fire)
                self._timer.daemon = True
                self._timer.start()
            return False

    def _fire(self) -> None:
        with self._lock:
            self._timer = None
            self._last = time.monotonic()  # the deferred run counts as this interval's run
        self.run_later()

    @property
    def pending(self) -> bool:
        """A deferred run is scheduled."""
        with self._lock:
            return self._timer is not None

    def close(self) -> None:
        with self._lock:
            timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()
