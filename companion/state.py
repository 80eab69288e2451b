"""The daemon's state directory (systemd `StateDirectory=`): small files, written atomically.

What survives a restart (systemd restarts the daemon on a crash, the watchdog on a hang):
- `incarnation`: bumped at every start, so the team's coordinator knows claims of the former
  life are void (the market's `StateReport.incarnation`);
- `mission.toml`: the last mission the ground station loaded, so a restarted daemon mid-flight
  has it again without the operator;
- `state.json`: the last state published for the ground station (for post-flight looks).

Every write goes to a temporary file in the same directory, is flushed to disk and renamed
over the old one: a power cut leaves the old file or the new one, never half of either.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def atomic_write(path: Path, data: bytes) -> None:
    """Replace `path` with `data` atomically (same-directory temp file, fsync, rename)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    # the rename itself must reach the disk too
    with contextlib.suppress(OSError):
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


class StateDir:
    """The files of one vehicle's state directory. Errors are logged, never fatal in flight."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def prepare(self) -> None:
        """Create the directory (systemd does under StateDirectory=; a bench run may not)."""
        self.root.mkdir(parents=True, exist_ok=True)

    def next_incarnation(self) -> int:
        path = self.root / "incarnation"
        try:
            current = int(path.read_text().strip())
        except (OSError, ValueError):
            current = -1
        n = current + 1
        atomic_write(path, f"{n}\n".encode())
        return n

    def save_mission(self, text: str) -> None:
        self._write("mission.toml", text.encode())

    def load_mission(self) -> str | None:
        try:
            return (self.root / "mission.toml").read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            return None

    def save_state(self, state: dict[str, Any]) -> None:
        self._write("state.json", json.dumps(state, indent=1).encode())

    def _write(self, name: str, data: bytes) -> None:
        try:
            atomic_write(self.root / name, data)
        except OSError as exc:
            log.warning("state directory: cannot write %s: %s", self.root / name, exc)
