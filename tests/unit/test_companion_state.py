"""The daemon's state directory (`companion.state`): atomic, durable writes and the flight
progress a restarted daemon carries on from (issue 8)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from companion.state import Progress, StateDir, atomic_write, boot_id


def test_progress_round_trips(tmp_path: Path) -> None:
    sd = StateDir(tmp_path / "uav1")
    sd.prepare()
    assert sd.load_progress() is None
    p = Progress(mission="m", activated_mono_s=time.monotonic() - 12.5,
                 activated_unix_s=time.time() - 12.5, boot_id=boot_id(),
                 visited={"t1": 40.25}, claims={"t2": (3, 17), "t3": (3, 18)})
    sd.save_progress(p)
    got = sd.load_progress()
    assert got == p
    assert got is not None and got.activated_ago_s() == pytest.approx(12.5, abs=1.0)
    sd.clear_progress()
    assert sd.load_progress() is None


def test_after_a_reboot_the_wall_clock_counts(tmp_path: Path) -> None:
    p = Progress(mission="m", activated_mono_s=1e9, activated_unix_s=time.time() - 30.0,
                 boot_id="another boot")
    assert p.activated_ago_s() == pytest.approx(30.0, abs=1.0)


@pytest.mark.parametrize("junk", [b"", b"{", b"[]", b'{"mission": 1}', b"\xff\xfe",
                                  b'{"mission": "m", "activated_mono_s": "x"}'])
def test_a_damaged_progress_file_is_ignored(tmp_path: Path, junk: bytes) -> None:
    sd = StateDir(tmp_path)
    (tmp_path / "progress.json").write_bytes(junk)
    assert sd.load_progress() is None


def test_atomic_write_syncs_the_file_and_its_directory(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[str] = []
    real = os.fsync

    def watch(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", watch)
    target = tmp_path / "state.json"
    atomic_write(target, b"new")
    assert target.read_bytes() == b"new"
    assert len(synced) == 2
    assert Path(synced[0]).parent == tmp_path and Path(synced[0]).name.startswith(".state.json.")
    assert Path(synced[1]) == tmp_path


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "mission.toml"
    atomic_write(target, b"old")

    def fail(fd: int) -> None:
        raise OSError(5, "I/O error")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OSError):
        atomic_write(target, b"new")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mission.toml"]
