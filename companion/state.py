"""The daemon's state directory (systemd `StateDirectory=`): small files, written atomically.

What survives a restart (systemd restarts the daemon on a crash, the watchdog on a hang):
- `incarnation`: bumped at every start, so the team's coordinator knows claims of the former
  life are void (the market's `StateReport.incarnation`);
- `mission.toml`: the last mission the ground station loaded, so a restarted daemon mid-flight
  has it again without the operator;
- `state.json`: the last state published for the ground station (for post-flight looks);
- `progress.json`: the flight so far (`Progress`): when the mission was activated, the targets
  this vehicle visited and the tasks it held with their table versions. Written at activation,
  at every visit and at every change of its tasks, so a daemon restarted mid-flight (SIGKILL,
  then systemd `Restart=`) carries on: same mission clock, no target visited twice, its claims
  reported to the coordinator (which decides by version whether they still stand).

Every write goes to a temporary file in the same directory, is flushed to disk and renamed
over the old one: a power cut leaves the old file or the new one, never half of either.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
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


def boot_id() -> str:
    """This boot of the machine: CLOCK_MONOTONIC readings compare only within one boot."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


@dataclass(frozen=True)
class Progress:
    """What a restarted daemon needs to carry on a flight (`progress.json`)."""

    mission: str
    activated_mono_s: float  # time.monotonic() at activation (valid on the same boot)
    activated_unix_s: float  # time.time() at activation (after a reboot)
    boot_id: str
    visited: dict[str, float] = field(default_factory=dict)  # target -> mission time
    claims: dict[str, tuple[int, int]] = field(default_factory=dict)  # task -> (epoch, seq)

    def activated_ago_s(self) -> float:
        """Wall seconds since activation."""
        if self.boot_id and self.boot_id == boot_id():
            return time.monotonic() - self.activated_mono_s
        return time.time() - self.activated_unix_s

    def to_json(self) -> bytes:
        return json.dumps({
            "mission": self.mission, "activated_mono_s": self.activated_mono_s,
            "activated_unix_s": self.activated_unix_s, "boot_id": self.boot_id,
            "visited": self.visited,
            "claims": {t: list(v) for t, v in sorted(self.claims.items())}}, indent=1).encode()

    @classmethod
    def from_json(cls, data: bytes) -> Progress:
        d = json.loads(data)
        return cls(mission=str(d["mission"]), activated_mono_s=float(d["activated_mono_s"]),
                   activated_unix_s=float(d["activated_unix_s"]), boot_id=str(d["boot_id"]),
                   visited={str(k): float(v) for k, v in dict(d["visited"]).items()},
                   claims={str(k): (int(v[0]), int(v[1]))
                           for k, v in dict(d["claims"]).items()})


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

    def save_progress(self, progress: Progress) -> None:
        self._write("progress.json", progress.to_json())

    def load_progress(self) -> Progress | None:
        path = self.root / "progress.json"
        try:
            return Progress.from_json(path.read_bytes())
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
            log.warning("ignoring %s: %s", path, exc)
            return None

    def clear_progress(self) -> None:
        with contextlib.suppress(OSError):
            (self.root / "progress.json").unlink()

    def save_state(self, state: dict[str, Any]) -> None:
        self._write("state.json", json.dumps(state, indent=1).encode())

    def _write(self, name: str, data: bytes) -> None:
        try:
            atomic_write(self.root / name, data)
        except OSError as exc:
            log.warning("state directory: cannot write %s: %s", self.root / name, exc)
