"""The run directory of `ecops-sitl fly ... --out RUN_DIR` (docs/run-record.md): when it may
be written, and what `--overwrite` clears.

Rules, checked before anything is written:
- a new or empty directory is written;
- a non-empty one only with `--overwrite`, and only when it holds a run record
  (`summary.json`, or `scenario.toml` with `events.jsonl`: what an interrupted or failed run
  leaves); anything else is refused with one line naming the directory;
- `--overwrite` removes exactly the entries the run record owns (`RECORD_ENTRIES`, `*.tlog`)
  and leaves whatever else is there, so a new run starts clean: no daemon restores the
  former flight from `state/<vehicle>/`, no log or event line of it survives.

The owned entries are first moved into one hidden directory inside RUN_DIR (renames: all of
them or, undone, none), then that is deleted; a deletion that fails part-way leaves only the
hidden directory, which the next `--overwrite` removes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

SUMMARY = "summary.json"
SCENARIO = "scenario.toml"
EVENTS = "events.jsonl"
# Everything `ecops-sitl fly` writes into RUN_DIR, besides one `<vehicle>.tlog` per vehicle.
RECORD_ENTRIES = frozenset({SUMMARY, SCENARIO, EVENTS, "plans.jsonl", "network.json",
                            "snapshots.png", "final.png", "config", "logs", "state"})
TLOG_SUFFIX = ".tlog"
TRASH_PREFIX = ".overwritten-"


class RunDirError(Exception):
    """RUN_DIR cannot be used (one line, names the directory)."""


def owned(name: str) -> bool:
    """Whether an entry of RUN_DIR is part of the run record (or an old overwrite's trash)."""
    return (name in RECORD_ENTRIES or name.endswith(TLOG_SUFFIX)
            or name.startswith(TRASH_PREFIX))


def is_run_record(run_dir: Path) -> bool:
    """`run_dir` holds a run record: a finished one, or what an interrupted run left."""
    return (run_dir / SUMMARY).is_file() or ((run_dir / SCENARIO).is_file()
                                            and (run_dir / EVENTS).is_file())


def check(run_dir: Path, overwrite: bool) -> None:
    """Raise RunDirError unless `run_dir` may be written (the rules above)."""
    if not run_dir.exists():
        if run_dir.is_symlink():
            raise RunDirError(f"--out {run_dir}: a dangling symbolic link")
        return
    if not run_dir.is_dir():
        raise RunDirError(f"--out {run_dir}: exists and is not a directory")
    try:
        empty = next(os.scandir(run_dir), None) is None
    except OSError as exc:
        raise RunDirError(f"--out {run_dir}: cannot read: {exc.strerror or exc}") from None
    if empty:
        return
    record = is_run_record(run_dir)
    if not overwrite:
        if record:
            raise RunDirError(f"--out {run_dir}: holds a run record already (use --overwrite "
                              "to replace it)")
        raise RunDirError(f"--out {run_dir}: not empty (give a new or empty directory)")
    if not record:
        raise RunDirError(f"--out {run_dir}: not empty and not a run record (no {SUMMARY}, "
                          f"no {SCENARIO} with {EVENTS}); --overwrite replaces only a run "
                          "record")


def clear(run_dir: Path) -> list[str]:
    """Remove the run record's entries from `run_dir` (after `check(run_dir, True)`); returns
    the names removed. Entries the record does not own stay."""
    if not run_dir.is_dir():
        return []
    names = sorted(e.name for e in os.scandir(run_dir) if owned(e.name))
    if not names:
        return []
    try:
        trash = Path(tempfile.mkdtemp(prefix=TRASH_PREFIX, dir=run_dir))
    except OSError as exc:
        raise RunDirError(f"--out {run_dir}: cannot replace the run record: "
                          f"{exc.strerror or exc}") from None
    moved: list[str] = []
    try:
        for name in names:  # an earlier overwrite's leftover trash goes too
            os.rename(run_dir / name, trash / name)  # a symlink moves as itself, unfollowed
            moved.append(name)
    except OSError as exc:
        failed = name
        for back in reversed(moved):  # all or nothing: put back what was moved
            with contextlib.suppress(OSError):
                os.rename(trash / back, run_dir / back)
        with contextlib.suppress(OSError):
            trash.rmdir()
        raise RunDirError(f"--out {run_dir}: cannot replace the run record: {failed}: "
                          f"{exc.strerror or exc}") from None
    _remove(trash)
    return names


def _remove(path: Path) -> None:
    """Delete the trash directory without following symbolic links in it; a failure is a
    warning (the run record is out of the way already)."""
    problems: list[str] = []

    def note(_func: object, where: str, exc: BaseException) -> None:
        problems.append(f"{where}: {exc}")

    if sys.version_info >= (3, 12):
        shutil.rmtree(path, onexc=note)
    else:
        shutil.rmtree(path, onerror=lambda f, w, info: note(f, w, info[1]))
    if problems:
        log.warning("could not delete all of the former run record in %s (%s); the next "
                    "--overwrite tries again", path, problems[0])
