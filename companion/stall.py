"""How long this process was not running: SIGSTOP (a hung radio stack, a debugger) or a host so
starved that not even a sleeping thread was scheduled.

A thread notes the monotonic clock every `period_s`. A busy event loop or a long market step on
the worker thread does not stop it (they release the GIL every few ms), so a gap in its notes
is time in which the whole process ran nothing — the team's transport included, which is what
makes the team see the vehicle gone (docs/reliability.md, silent coordinator).
"""

from __future__ import annotations

import threading
import time


class StallWatch:
    def __init__(self, period_s: float = 0.05) -> None:
        self.period_s = period_s
        self._lock = threading.Lock()
        self._last = time.monotonic()
        self._worst = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stall-watch", daemon=True)

    def start(self) -> StallWatch:
        with self._lock:
            self._last = time.monotonic()  # (not from construction: that may be a while ago)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()

    def peek(self) -> float:
        """The longest stop (wall s) not yet taken, without taking it."""
        now = time.monotonic()
        with self._lock:
            worst = max(self._worst, now - self._last)
        return worst if worst > 4 * self.period_s else 0.0

    def take(self) -> float:
        """The longest stop (wall s) since the last call; 0.0 if none. Also counts a stop the
        thread has not had the chance to note yet (the caller woke first)."""
        now = time.monotonic()
        with self._lock:
            worst = max(self._worst, now - self._last)
            self._worst = 0.0
            self._last = now
        return worst if worst > 4 * self.period_s else 0.0

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            now = time.monotonic()
            with self._lock:
                self._worst = max(self._worst, now - self._last)
                self._last = now
