"""The daemon's event journal: every event it logs, as one JSON object per line, on disk.

`<state_dir>/events.jsonl` is the record a post-flight analysis (and `groundstation.faults`)
reads: the same events the daemon publishes on zenoh, also those it could not publish (a
daemon coming back from SIGSTOP or a restart says things while its session reopens), with
exact times (`t`: mission time, `clock_s`: the daemon's clock, both unrounded) and the
process's `daemon_incarnation`, so the lives of a restarted daemon are told apart. The log line
stays for people; programs read this.

Bounded: past `max_bytes` the file is renamed to `events.jsonl.1` (replacing an older one)
and a new one begun. A journal that cannot be written is said once in the log and the daemon
flies on: the journal is a record, not a condition of flight.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

JOURNAL_NAME = "events.jsonl"
MAX_BYTES = 16 * 1024 * 1024


class Journal:
    def __init__(self, path: Path, *, max_bytes: int = MAX_BYTES) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self._failed = False
        self._size: int | None = None

    def write(self, record: dict[str, Any]) -> None:
        line = (json.dumps(_finite(record), separators=(",", ":"), default=str)
                + "\n").encode()
        try:
            if self._size is None:
                self._size = self.path.stat().st_size if self.path.exists() else 0
            if self._size + len(line) > self.max_bytes and self._size > 0:
                os.replace(self.path, self.path.with_name(self.path.name + ".1"))
                self._size = 0
            # O_NOFOLLOW: the state directory's rule (companion.state) holds here too
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW,
                         0o640)
            try:
                os.write(fd, line)
            finally:
                os.close(fd)
            self._size += len(line)
        except OSError as exc:
            if not self._failed:
                self._failed = True
                log.warning("event journal %s not written (%s): events go to the log only",
                            self.path, exc)


def _finite(value: Any) -> Any:
    """JSON has no NaN or infinity: they are written as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def read_journal(path: Path) -> list[dict[str, Any]]:
    """The records of a journal (its rotated part first); a torn or foreign line is skipped."""
    out: list[dict[str, Any]] = []
    for p in (path.with_name(path.name + ".1"), path):
        if not p.is_file():
            continue
        for line in p.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("kind"), str):
                out.append(rec)
    return out


__all__ = ["JOURNAL_NAME", "Journal", "read_journal"]
