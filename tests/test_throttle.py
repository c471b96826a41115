"""The lab's rate limit (mepfrnn.lab.throttle): at most one run per interval, never losing the
last call."""

from __future__ import annotations

import threading
import time

from lab_client import wait_for

from mepfrnn.lab.throttle import Throttle


def test_calls_within_the_interval_merge_into_one_deferred_run() -> None:
    runs: list[float] = []
    fired = threading.Event()

    def later() -> None:
        runs.append(time.monotonic())
        fired.set()

    clock = Throttle(later, interval=0.3)
    start = time.monotonic()
    assert clock.ready()  # the first call runs at once
    assert not clock.ready() and not clock.ready()  # the next two are deferred...
    assert clock.skipped == 2 and clock.pending
    assert fired.wait(5)  # ...into ONE run at the interval's end
    assert wait_for(lambda: not clock.pending)
    time.sleep(0.1)
    assert len(runs) == 1 and runs[0] - start >= 0.3 - 0.01
    # The deferred run counts as its interval's run: a call soon after it waits again.
    assert not clock.ready() and clock.pending
    clock.close()
    time.sleep(0.35)
    assert clock.ready()  # a full interval after the deferred run


def test_close_cancels_the_deferred_run() -> None:
    runs: list[int] = []
    clock = Throttle(lambda: runs.append(1), interval=0.2)
    assert clock.ready()
    assert not clock.ready() and clock.pending
    clock.close()
    time.sleep(0.4)
    assert runs == [] and not clock.pending
