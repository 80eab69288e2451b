"""Process-tree faults for the fault-event scheduler: freeze, resume, kill and restart.

A companion under test is a tree (the daemon and, e.g., MAVSDK's `mavsdk_server` child), and
a child may have left the parent's process group, so signals go to the tree found by walking
`/proc/*/stat` parent links rather than to a process group. Killing freezes the tree first
(SIGSTOP, repeated until no new process appears) so nothing forks past the walk, then sends
SIGKILL to every member: what a crash or a pulled power lead does. `stop_tree` alone is a
*silent* process (radio loss, hung CPU), not a closed socket.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of `pid`, None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()  # the command name may contain spaces and ')'
    return fields[0], int(fields[1])


def state(pid: int) -> str | None:
    """The kernel's one-letter state (R, S, T, Z, ...), None if there is no such process."""
    st = _stat(pid)
    return None if st is None else st[0]


def is_stopped(pid: int) -> bool:
    return state(pid) in ("T", "t")


def is_alive(pid: int) -> bool:
    """Exists and is not a zombie."""
    return state(pid) not in (None, "Z", "X")


def descendants(pid: int) -> list[int]:
    """Every live descendant of `pid` (children before grandchildren)."""
    children: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            st = _stat(int(entry.name))
            if st is not None and st[0] not in ("Z", "X"):
                children.setdefault(st[1], []).append(int(entry.name))
    out: list[int] = []
    frontier = [pid]
    while frontier:
        nxt = []
        for p in frontier:
            for c in children.get(p, []):
                if c not in out and c != pid:
                    out.append(c)
                    nxt.append(c)
        frontier = nxt
    return out


def tree(pid: int) -> list[int]:
    return [pid, *descendants(pid)] if is_alive(pid) else descendants(pid)


def _signal(pids: Sequence[int], sig: int) -> list[int]:
    hit = []
    for p in pids:
        try:
            os.kill(p, sig)
            hit.append(p)
        except ProcessLookupError:
            pass
    return hit


def stop_tree(pid: int) -> list[int]:
    """SIGSTOP `pid` and all its descendants; returns the pids stopped."""
    stopped: list[int] = []
    for _ in range(50):  # a fork racing the walk is caught on the next pass
        new = [p for p in tree(pid) if p not in stopped]
        if not new:
            break
        stopped += _signal(new, signal.SIGSTOP)
    log.info("stopped tree of %d: %s", pid, stopped)
    return stopped


def cont_tree(pid: int) -> list[int]:
    """SIGCONT `pid` and all its descendants (children first, so the parent wakes last)."""
    pids = tree(pid)
    hit = _signal(list(reversed(pids)), signal.SIGCONT)
    log.info("continued tree of %d: %s", pid, hit)
    return hit


def kill_tree(pid: int, sig: int = signal.SIGKILL) -> list[int]:
    """Freeze the tree, then send `sig` (SIGKILL) to every member; returns the pids signalled.
    For a catchable `sig` the tree is continued afterwards so it can act on it."""
    pids = stop_tree(pid)
    hit = _signal(pids, sig)
    if sig != signal.SIGKILL:
        _signal(pids, signal.SIGCONT)
    log.info("signal %d to tree of %d: %s", sig, pid, hit)
    return hit


def wait_gone(pids: Sequence[int], timeout_s: float) -> bool:
    """True once none of `pids` is alive (zombies count as gone)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(is_alive(p) for p in pids):
            return True
        time.sleep(0.01)
    return not any(is_alive(p) for p in pids)


@dataclass
class Restartable:
    """A process the scheduler may kill, freeze and start again with the same arguments
    (what systemd's Restart= does). `popen_kwargs` go to subprocess.Popen each time."""

    argv: Sequence[str]
    popen_kwargs: dict[str, Any] = field(default_factory=dict)
    proc: subprocess.Popen[Any] | None = None
    starts: int = 0

    def start(self) -> subprocess.Popen[Any]:
        if self.proc is not None and self.proc.poll() is None:
            raise RuntimeError(f"already running as pid {self.proc.pid}")
        self.proc = subprocess.Popen(list(self.argv), **self.popen_kwargs)
        self.starts += 1
        log.info("started %s as pid %d", self.argv[0], self.proc.pid)
        return self.proc

    @property
    def pid(self) -> int:
        if self.proc is None:
            raise RuntimeError("not started")
        return self.proc.pid

    def kill(self, timeout_s: float = 10.0) -> int | None:
        """SIGKILL the whole tree and reap the root; returns its exit status."""
        if self.proc is None:
            return None
        pids = kill_tree(self.proc.pid)
        rc = self.proc.wait(timeout=timeout_s)
        wait_gone(pids, timeout_s)
        return rc

    def stop(self) -> list[int]:
        return stop_tree(self.pid)

    def cont(self) -> list[int]:
        return cont_tree(self.pid)

    def terminate(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (a clean shutdown, continuing a frozen tree); SIGKILL after `timeout_s`."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.terminate()
        cont_tree(self.proc.pid)  # a stopped process only acts on SIGTERM once continued
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return self.kill(timeout_s)

    def restart(self, delay_s: float = 0.0, *, clean: bool = False) -> subprocess.Popen[Any]:
        """Kill (or with `clean`, terminate) the process, wait `delay_s`, start it again."""
        if clean:
            self.terminate()
        else:
            self.kill()
        if delay_s > 0:
            time.sleep(delay_s)
        return self.start()
