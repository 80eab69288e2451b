"""The orchestrator's children and files: free ports, child processes in their own process
groups, and an append-only JSON-lines file written from several threads.

A child gets its own session (`start_new_session`), so a Ctrl-C at the terminal reaches only the
orchestrator, which then stops the children in the order it wants; `killpg` also reaches
whatever a child started. Stopping is SIGTERM, then SIGKILL after a grace period; `terminate` +
`reap` do the same without blocking the caller's loop.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import IO, Any

log = logging.getLogger("testbed.fly")

RESERVED_PORTS = frozenset({14540, 14550, 14555, 14556, 14557, 14580, 7447})
"""Well-known MAVLink and zenoh ports: other tools on a shared machine may own them."""
STOP_GRACE_S = 8.0


def free_ports(n: int) -> list[int]:
    """`n` distinct local ports free for both UDP and TCP, none of the well-known ones."""
    out: list[int] = []
    while len(out) < n:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port in RESERVED_PORTS or port in out:
            continue
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind(("127.0.0.1", port))
        except OSError:
            continue
        out.append(port)
    return out


class Child:
    """A child process in its own process group, output to a log file."""

    def __init__(self, name: str, args: list[str], log_path: Path) -> None:
        self.name = name
        self.args = args
        self.log_path = log_path
        self.stopped = False  # SIGSTOPped by a scenario event
        self._term_at = 0.0
        self.terminating = False
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log: IO[bytes] = log_path.open("ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        # Own session: a Ctrl-C at the terminal reaches only us, and we stop the children in
        # order (daemons before their autopilots); killpg also reaches grandchildren.
        self.p = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, env=env, start_new_session=True)

    def alive(self) -> bool:
        return self.p.poll() is None

    def signal(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.p.pid, sig)

    def stop(self, grace_s: float = STOP_GRACE_S) -> int | None:
        if self.alive():
            if self.stopped:
                self.signal(signal.SIGCONT)
            self.signal(signal.SIGTERM)
            try:
                self.p.wait(grace_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop on SIGTERM; killing it", self.name)
                self.signal(signal.SIGKILL)
                self.p.wait()
        self.signal(signal.SIGKILL)  # whatever is left of its group
        self._log.close()
        return self.p.returncode

    def terminate(self) -> None:
        """SIGTERM without waiting (the orchestrator's loop must not stall); see `reap`."""
        if self.stopped:
            self.signal(signal.SIGCONT)
            self.stopped = False
        self.signal(signal.SIGTERM)
        self._term_at = time.monotonic()
        self.terminating = True

    def reap(self, grace_s: float = STOP_GRACE_S) -> bool:
        """After `terminate`: True once it is gone (SIGKILL after `grace_s`)."""
        if self.alive() and time.monotonic() - self._term_at < grace_s:
            return False
        self.stop(0.5)
        return True

    def tail(self, n: int = 5) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return " | ".join(lines[-n:])


class JsonLines:
    """An append-only JSON-lines file written from several threads."""

    def __init__(self, path: Path) -> None:
        self._f = path.open("w", encoding="utf-8")
        self._lock = threading.Lock()
        self.items: list[dict[str, Any]] = []

    def write(self, obj: dict[str, Any]) -> None:
        line = json.dumps(obj, separators=(",", ":"))
        with self._lock:
            self.items.append(obj)
            if not self._f.closed:
                self._f.write(line + "\n")
                self._f.flush()

    def close(self) -> None:
        with self._lock:
            self._f.close()
