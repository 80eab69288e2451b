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


# --- reading back distrustfully (issue 13) ---------------------------------------------------

def flight(visited: dict[str, float] | None = None) -> Progress:
    return Progress(mission="m", activated_mono_s=time.monotonic() - 30.0,
                    activated_unix_s=time.time() - 30.0, boot_id=boot_id(),
                    visited=visited or {}, claims={"t2": (3, 17)})


def test_a_truncated_progress_file_is_restored_from_the_write_before(tmp_path: Path) -> None:
    sd = StateDir(tmp_path)
    sd.save_progress(flight({"t1": 40.0}))
    sd.save_progress(flight({"t1": 40.0, "t3": 80.0}))
    data = (tmp_path / "progress.json").read_bytes()
    (tmp_path / "progress.json").write_bytes(data[: len(data) // 2])  # a lost write
    again = StateDir(tmp_path)
    got = again.load_progress()
    assert got is not None and got.visited == {"t1": 40.0}  # one write older
    assert any("progress.json" in p and "progress.json.prev" in p for p in again.problems)


@pytest.mark.parametrize("key, value", [
    ("activated_mono_s", "NaN"), ("activated_unix_s", "Infinity"),
    ("activated_mono_s", "1e400"), ("activated_unix_s", "-5.0"),
    ("activated_mono_s", '"12"'), ("activated_mono_s", "true"),
    ("visited", '{"t1": NaN}'), ("visited", '{"t1": -1.0}'), ("visited", '{"t1": null}'),
    ("visited", "[]"), ("visited", '{"": 1.0}'),
    ("claims", '{"t2": [3]}'), ("claims", '{"t2": [true, 1]}'),
    ("claims", '{"t2": [3, -1]}'), ("claims", '{"t2": [3, 1.5]}'),
    ("claims", '{"t2": [3, 1e30]}'), ("mission", '""'), ("mission", "7"),
    ("boot_id", "null"),
])
def test_bad_values_in_progress_are_refused_and_named(tmp_path: Path, key: str,
                                                      value: str) -> None:
    doc = {"mission": '"m"', "activated_mono_s": "10.0", "activated_unix_s": "1.7e9",
           "boot_id": '"b"', "visited": "{}", "claims": "{}", key: value}
    text = "{" + ", ".join(f'"{k}": {v}' for k, v in doc.items()) + "}"
    (tmp_path / "progress.json").write_text(text)
    sd = StateDir(tmp_path)
    assert sd.load_progress() is None
    assert len(sd.problems) == 2, sd.problems  # what is wrong, and that nothing is left
    assert str(tmp_path / "progress.json") in sd.problems[0] and key in sd.problems[0]
    assert "no good copy left" in sd.problems[1]


def test_a_link_a_directory_a_fifo_or_a_huge_file_is_refused_before_reading(
        tmp_path: Path) -> None:
    import threading

    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_bytes(flight().to_json())
    sd_dir = tmp_path / "sd"
    sd_dir.mkdir()
    progress = sd_dir / "progress.json"
    progress.symlink_to(elsewhere)
    sd = StateDir(sd_dir)
    assert sd.load_progress() is None and "symbolic link" in sd.problems[0]
    progress.unlink()
    progress.mkdir()
    sd = StateDir(sd_dir)
    assert sd.load_progress() is None and "not a regular file" in sd.problems[0]
    progress.rmdir()
    os.mkfifo(progress)
    sd = StateDir(sd_dir)
    done: list[object] = []
    reader = threading.Thread(target=lambda: done.append(sd.load_progress()), daemon=True)
    reader.start()
    reader.join(10.0)  # (reading a FIFO with no writer would block for ever)
    assert done == [None] and "not a regular file" in sd.problems[0]
    progress.unlink()
    with open(progress, "wb") as f:
        f.truncate(64 << 20)  # sparse: 64 MiB of zeros
    sd = StateDir(sd_dir)
    assert sd.load_progress() is None and "over the" in sd.problems[0]


def test_a_corrupt_file_does_not_push_the_good_backup_out(tmp_path: Path) -> None:
    sd = StateDir(tmp_path)
    sd.save_progress(flight({"t1": 40.0}))
    sd.save_progress(flight({"t1": 40.0, "t3": 80.0}))
    (tmp_path / "progress.json").write_bytes(b'{"mission": "m", "activ')
    again = StateDir(tmp_path)
    got = again.load_progress()
    assert got is not None and got.visited == {"t1": 40.0}
    again.save_progress(flight({"t1": 40.0, "t4": 90.0}))  # the bad one is not rotated in
    assert Progress.from_json((tmp_path / "progress.json.prev").read_bytes()).visited == {
        "t1": 40.0}
    third = StateDir(tmp_path)
    third.save_progress(flight({"t5": 1.0}))  # read back good, so now it rotates
    assert third.load_progress() == flight({"t5": 1.0}).__class__.from_json(
        (tmp_path / "progress.json").read_bytes())


def test_a_new_mission_sets_the_old_flight_aside_for_good(tmp_path: Path) -> None:
    sd = StateDir(tmp_path)
    sd.save_progress(flight({"t1": 40.0}))
    sd.save_progress(flight({"t1": 40.0, "t3": 80.0}))
    sd.clear_progress()
    assert sd.load_progress() is None and sd.problems == []
    assert not (tmp_path / "progress.json.prev").exists()  # never restored from either
    kept = Progress.from_json((tmp_path / "progress.json.replaced").read_bytes())
    assert kept.visited == {"t1": 40.0, "t3": 80.0}


NOW = 1_750_000_000.0  # a set wall clock (unix s)


def test_incarnations_count_up_from_the_wall_clock(tmp_path: Path) -> None:
    sd = StateDir(tmp_path)
    assert sd.next_incarnation(NOW) == int(NOW)
    assert sd.next_incarnation(NOW) == int(NOW) + 1  # (restarted within the second)
    assert sd.next_incarnation(NOW + 100) == int(NOW) + 100
    assert sd.next_incarnation(100.0) == int(NOW) + 101  # the clock not set: counting
    assert sd.problems == []
    assert (tmp_path / "incarnation.prev").read_text().strip() == str(int(NOW) + 100)
    fresh = StateDir(tmp_path / "fresh")
    fresh.prepare()
    assert fresh.next_incarnation(100.0) == 0 and fresh.problems == []  # first start, no clock


@pytest.mark.parametrize("junk", [b"5x", b"", b"-3", b"\xff", b"9" * 40, b"1e3"])
def test_a_corrupt_incarnation_never_goes_backwards(tmp_path: Path, junk: bytes) -> None:
    sd = StateDir(tmp_path)
    for _ in range(6):
        sd.next_incarnation(100.0)  # a clock that is not set: 0..5, counted
    (tmp_path / "incarnation").write_bytes(junk)
    again = StateDir(tmp_path)
    n = again.next_incarnation(100.0)
    assert n > 5  # peers saw 5: anything at or below it they refuse as replays
    assert len(again.problems) == 1 and "incarnation" in again.problems[0]
    assert "incarnation.prev" in again.problems[0]
    assert StateDir(tmp_path).next_incarnation(100.0) == n + 1  # and on from there


def test_with_no_backup_the_state_file_or_the_clock_keeps_it_above(tmp_path: Path) -> None:
    (tmp_path / "incarnation").write_text("5x\n")
    (tmp_path / "state.json").write_text('{"incarnation": 41}')
    sd = StateDir(tmp_path)
    assert sd.next_incarnation(100.0) > 41 and "state.json (41)" in sd.problems[0]
    (tmp_path / "incarnation").unlink()
    assert not (tmp_path / "incarnation.prev").exists()  # (a bad value is never backed up)
    (tmp_path / "state.json").write_text("{")
    sd = StateDir(tmp_path)
    assert sd.next_incarnation(NOW) == int(NOW)  # gone, with a former life's files about
    assert "missing" in sd.problems[0] and "wall clock" in sd.problems[0]
    assert StateDir(tmp_path).next_incarnation(NOW) == int(NOW) + 1
    (tmp_path / "incarnation").write_text("3")  # below its backup copy: went backwards
    sd = StateDir(tmp_path)
    assert sd.next_incarnation(100.0) > int(NOW) and "not above its backup" in sd.problems[0]


def test_the_mission_backup_is_used_only_for_the_flight_in_progress(tmp_path: Path) -> None:
    def parse(text: str, source: str) -> str:
        if not text.startswith("name="):
            raise ValueError("not a mission")
        return text[5:]

    sd = StateDir(tmp_path)
    sd.save_mission("name=a")
    sd.save_mission("name=b")
    (tmp_path / "mission.toml").write_text("garbage")
    again = StateDir(tmp_path)
    assert again.load_mission(parse, accept_prev=lambda m: m == "b") is None
    assert any("not the flight in progress" in p for p in again.problems)
    again = StateDir(tmp_path)
    assert again.load_mission(parse, accept_prev=lambda m: m == "a") == ("a", "name=a")
    assert any("mission.toml.prev" in p for p in again.problems)


def test_an_incarnation_holding_5x_does_not_restart_the_count(tmp_path: Path) -> None:
    sd = StateDir(tmp_path)
    seen = [sd.next_incarnation() for _ in range(3)]
    assert seen == sorted(set(seen))  # increasing
    (tmp_path / "incarnation").write_text("5x\n")
    assert StateDir(tmp_path).next_incarnation() > seen[-1]  # (it used to be 0)
