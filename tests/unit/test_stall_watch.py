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
