"""The daemon's state directory (systemd `StateDirectory=`): small files, written atomically,
read back distrustfully.

What survives a restart (systemd restarts the daemon on a crash, the watchdog on a hang):
- `incarnation`: bumped at every start, so the team's coordinator knows claims of the former
  life are void (the market's `StateReport.incarnation`) and the peers' replay windows take the
  new life's signed frames as newer than any of the former ones. It never goes backwards:
  `max(last + 1, wall-clock seconds)`, and a corrupt file falls back to a value above the
  backup copy and the last state written (`next_incarnation`);
- `mission.toml`: the last mission the ground station loaded, so a restarted daemon mid-flight
  has it again without the operator;
- `state.json`: the last state published for the ground station (for post-flight looks);
- `progress.json`: the flight so far (`Progress`): when the mission was activated, the targets
  this vehicle visited and the tasks it held with their table versions. Written at activation,
  at every visit and at every change of its tasks, so a daemon restarted mid-flight (SIGKILL,
  then systemd `Restart=`) carries on: same mission clock, no target visited twice, its claims
  reported to the coordinator (which decides by version whether they still stand);
- `replay.json`: what the replay protection needs across a restart (per sender the newest
  incarnation and counter seen and its clock offset; `companion.security.Guard`).

Every write goes to a temporary file in the same directory, is flushed to disk and renamed
over the old one: a power cut leaves the old file or the new one, never half of either. The
files that matter (`incarnation`, `mission.toml`, `progress.json`, `replay.json`) keep the
version before as `<name>.prev` (rotated at each write): an SD card that loses the newest write
still has the one before.

Reading back: a file must be a regular file (not a link, a directory, a FIFO or a device) of at
most its size limit, checked before a byte is read; its content is validated (types, finite
numbers, ranges, sizes). A bad file is an ERROR naming the file and what is wrong, kept in
`problems` (the daemon publishes them as `state_error` events and in its state), and the
`.prev` copy is tried next. Never a silent fallback.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from shared.files import InputFileError, read_input_file

log = logging.getLogger(__name__)

T = TypeVar("T")

MAX_INCARNATION_BYTES = 64
MAX_PROGRESS_BYTES = 1 << 20
MAX_MISSION_BYTES = 4 << 20
MAX_REPLAY_BYTES = 1 << 20
MAX_STATE_BYTES = 1 << 20  # state.json: read only as a last hint of the incarnation
MAX_TASKS = 10_000  # visits or claims in one progress file
MAX_ID_CHARS = 64  # a task id (the market's `Id`)
MAX_NAME_CHARS = 256
MAX_COUNT = 2**53  # the market's `Count`
MAX_MISSION_TIME_S = 1.0e7  # a visit's mission time (115 days)
# A wall clock earlier than this (Sep 2020) is not set (a Pi without RTC boots in 1970).
PLAUSIBLE_UNIX_S = 1_600_000_000
# A corrupt incarnation: at least this much above the last value known (its `.prev` copy is
# the value before the last one, and the last one may have been used already).
INCARNATION_MARGIN = 2


class StateFileError(ValueError):
    """A state file that cannot be trusted: one line naming the file and what is wrong."""


def atomic_write(path: Path, data: bytes, *, backup: Path | None = None) -> None:
    """Replace `path` with `data` atomically (same-directory temp file, fsync, rename); with
    `backup`, the old `path` becomes `backup` first (a crash in between leaves the old
    content as `backup` and no `path`: readers then take the backup)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if backup is not None:
            with contextlib.suppress(FileNotFoundError):
                os.replace(path, backup)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    # the rename itself must reach the disk too
    _sync_dir(path.parent)


