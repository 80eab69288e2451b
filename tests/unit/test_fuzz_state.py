"""Fuzzing what the daemon reads back from its state directory, and replays across restarts
(issue 13).

State files: whatever bytes `progress.json`, `incarnation` or `replay.json` hold (mutations of
good files, random JSON, random bytes), reading them back raises nothing; it gives a value
that passes every check (finite numbers, ranges, sizes) or nothing and a problem naming the
file; a good backup copy is then used; an incarnation never comes out at or below one that
was used.

Replays: a model of a peer (restarting, so its incarnation grows and its counter starts
again), a receiver (restarting, restoring what it saved through `replay.json`, saved late or
early) and a stranger replaying any frame ever sent: no frame is accepted twice over all the
receiver's lives, and every frame sent after the receiver's last start is accepted the first
time it is heard.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.security import parse_replay, replay_json
from companion.state import MAX_COUNT, Progress, StateDir
from ecops.market.auth import ReplayGuard, SenderRecord

GOOD = Progress(mission="paper-fig11", activated_mono_s=1234.5, activated_unix_s=1.75e9,
                boot_id="b0a7", visited={"t1": 40.25, "t3": 180.0},
                claims={"t2": (3, 17), "t4": (4, 2)})

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                  max_size=4),
    max_leaves=12)


@st.composite
def damaged_progress(draw: st.DrawFn) -> bytes:
    """progress.json as a lost write, a bit flip, an edit or junk would leave it."""
    data = GOOD.to_json()
    how = draw(st.sampled_from(["truncate", "flip", "value", "junk", "insert"]))
    if how == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    if how == "flip":
        i = draw(st.integers(0, len(data) - 1))
        return data[:i] + bytes([data[i] ^ (1 << draw(st.integers(0, 7)))]) + data[i + 1:]
    if how == "value":
        doc: dict[str, Any] = json.loads(data)
        path = draw(st.sampled_from([("mission",), ("activated_mono_s",),
                                     ("activated_unix_s",), ("boot_id",), ("visited",),
                                     ("visited", "t1"), ("claims",), ("claims", "t2"),
                                     ("extra",)]))
        value = draw(json_values)
        if len(path) == 1:
            doc[path[0]] = value
        else:
            doc[path[0]][path[1]] = value
        return json.dumps(doc).encode()
    if how == "insert":
        i = draw(st.integers(0, len(data)))
        return data[:i] + draw(st.binary(min_size=1, max_size=20)) + data[i:]
    return draw(st.binary(max_size=300))


def check_progress(p: Progress) -> None:
    """Every value a restored daemon would use is sane."""
    assert isinstance(p.mission, str) and 0 < len(p.mission) <= 256
    assert isinstance(p.activated_mono_s, float) and math.isfinite(p.activated_mono_s)
    for x in (p.activated_unix_s, *p.visited.values()):
        assert isinstance(x, float) and math.isfinite(x) and x >= 0.0
    for k, (e, s) in p.claims.items():
        assert isinstance(k, str) and type(e) is int and type(s) is int
        assert 0 <= e <= MAX_COUNT and 0 <= s <= MAX_COUNT
    assert math.isfinite(p.activated_ago_s())
    assert Progress.from_json(p.to_json()) == p


FUZZ = settings(max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(data=damaged_progress(), backup=st.booleans())
def test_damaged_progress_is_never_trusted_and_the_backup_is_taken(
        tmp_path: Path, data: bytes, backup: bool) -> None:
    root = tmp_path / "sd"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    (root / "progress.json").write_bytes(data)
    if backup:
        (root / "progress.json.prev").write_bytes(GOOD.to_json())
    sd = StateDir(root)
    got = sd.load_progress()
    if got is not None:
        check_progress(got)
    try:
        Progress.from_json(data)
        main_good = True
    except ValueError:
        main_good = False
    if main_good:
        assert got is not None and sd.problems == []
    else:
        assert sd.problems and str(root / "progress.json") in sd.problems[0]
        assert got == (GOOD if backup else None)


@FUZZ
@given(junk=st.binary(max_size=40) | st.text(max_size=20).map(str.encode),
       used=st.integers(0, 10**6), clock_set=st.booleans())
def test_a_damaged_incarnation_never_comes_out_at_or_below_one_used(
        tmp_path: Path, junk: bytes, used: int, clock_set: bool) -> None:
    root = tmp_path / "sd"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    # The last start wrote `used` (and its backup the one before); then the file was damaged.
    (root / "incarnation.prev").write_text(f"{used - 1 if used else 0}\n")
    (root / "incarnation").write_bytes(junk)
    now = 1.75e9 if clock_set else 100.0
    n = StateDir(root).next_incarnation(now)
    assert n > used
    assert n >= (int(now) if clock_set else 0)
    assert 0 <= n <= MAX_COUNT
    assert StateDir(root).next_incarnation(now) == n + 1  # what was written reads back


@FUZZ
@given(data=st.binary(max_size=200) | json_values.map(lambda v: json.dumps(v).encode())
       | st.lists(st.lists(json_values, max_size=5), max_size=4).map(
           lambda s: json.dumps({"version": 1, "senders": s}).encode()))
def test_a_damaged_replay_file_is_refused_by_name_or_read_sane(tmp_path: Path,
                                                               data: bytes) -> None:
    try:
        records = parse_replay(data)
    except ValueError:
        records = None
    root = tmp_path / "sd"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    (root / "replay.json").write_bytes(data)
    sd = StateDir(root)
    assert sd.load_replay(parse_replay) == records
    if records is None:
        assert sd.problems and "replay.json" in sd.problems[0]
    else:
        for r in records:
            assert 0 <= r.incarnation <= MAX_COUNT and 0 <= r.counter <= MAX_COUNT
            assert r.offset_ms is None or abs(r.offset_ms) <= 10**13
        assert parse_replay(replay_json(records)) == records


# --- replays across restarts --------------------------------------------------------------

Action = tuple[str, int, int]
actions = st.lists(st.tuples(
    st.sampled_from(["send", "send", "send", "drop", "replay", "save", "restart_rx",
                     "restart_tx", "wait"]),
    st.integers(0, 1), st.integers(0, 10**6)), min_size=1, max_size=80)


@settings(max_examples=300, deadline=None)
@given(script=actions, skews=st.tuples(st.integers(-10**9, 10**9), st.integers(-10**6, 10**6)))
def test_no_frame_is_accepted_twice_over_the_receivers_lives(
        script: list[Action], skews: tuple[int, int]) -> None:
    now = 1_750_000_000_000  # the receiver's clock, ms
    incarnation = [1_700_000_000, 5]  # two peers
    counter = [0, 0]
    sent: list[tuple[str, int, int, int]] = []  # (sender, incarnation, counter, time_ms)
    accepted: set[tuple[str, int, int]] = set()
    rx = ReplayGuard()
    started = now
    saved: list[SenderRecord] = []
    known_added = 0

    def hear(frame: tuple[str, int, int, int], delay_ms: int) -> str | None:
        nonlocal known_added
        s, inc, ctr, t = frame
        why = rx.admit(s, inc, ctr, t, now + delay_ms)
        if why is None:
            assert (s, inc, ctr) not in accepted, (frame, "accepted twice")
            accepted.add((s, inc, ctr))
        if rx.senders_added != known_added:  # a sender first heard: saved on the next tick
            known_added = rx.senders_added
            saved[:] = parse_replay(replay_json(rx.export()))
        return why

    for what, who, n in script:
        sender = f"uav{who + 2}"
        if what in ("send", "drop"):
            counter[who] += 1
            frame = (sender, incarnation[who], counter[who], now + skews[who])
            sent.append(frame)
            if what == "send":  # heard (after up to 0.5 s in transit) the first time
                assert frame[3] >= started + skews[who]
                assert hear(frame, n % 500) is None, frame
        elif what == "replay" and sent:
            hear(sent[n % len(sent)], n % 500)
        elif what == "save":
            saved[:] = parse_replay(replay_json(rx.export()))
        elif what == "restart_rx":  # killed; systemd starts it again at least 1 s later
            now += 1_000 + n % 5_000
            rx = ReplayGuard()
            rx.restore(list(saved), now)
            known_added = rx.senders_added
            started = now
        elif what == "restart_tx":
            incarnation[who] += 1 + n % 3
            counter[who] = 0
        now += n % 2_000
