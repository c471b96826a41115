"""A tab's playback clock: one thread that steps the session while playing and, while idle,
records the filters' remaining history ahead of time so scrubbing finds it ready."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

from mepfrnn.errors import MepfrnnError
from mepfrnn.lab.session import Session

log = logging.getLogger(__name__)

MIN_SPEED, MAX_SPEED = 0.5, 60.0


class Player:
    """Plays a session at ``speed`` steps per second; ``on_state(playing)`` reports changes."""

    def __init__(
        self,
        session: Session,
        on_state: Callable[[bool], None] = lambda playing: None,
        speed: float = 10.0,
        prefetch: bool = True,
    ) -> None:
        self.session = session
        self.on_state = on_state
        self.speed = speed
        self.prefetch = prefetch
        self.playing = False
        self._wake = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="lab-player", daemon=True)
        self._thread.start()

    def set_speed(self, speed: float) -> None:
        if not (math.isfinite(speed) and MIN_SPEED <= speed <= MAX_SPEED):
            raise MepfrnnError(f"playback speed must be {MIN_SPEED:g}..{MAX_SPEED:g} steps/s")
        self.speed = float(speed)
        self._wake.set()

    def play(self) -> None:
        with self.session.lock:
            if self.session.time >= self.session.steps:
                self.session.seek(1)  # at the end: play again from the start
            self._set_playing(True)

    def pause(self) -> None:
        self._set_playing(False)

    def toggle(self) -> None:
        self.pause() if self.playing else self.play()

    def wake(self) -> None:
        """Something changed (new trajectory, filter): look for prefetch work."""
        self._wake.set()

    def close(self) -> None:
        self._closed = True
        self.playing = False
        self._wake.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=5)

    def _set_playing(self, playing: bool) -> None:
        if playing == self.playing:
            return
        self.on_state(playing)  # first, so whoever sees the new state sees the GUI say so
        self.playing = playing
        self._wake.set()

    def _run(self) -> None:
        next_tick = time.perf_counter()
        while not self._closed:
            try:
                if self.playing:
                    now = time.perf_counter()
                    if now < next_tick:
                        self._wake.wait(next_tick - now)
                        self._wake.clear()
                        continue
                    next_tick = max(next_tick + 1.0 / self.speed, now)
                    if not self.session.step(+1):
                        self._set_playing(False)
                elif self.prefetch and self.session.prefetch():
                    time.sleep(0.001)  # let GUI callbacks take the lock between steps
                else:
                    self._wake.wait(0.25)
                    self._wake.clear()
                    next_tick = time.perf_counter()
            except MepfrnnError as error:
                log.info("playback stopped: %s", error)
                self._set_playing(False)
            except Exception:  # never let a tab's clock die silently
                log.exception("playback step failed")
                self._set_playing(False)
                time.sleep(0.25)