def _sync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def read_bounded(path: Path, max_bytes: int) -> bytes:
    """The bytes of `path`, a regular file (not a link) of at most `max_bytes`
    (`shared.files.read_input_file`). `FileNotFoundError` if it does not exist;
    `StateFileError` naming it otherwise."""
    try:
        return read_input_file(path, limit=max_bytes, follow_links=False)
    except InputFileError as exc:
        if exc.errno == errno.ENOENT:
            raise FileNotFoundError(errno.ENOENT, exc.strerror, str(path)) from None
        if exc.errno == errno.EFBIG:
            raise StateFileError(f"{path}: over the {max_bytes}-byte limit "
                                 f"({exc.strerror})") from None
        raise StateFileError(f"{path}: {exc.strerror}") from None


def boot_id() -> str:
    """This boot of the machine: CLOCK_MONOTONIC readings compare only within one boot."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def load_json(data: bytes) -> Any:
    """JSON in UTF-8. NaN, Infinity and overflowing numbers come back as non-finite floats:
    every number read must be checked (`_number`), so the error names its key."""
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8: {exc.reason} at byte {exc.start}") from None
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError as exc:
        raise ValueError(f"not JSON: {exc}") from None


def _number(name: str, v: object, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{name} = {_show(v)}: not a number")
    x = float(v)
    if not math.isfinite(x):
        raise ValueError(f"{name} = {_show(v)}: not a finite number")
    if not lo <= x <= hi:
        raise ValueError(f"{name} = {_show(v)}: outside [{lo:g}, {hi:g}]")
    return x


def _count(name: str, v: object) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{name} = {_show(v)}: not an integer")
    if not 0 <= v <= MAX_COUNT:
        raise ValueError(f"{name} = {_show(v)}: outside [0, 2**53]")
    return v


def _text(name: str, v: object, max_chars: int, *, empty: bool = False) -> str:
    if not isinstance(v, str):
        raise ValueError(f"{name} = {_show(v)}: not a string")
    if len(v) > max_chars or (not v and not empty):
        raise ValueError(f"{name}: {len(v)} characters (1 to {max_chars} allowed)")
    return v


def _mapping(name: str, v: object, max_items: int) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ValueError(f"{name}: not an object")
    if len(v) > max_items:
        raise ValueError(f"{name}: {len(v)} entries, over the limit of {max_items}")
    return v


def _show(v: object) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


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
        """Wall seconds since activation: by CLOCK_MONOTONIC on the same boot, else by the
        wall clock. Negative or non-finite when the clocks say the activation lies ahead
        (the caller refuses that)."""
        if self.boot_id and self.boot_id == boot_id():
            return time.monotonic() - self.activated_mono_s
        return time.time() - self.activated_unix_s

    def to_json(self) -> bytes:
        return json.dumps({
            "mission": self.mission, "activated_mono_s": self.activated_mono_s,
            "activated_unix_s": self.activated_unix_s, "boot_id": self.boot_id,
            "visited": self.visited,
            "claims": {t: list(v) for t, v in sorted(self.claims.items())}}, indent=1,
            allow_nan=False).encode()

    @classmethod
    def from_json(cls, data: bytes) -> Progress:
        """Parse and validate; `ValueError` naming the key and what is wrong with it."""
        d = load_json(data)
        if not isinstance(d, dict):
            raise ValueError("not a JSON object")
        keys = {"mission", "activated_mono_s", "activated_unix_s", "boot_id", "visited",
                "claims"}
        missing = sorted(keys - set(d))
        if missing:
            raise ValueError(f"missing {', '.join(missing)}")
        extra = sorted(set(d) - keys)
        if extra:
            raise ValueError(f"unknown key {_show(extra[0])}")
        visited = {_text("visited key", k, MAX_ID_CHARS):
                   _number(f"visited[{k!r}]", v, 0.0, MAX_MISSION_TIME_S)
                   for k, v in _mapping("visited", d["visited"], MAX_TASKS).items()}
        claims: dict[str, tuple[int, int]] = {}
        for k, v in _mapping("claims", d["claims"], MAX_TASKS).items():
            _text("claims key", k, MAX_ID_CHARS)
            if not isinstance(v, list) or len(v) != 2:
                raise ValueError(f"claims[{k!r}] = {_show(v)}: not [epoch, seq]")
            claims[k] = (_count(f"claims[{k!r}] epoch", v[0]), _count(f"claims[{k!r}] seq", v[1]))
        return cls(mission=_text("mission", d["mission"], MAX_NAME_CHARS),
                   # (negative: activated before this boot, carried over a reboot)
                   activated_mono_s=_number("activated_mono_s", d["activated_mono_s"], -1.0e12,
                                            1.0e12),
                   activated_unix_s=_number("activated_unix_s", d["activated_unix_s"], 0.0,
                                            1.0e12),
                   boot_id=_text("boot_id", d["boot_id"], 64, empty=True),
                   visited=visited, claims=claims)


def parse_incarnation(data: bytes) -> int:
    """An `incarnation` file: decimal digits (and surrounding whitespace), at most 2**53."""
    text = data.decode("ascii", errors="replace").strip()
    if not text.isdigit() or not text.isascii():
        raise ValueError(f"{_show(text)}: not a decimal number")
    n = int(text)
    if n > MAX_COUNT:
        raise ValueError(f"{n}: over 2**53")
    return n


class StateDir:
    """The files of one vehicle's state directory. Errors are logged, never fatal in flight;
    what could not be trusted is in `problems` (one line each, the file named)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.problems: list[str] = []
        self._trusted: set[str] = set()  # files read back good or written by this process
        self.last_write_error = ""  # why the last write that failed failed
        self._failed: set[str] = set()  # files found bad by this process

    def prepare(self) -> None:
        """Create the directory (systemd does under StateDirectory=; a bench run may not) and
        remove temporary files a crash left behind (this process is the only writer)."""
        self.root.mkdir(parents=True, exist_ok=True)
        for tmp in self.root.glob(".*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()

    def problem(self, text: str) -> None:
        """Something in the state directory could not be trusted: an ERROR, kept for the
        ground station."""
        log.error("state directory: %s", text)
        self.problems.append(text)

    # --- incarnation ---------------------------------------------------------------------

    def next_incarnation(self, now_unix_s: float | None = None) -> int:
        """This start's incarnation, saved before it is used: above every earlier one.

        `max(last + 1, wall-clock seconds)`: counting keeps it increasing while the clock is
        wrong (a Pi without RTC); the clock keeps it increasing when the count is gone (a wiped
        state directory, whose restarted count the peers would refuse as replays). A corrupt or
        missing file (in a directory that has had a former life) falls back to the largest of
        the backup copy and the incarnation in `state.json`, plus a margin."""
        now = time.time() if now_unix_s is None else now_unix_s
        clock = int(now) if math.isfinite(now) and now >= PLAUSIBLE_UNIX_S else 0
        path = self.root / "incarnation"
        last: int | None = None
        trouble: str | None = None
        try:
            last = parse_incarnation(read_bounded(path, MAX_INCARNATION_BYTES))
            self._trusted.add("incarnation")
        except FileNotFoundError:
            if self._has_history():
                trouble = f"{path}: missing, but the directory holds a former life's files"
        except StateFileError as exc:
            trouble = str(exc)
        except ValueError as exc:
            trouble = f"{path}: {exc}"
        if last is not None:
            prev = self.root / "incarnation.prev"
            with contextlib.suppress(OSError, ValueError):
                before = parse_incarnation(read_bounded(prev, MAX_INCARNATION_BYTES))
                if before >= last:  # the backup is the value before: this one went backwards
                    trouble = f"{path}: {last}, not above its backup copy ({before})"
                    last = None
                    self._trusted.discard("incarnation")
        if trouble is not None:
            backup = self._incarnation_backup()
            if backup is None:
                self.problem(f"{trouble}; no backup copy: the incarnation comes from the wall "
                             "clock" + ("" if clock else ", which is not set: peers may refuse "
                                        "this daemon's frames as replays"))
            else:
                value, source = backup
                last = value + INCARNATION_MARGIN - 1
                self.problem(f"{trouble}; continuing above {source} ({value}) + "
                             f"{INCARNATION_MARGIN}, or the wall clock if later")
        n = min(MAX_COUNT, max(clock, 0 if last is None else last + 1))
        # Saved before it is used, or the start fails (OSError: the CLI's one line, exit 78):
        # a start that cannot keep its incarnation cannot promise the next one is above it.
        keep: Path | None = (path.with_name("incarnation.prev")
                             if "incarnation" in self._trusted else None)
        atomic_write(path, f"{n}\n".encode(), backup=keep)
        self._trusted.add("incarnation")
        return n

    def _has_history(self) -> bool:
        names = ("incarnation.prev", "mission.toml", "progress.json", "replay.json",
                 "state.json")
        return any(os.path.lexists(self.root / n) for n in names)

    def _incarnation_backup(self) -> tuple[int, str] | None:
        """The largest incarnation the directory still shows, and where."""
        found: list[tuple[int, str]] = []
        prev = self.root / "incarnation.prev"
        with contextlib.suppress(OSError, ValueError):
            found.append((parse_incarnation(read_bounded(prev, MAX_INCARNATION_BYTES)),
                          prev.name))
        state = self.root / "state.json"
        with contextlib.suppress(OSError, ValueError):
            doc = load_json(read_bounded(state, MAX_STATE_BYTES))
            if isinstance(doc, dict):
                found.append((_count("incarnation", doc.get("incarnation")), state.name))
        return max(found) if found else None

    # --- mission -------------------------------------------------------------------------

    def save_mission(self, text: str) -> str | None:
        """Save the mission's text; None, or why it could not be written."""
        if self._write_rotating("mission.toml", text.encode()):
            return None
        return self.last_write_error

    def load_mission(self, parse: Callable[[str, str], T],
                     accept_prev: Callable[[T], bool] | None = None) -> tuple[T, str] | None:
        """The saved mission, parsed by `parse(text, source)` (raising ValueError or KeyError
        for a bad one), and its text. The `.prev` copy is the mission loaded before the last
        one, so it is taken only where `accept_prev` says it is the one wanted (the flight in
        `progress.json`)."""
        def read(name: str) -> tuple[T, str]:
            data = read_bounded(self.root / name, MAX_MISSION_BYTES)
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise ValueError(f"not UTF-8: {exc.reason} at byte {exc.start}") from None
            try:
                return parse(text, str(self.root / name)), text
            except KeyError as exc:
                raise ValueError(f"not a mission for this vehicle: {exc}") from None

        got = self._load("mission.toml", read)
        if got is not None:
            return got
        prev = self._load("mission.toml.prev", read, main=False)
        if prev is None:
            return None
        if accept_prev is not None and accept_prev(prev[0]):
            self.problem(f"{self.root / 'mission.toml'}: "
                         f"{'unreadable' if 'mission.toml' in self._failed else 'missing'}; "
                         "the flight's mission taken from mission.toml.prev")
            return prev
        if "mission.toml" in self._failed:
            self.problem(f"{self.root / 'mission.toml.prev'}: the mission loaded before the "
                         "last one, not the flight in progress: not used either")
        return None

    # --- progress ------------------------------------------------------------------------

    def save_progress(self, progress: Progress) -> None:
        self._write_rotating("progress.json", progress.to_json())

    def load_progress(self) -> Progress | None:
        """The flight's progress: `progress.json` if good, else its `.prev` copy (one write
        older: at most the last visit or change of claims behind), else None (and, if a file
        was there, a problem)."""
        def read(name: str) -> Progress:
            return Progress.from_json(read_bounded(self.root / name, MAX_PROGRESS_BYTES))

        got = self._load("progress.json", read)
        if got is not None:
            return got
        got = self._load("progress.json.prev", read, main=False)
        main_bad = "progress.json" in self._failed
        if got is not None:
            # Missing with a backup there: a crash between the two renames of a write.
            self.problem(f"{self.root / 'progress.json'}: "
                         f"{'unreadable' if main_bad else 'missing'}; restored from "
                         "progress.json.prev (one write older)")
        elif main_bad or "progress.json.prev" in self._failed:
            self.problem(f"{self.root / 'progress.json'}: no good copy left: the flight's "
                         "progress (activation, visits, claims) is lost; starting inactive "
                         "with no claims")
        return got

    def unclear_progress(self) -> None:
        """Undo `clear_progress` (the new mission could not be taken after all): the flight
        set aside is the one in progress again."""
        with contextlib.suppress(OSError):
            os.replace(self.root / "progress.json.replaced", self.root / "progress.json")
        _sync_dir(self.root)

    def clear_progress(self) -> None:
        """A new mission: the former flight's progress is set aside as
        `progress.json.replaced` (never restored), and its backup removed (first: a crash
        in between must not leave a backup of the old flight to be restored)."""
        with contextlib.suppress(OSError):
            (self.root / "progress.json.prev").unlink()
        with contextlib.suppress(OSError):
            os.replace(self.root / "progress.json", self.root / "progress.json.replaced")
        self._trusted.discard("progress.json")
        _sync_dir(self.root)

    # --- replay protection ---------------------------------------------------------------

    def save_replay(self, data: bytes) -> None:
        self._write_rotating("replay.json", data)

    def load_replay(self, parse: Callable[[bytes], T]) -> T | None:
        """The replay protection's saved state, parsed (and validated) by `parse`."""
        def read(name: str) -> T:
            return parse(read_bounded(self.root / name, MAX_REPLAY_BYTES))

        got = self._load("replay.json", read)
        if got is not None:
            return got
        got = self._load("replay.json.prev", read, main=False)
        main_bad = "replay.json" in self._failed
        if got is not None and main_bad:
            self.problem(f"{self.root / 'replay.json'}: unreadable; restored from "
                         "replay.json.prev")
        elif got is None and (main_bad or "replay.json.prev" in self._failed):
            self.problem(f"{self.root / 'replay.json'}: no good copy left: peers' frames are "
                         "bounded by their age only")
        return got

    # --- state.json ----------------------------------------------------------------------

    def save_state(self, state: dict[str, Any]) -> None:
        self._write("state.json", json.dumps(state, indent=1).encode())

    # --- internals -----------------------------------------------------------------------

    def _load(self, name: str, read: Callable[[str], T], *, main: bool = True) -> T | None:
        """`read(name)`, or None: missing (quietly), or bad (a problem)."""
        try:
            value = read(name)
        except FileNotFoundError:
            return None
        except StateFileError as exc:
            self._failed.add(name)
            self.problem(str(exc))
            return None
        except (ValueError, TypeError, KeyError, IndexError, RecursionError) as exc:
            self._failed.add(name)
            self.problem(f"{self.root / name}: {exc}")
            return None
        if main:
            self._trusted.add(name)
        return value

    def _write_rotating(self, name: str, data: bytes) -> bool:
        """Write `name`; the old one becomes `name.prev` only if it was good (read back good,
        or written by this process): a corrupt file must not push out the good backup."""
        backup = self.root / f"{name}.prev" if name in self._trusted else None
        try:
            atomic_write(self.root / name, data, backup=backup)
        except OSError as exc:
            log.warning("state directory: cannot write %s: %s", self.root / name, exc)
            self.last_write_error = f"{self.root / name}: {exc.strerror or exc}"
            return False
        self._trusted.add(name)
        return True

    def _write(self, name: str, data: bytes) -> None:
        try:
            atomic_write(self.root / name, data)
        except OSError as exc:
            log.warning("state directory: cannot write %s: %s", self.root / name, exc)
