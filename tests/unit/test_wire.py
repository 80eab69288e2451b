"""Typed, bounded decoding of the team's JSON payloads (`companion.wire`): what a daemon sends
decodes with every field it has; what a stranger sends is refused with a reason (`oversized`,
`malformed`), by its size before any parse and by its type at its field, and nothing but
`WireError` ever comes out (no `RecursionError`, no `ValueError` deep in a table)."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import pytest

from companion import wire
from companion.security import Guard
from ecops.market.auth import TeamKey

from .daemon_helpers import daemon

KEY = TeamKey(b"team-key-for-the-wire-test-0123456789")


class Net:
    """Records what the daemon publishes (its events and state), as `Network` would send."""

    is_open = True

    def __init__(self) -> None:
        self.sent: list[tuple[str, bytes]] = []

    def publish_event(self, event: dict[str, Any]) -> None:
        self.sent.append(("event", wire.encode(event)))

    def publish_state(self, state: dict[str, Any]) -> None:
        self.sent.append(("state", wire.encode(state)))

    def publish_plan(self, plan: dict[str, Any]) -> None:
        self.sent.append(("plan", wire.encode(plan)))

    def publish_market(self, payload: bytes) -> None:
        pass


def test_a_daemons_state_decodes_with_every_field_it_sends(tmp_path: Path) -> None:
    d, _clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None
    d.worker.close()
    d.network = None  # (the stand-in has no guard to count with)
    state = d.state()
    st = wire.state(wire.encode(state))
    decoded = wire.plain(st)
    # Every key the daemon sends is in the schema (so `status --json` drops nothing) ...
    assert set(state) <= set(decoded), set(state) - set(decoded)
    # ... and comes back as sent (no mission time yet, no telemetry: nulls; NaN -> null).
    assert decoded["vehicle"] == "uav1" and decoded["roster"] == ["uav1", "uav2"]
    assert decoded["battery_percent"] is None  # the daemon's `fin` of a NaN
    for k, v in state.items():
        assert decoded[k] == json.loads(json.dumps(v)), k


def test_a_daemons_events_and_plans_decode(tmp_path: Path) -> None:
    d, _clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None
    d.worker.close()
    net = Net()
    d.network = net  # type: ignore[assignment]
    d.event("visited", target="t1")
    d.event("market_round", trades=[{"task": "t2", "gain": math.inf}], node="uav1")
    plan = {"vehicle": "uav1", "t": None, "phase": "offline",
            "waypoints": [[37.741, -92.139], [37.742, -92.138]], "times_s": [0.0, 5.5],
            "current": None, "marks_s": [], "order": ["t1"], "J": -math.inf,
            "feasible": False}
    net.publish_plan(plan)
    kinds = [wire.event(data).kind for kind, data in net.sent if kind == "event"]
    assert kinds == ["visited", "market_round"]
    assert wire.visit(net.sent[0][1]).target == "t1"
    [(_, data)] = [x for x in net.sent if x[0] == "plan"]
    p = wire.plan(data)
    assert p.waypoints == ((37.741, -92.139), (37.742, -92.138)) and p.J is None


BAD_STATES = [
    (b'{"vehicle": "uav9", "current_waypoint": "x"}', "malformed", "current_waypoint"),
    (b'{"vehicle": "uav9", "tasks": "t1"}', "malformed", "tasks"),
    (b'{"vehicle": "uav9", "lat": 91.0}', "malformed", "lat"),
    (b'{"vehicle": "uav9", "rejected": {"total": -1}}', "malformed", "total"),
    (b'{"vehicle": 7}', "malformed", "vehicle"),
    (b'{"current_waypoint": 3}', "malformed", "vehicle"),
    (b"[" * 60_000, "malformed", "state"),  # a list, not an object
    (b'{"vehicle": "u", "x": ' + b"[" * 60_000 + b"}", "malformed", "deep"),  # skipped: deep
    (b"[" * 200_000, "oversized", "limit"),
    (b'{"vehicle": "u", "pad": "' + b"x" * 70_000 + b'"}', "oversized", "limit"),
    (b"{", "malformed", "state"),
    (b'{"vehicle": "u", "t": NaN}', "malformed", "state"),
]


@pytest.mark.parametrize(("payload", "reason", "where"), BAD_STATES)
def test_a_bad_state_is_refused_with_its_reason(payload: bytes, reason: str, where: str) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.state(payload)
    assert info.value.reason == reason
    assert where in str(info.value)


def test_an_object_keeps_its_other_keys_and_is_refused_as_the_typed_decode_refuses() -> None:
    """`decode_object`: one parse, the typed check of it, every key kept (an event's own)."""
    ev = b'{"kind": "visited", "vehicle": "uav1", "target": "T1", "t": 3.5, "miss_m": 12.0}'
    assert wire.decode_object(wire.Event, ev, wire.MAX_EVENT_BYTES) == {
        "kind": "visited", "vehicle": "uav1", "target": "T1", "t": 3.5, "miss_m": 12.0}
    for payload, reason, _ in BAD_STATES:
        with pytest.raises(wire.WireError) as info:
            wire.decode_object(wire.State, payload, wire.MAX_STATE_BYTES)
        assert info.value.reason == reason, payload[:40]


def test_size_comes_before_any_parse() -> None:
    # 50 MB of a well-formed status request is refused by its length alone.
    big = b'{"cmd": "status", "pad": "' + b"x" * (50 * 1024 * 1024) + b'"}'
    for decode in (wire.command, wire.answer, wire.state, wire.plan, wire.event,
                   wire.mission_put):
        with pytest.raises(wire.WireError) as info:
            decode(big)
        assert info.value.reason == "oversized", decode
    assert wire.read_only_request(big) is None


def test_commands_are_typed() -> None:
    body = wire.command(b'{"cmd": "target_add", "id": "t9", "lat": 37.75, "lon": -92.14, '
                        b'"window_s": [0, 100], "extra": {"a": [1, 2]}}')
    assert body == {"cmd": "target_add", "id": "t9", "lat": 37.75, "lon": -92.14,
                    "window_s": [0.0, 100.0]}
    assert wire.command(b'{"cmd": "activate"}') == {"cmd": "activate"}
    for bad in (b'{"cmd": "target_add", "lat": "north"}', b'{"cmd": 1}', b"[]", b"",
                b'{"cmd": "target_add", "window_s": [1, 2, 3]}', b"[" * 60_000):
        with pytest.raises(wire.WireError):
            wire.command(bad)


def test_only_a_small_plain_status_or_ping_is_read_only() -> None:
    assert wire.read_only_request(b'{"cmd": "status"}') == {"cmd": "status"}
    assert wire.read_only_request(b' {"cmd":"ping"} ') == {"cmd": "ping"}
    for other in (b'{"cmd": "activate"}', b'{"cmd": "status", "scenario": "x"}', b"[" * 500,
                  b'{"cmd": "status"' + b" " * 2000 + b"}", b"status", b"\xff\xfe"):
        assert wire.read_only_request(other) is None, other


def test_answers_keep_only_what_they_say() -> None:
    data = wire.answer_bytes({"vehicle": "uav1", "cmd": "activate", "ok": False,
                              "error": "e" * 5000, "nonce": "ab12"})
    a = wire.answer(data)
    assert a.nonce == "ab12" and a.error is not None and len(a.error) == wire.MAX_ERROR_CHARS
    assert wire.plain(wire.answer(b'{"vehicle": "uav1", "ok": true, "cmd": "ping"}')) == {
        "vehicle": "uav1", "ok": True, "cmd": "ping"}
    for bad in (b'{"vehicle": "uav1"}', b'{"vehicle": "uav1", "ok": "yes"}',
                b'{"vehicle": "uav1", "ok": true, "nonce": "a b"}',
                b'{"vehicle": "uav1", "ok": true, "state": {"vehicle": "uav1", '
                b'"current_waypoint": "x"}}'):
        with pytest.raises(wire.WireError):
            wire.answer(bad)


def test_a_frame_is_read_without_the_key_but_not_trusted() -> None:
    g = Guard(KEY, "uav1", 3)
    frame = g.seal("ecops/t/cmd/uav1", b'{"vehicle": "uav1", "ok": true}')
    assert wire.frame_unverified(frame) == ("ecops/t/cmd/uav1", "uav1",
                                            b'{"vehicle": "uav1", "ok": true}')
    for junk in (b"ECA1", b"ECA1" + b"\x00" * 40, frame[:-33], b'{"ok": true}'):
        with pytest.raises(wire.WireError):
            wire.frame_unverified(junk)


def test_encoding_never_writes_what_json_cannot_read() -> None:
    import numpy as np

    data = wire.encode({"a": math.nan, "b": -math.inf, "c": np.float64(2.5), "d": np.int64(3),
                        "e": (1, 2)})
    assert json.loads(data) == {"a": None, "b": None, "c": 2.5, "d": 3, "e": [1, 2]}
    with pytest.raises(TypeError):
        wire.encode({"p": Path("/")})


def test_decoders_run_in_a_fresh_thread_too() -> None:
    # zenoh calls back on its own threads: the depth bound must hold there as well.
    async def main() -> list[str]:
        def decode() -> list[str]:
            out = []
            for p in (b"[" * 60_000, b'{"vehicle": "u", "x": ' + b"[" * 60_000 + b"}"):
                try:
                    wire.state(p)
                except wire.WireError as exc:
                    out.append(exc.reason)
            return out
        return await asyncio.to_thread(decode)

    assert asyncio.run(main()) == ["malformed", "malformed"]


def test_status_shows_what_a_state_directory_could_not_be_trusted_with() -> None:
    import io

    from rich.console import Console

    from groundstation.status import status_table

    st = wire.plain(wire.state(json.dumps({
        "vehicle": "uav2", "team": "t", "t": 1.0,
        "state_errors": ["progress.json: not JSON; restored from progress.json.prev"]}).encode()))
    out = io.StringIO()
    Console(file=out, width=200).print(status_table("t", {"uav2": st}, []))
    assert "uav2: progress.json: not JSON; restored from progress.json.prev" in out.getvalue()


def test_a_state_carries_its_loop_rates_and_refuses_bad_ones() -> None:
    loops = {"coordination-10hz": {"ticks": 21, "skipped": 850, "last_lag_s": 0.0,
                                   "worst_lag_s": 85.0, "overdue_s": 12.5}}
    st = wire.plain(wire.state(json.dumps({"vehicle": "uav1", "loops": loops}).encode()))
    assert st["loops"] == loops
    bad = {"coordination-10hz": {"ticks": -1}}
    with pytest.raises(wire.WireError):
        wire.state(json.dumps({"vehicle": "uav1", "loops": bad}).encode())
