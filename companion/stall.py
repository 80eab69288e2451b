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


class LoopRate:
    """How well one fixed-rate timer keeps its rate, in the timer's own (sim) seconds: ticks
    run, periods skipped because a tick ran past them, the worst lag (how long after it was
    due a tick began), and how overdue the next tick is now (a tick still running, awaiting a
    long worker job, shows there before it ends). Published in the daemon's state (`loops`),
    so a stalled 10 Hz loop shows as a number, not only as the watchdog's log line."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.ticks = 0
        self.skipped = 0
        self.worst_lag_s = 0.0
        self.last_lag_s = 0.0
        self._next_due_s: float | None = None

    def started(self, due_s: float, now_s: float) -> None:
        """A tick due at `due_s` began at `now_s`."""
        lag = max(0.0, now_s - due_s)
        self.ticks += 1
        self.skipped += int(lag / self.period_s + 1e-9)  # whole periods (85 s // 0.1 is 849)
        self.last_lag_s = lag
        self.worst_lag_s = max(self.worst_lag_s, lag)
        self._next_due_s = due_s + self.period_s

    def overdue_s(self, now_s: float) -> float:
        """How long ago the next tick was due (0.0 while it is not)."""
        return 0.0 if self._next_due_s is None else max(0.0, now_s - self._next_due_s)

    def published(self, now_s: float) -> dict[str, float | int]:
        return {"ticks": self.ticks, "skipped": self.skipped,
                "last_lag_s": round(self.last_lag_s, 3),
                "worst_lag_s": round(self.worst_lag_s, 3),
                "overdue_s": round(self.overdue_s(now_s), 3)}
