"""`companion.stall.StallWatch`: a stopped process (SIGSTOP, then SIGCONT) measures the stop; a
process that is merely busy (a long computation holding the GIL in another thread) does not."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from companion.stall import StallWatch

CHILD = """
import sys, time
from companion.stall import StallWatch
w = StallWatch().start()
print("ready", flush=True)
sys.stdin.readline()          # the parent stops and continues us meanwhile
print(round(w.take(), 3), flush=True)
"""


def test_a_stop_is_measured() -> None:
    p = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdin is not None
        assert p.stdout.readline().strip() == "ready"
        time.sleep(0.2)
        p.send_signal(signal.SIGSTOP)
        time.sleep(0.8)
        p.send_signal(signal.SIGCONT)
        p.stdin.write("\n")
        p.stdin.flush()
        stopped = float(p.stdout.readline())
    finally:
        p.kill()
        p.wait()
    assert stopped >= 0.7


def test_a_busy_thread_is_not_a_stop() -> None:
    w = StallWatch().start()
    try:
        end = time.monotonic() + 0.6
        n = 0
        while time.monotonic() < end:  # pure Python: holds the GIL but for switch intervals
            n += 1
        assert w.take() == 0.0
    finally:
        w.close()


def test_a_loop_rate_counts_the_ticks_a_long_one_cost() -> None:
    # A 10 Hz timer whose third tick's body ran 85 s (the daemon holding 200 targets, its
    # market step on the worker): the next tick begins 85 s after it was due, 850 periods
    # skipped. Times are the timer's own (sim) seconds, handed in: no clock is read.
    from companion.stall import LoopRate

    r = LoopRate(0.1)
    assert r.overdue_s(5.0) == 0.0  # no tick yet
    r.started(0.0, 0.0)
    r.started(0.1, 0.1)
    r.started(0.2, 0.2)
    assert r.overdue_s(0.25) == 0.0
    assert r.published(40.3)["overdue_s"] == 40.0  # the third tick still running
    r.started(0.3, 85.3)
    r.started(85.4, 85.4)
    pub = r.published(85.45)
    assert pub["ticks"] == 5 and pub["skipped"] == 850
    assert pub["worst_lag_s"] == 85.0 and pub["last_lag_s"] == 0.0 and pub["overdue_s"] == 0.0
