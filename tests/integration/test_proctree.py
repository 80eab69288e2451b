"""Process-tree faults on real processes: a parent, its child and a grandchild that left the
process group (as a daemon's helper may), each ticking into its own file."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from sitl import proctree

TICKER = textwrap.dedent("""
    import os, subprocess, sys, time
    out, depth = sys.argv[1], int(sys.argv[2])
    if depth > 0:
        subprocess.Popen([sys.executable, __file__, out, str(depth - 1)],
                         start_new_session=(depth == 1))
    n = 0
    while True:
        with open(f"{out}.{depth}", "a") as f:
            f.write(f"{os.getpid()} {n}\\n")
        n += 1
        time.sleep(0.02)
""")


def ticks(base: Path) -> dict[int, int]:
    out = {}
    for depth in range(3):
        path = Path(f"{base}.{depth}")
        out[depth] = len(path.read_text().splitlines()) if path.exists() else 0
    return out


def wait_for(cond: object, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


@pytest.fixture
def ticker(tmp_path: Path) -> Iterator[tuple[proctree.Restartable, Path]]:
    script = tmp_path / "ticker.py"
    script.write_text(TICKER)
    base = tmp_path / "tick"
    r = proctree.Restartable([sys.executable, str(script), str(base), "2"])
    yield r, base
    if r.proc is not None and r.proc.poll() is None:
        r.kill()


def running_tree(r: proctree.Restartable, base: Path) -> list[int]:
    r.start()
    wait_for(lambda: all(n > 2 for n in ticks(base).values()))
    pids = proctree.tree(r.pid)
    assert len(pids) == 3
    return pids


def test_stop_freezes_the_whole_tree_and_cont_resumes_it(ticker: tuple[proctree.Restartable,
                                                                         Path]) -> None:
    r, base = ticker
    pids = running_tree(r, base)
    assert sorted(r.stop()) == sorted(pids)
    wait_for(lambda: all(proctree.is_stopped(p) for p in pids))
    before = ticks(base)
    time.sleep(0.3)
    assert ticks(base) == before  # silent, but alive: no tick anywhere in the tree
    assert all(proctree.is_alive(p) for p in pids)
    r.cont()
    wait_for(lambda: all(n > before[d] + 2 for d, n in ticks(base).items()))
    assert not any(proctree.is_stopped(p) for p in pids)


def test_kill_takes_the_grandchild_that_left_the_process_group(
        ticker: tuple[proctree.Restartable, Path]) -> None:
    r, base = ticker
    pids = running_tree(r, base)
    grandchild = pids[-1]
    assert subprocess.run(["ps", "-o", "pgid=", "-p", str(grandchild)], capture_output=True,
                          text=True).stdout.strip() != str(r.pid)
    rc = r.kill()
    assert rc == -signal.SIGKILL
    assert proctree.wait_gone(pids, 5.0)
    before = ticks(base)
    time.sleep(0.2)
    assert ticks(base) == before


def test_restart_runs_a_new_tree_and_the_old_one_is_gone(
        ticker: tuple[proctree.Restartable, Path]) -> None:
    r, base = ticker
    old = running_tree(r, base)
    r.restart(delay_s=0.1)
    assert r.starts == 2 and r.pid not in old
    wait_for(lambda: len(proctree.tree(r.pid)) == 3)
    assert not any(proctree.is_alive(p) for p in old)
    before = ticks(base)
    wait_for(lambda: all(n > before[d] + 2 for d, n in ticks(base).items()))


def test_terminate_reaches_a_stopped_process(tmp_path: Path) -> None:
    script = tmp_path / "term.py"
    script.write_text("import signal, sys, time\n"
                      "signal.signal(signal.SIGTERM, lambda *a: sys.exit(7))\n"
                      "print('up', flush=True)\n"
                      "while True: time.sleep(0.05)\n")
    r = proctree.Restartable([sys.executable, str(script)],
                             {"stdout": subprocess.PIPE})
    proc = r.start()
    assert proc.stdout is not None and proc.stdout.readline() == b"up\n"
    r.stop()
    wait_for(lambda: proctree.is_stopped(r.pid))
    assert r.terminate(timeout_s=5) == 7  # the handler ran: a clean exit, not a SIGKILL
    proc.stdout.close()


def test_start_refuses_a_second_copy(ticker: tuple[proctree.Restartable, Path]) -> None:
    r, base = ticker
    running_tree(r, base)
    with pytest.raises(RuntimeError, match="already running"):
        r.start()
