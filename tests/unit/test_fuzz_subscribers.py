"""The fuzz corpus at the daemon's market subscriber (issue 8, hostile input): every payload is
refused at the right layer and counted by reason, and refused payloads change no state.

Three ways in, as a stranger and as a team member: the corpus as sent (unsigned), signed with
a wrong key, and signed with the team key (a member's bug): the first two never get past the
signature check (`companion.security.Guard`), the third reaches the codec in
`MarketCoordination.step`, which refuses and counts what does not decode, and the node's state
(`MarketNode.snapshot`) is the same after as before.

The same at the command queryable (`companion.network.judge_command`: size, signature, typed
parse) and, on the ground station's side, at the answers it reads
(`companion.network.read_answer`) and the states, plans and events it decodes
(`companion.wire`): nothing but a refusal, counted once, ever comes out (issue 13).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import wire
from companion.coordination import MarketCoordination, market_config
from companion.network import judge_command, read_answer
from companion.security import Guard, wall_ms
from ecops.market import auth
from ecops.market.auth import TeamKey
from ecops.market.codec import CodecError, decode
from ecops.market.valuation import TourValuer
from ecops.scenario import parse_scenario
from tests.unit.fuzz_strategies import (
    FUZZ_EXAMPLES,
    SAMPLE_ANSWERS,
    SAMPLE_COMMANDS,
    SAMPLE_EVENT,
    SAMPLE_PLAN,
    SAMPLE_STATE,
    hostile_json,
)
from tests.unit.test_fuzz_codec import NEVER_VALID, corpus

ROOT = Path(__file__).resolve().parents[2]
KEY = TeamKey(b"team-key-for-the-fuzz-test-0123456789")
WRONG = TeamKey(b"not-the-team-key-at-all-0123456789ab")
CH = "ecops/t/market/uav2"


def coordination() -> MarketCoordination:
    src = ROOT / "scenarios" / "paper-fig11.toml"
    mission = parse_scenario(src.read_bytes(), str(src))
    me = mission.vehicles[0].id
    mc = MarketCoordination(mission, me, TourValuer.for_vehicle(mission, me),
                            market_config(10.0, 1.0))
    mc.step([], frozenset({me}), [], 0.0)  # presence known, first timers run
    return mc


def test_strangers_never_get_past_the_signature() -> None:
    rx = Guard(KEY, "uav1", 1)
    n = 0
    for i, (_, payload) in enumerate(corpus()):
        n += 1
        assert rx.verify("market", payload, channels=frozenset({CH}), sender="uav2") is None
        forged = auth.seal(WRONG, CH, "uav2", 1, i + 1, 0, payload)
        assert rx.verify("market", forged, channels=frozenset({CH}), sender="uav2") is None
    counts = rx.counts()
    # The corpus holds payloads over the size limit: as a raw frame they are "oversized";
    # every other unsigned one is "unsigned", every forged one "bad_signature".
    assert counts["total"] == 2 * n
    assert counts["by_reason"]["bad_signature"] + counts["by_reason"].get("oversized", 0) >= n
    assert counts["by_reason"]["unsigned"] > 0.9 * n
    assert set(counts["by_reason"]) <= {"unsigned", "bad_signature", "oversized"}


def test_a_members_bad_payloads_are_counted_and_change_nothing() -> None:
    rx = Guard(KEY, "uav1", 1)
    tx = Guard(KEY, "uav2", 1)
    mc = coordination()
    before = mc.node.snapshot()
    bad: list[tuple[str, bytes]] = []
    expected: Counter[str] = Counter()
    for kind, payload in corpus():
        if kind not in NEVER_VALID:
            continue
        try:
            decode(payload)
            raise AssertionError(f"{kind} decoded")
        except CodecError as exc:
            expected[exc.reason] += 1
        heard = rx.verify("market", tx.seal(CH, payload), channels=frozenset({CH}),
                          sender="uav2")
        if heard is None:  # only frames over the frame limit stop here
            assert rx.counts()["by_reason"] == {"oversized": rx.counts()["total"]}
            expected["oversized"] -= 1
            continue
        bad.append(("uav2", heard))
    assert len(bad) > 4000
    _, view = mc.step(bad, None, [], 0.0)
    assert mc.node.snapshot() == before
    assert sum(view.rejected.values()) == len(bad)
    assert {r: n for r, n in view.rejected.items()} == {r: n for r, n in expected.items() if n}
    assert {"malformed", "wrong_version", "oversized"} <= set(view.rejected)


def test_a_member_cannot_speak_for_another() -> None:
    from ecops.market.codec import encode
    from tests.unit.market_samples import samples

    mc = coordination()
    before = mc.node.snapshot()
    claims = [m for m in samples() if type(m).__name__ == "CoordinatorClaim"]
    assert claims
    forged = [("uav2", encode(m)) for m in claims if m.sender != "uav2"]
    assert forged
    _, view = mc.step(forged, None, [], 0.0)
    assert view.rejected == {"wrong_sender": len(forged)}
    assert mc.node.snapshot() == before


# --- the command queryable -----------------------------------------------------------------

FUZZ = settings(max_examples=FUZZ_EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
CMD = "ecops/t/cmd/uav1"
CMD_CHANNELS = frozenset({CMD, "ecops/t/cmd/*"})


def judged(rx: Guard, data: bytes) -> tuple[dict[str, Any] | None, str | None]:
    """`judge_command`, checked: a body or an error, never both, never an exception; a
    refusal counted exactly once; a body a typed command."""
    before = rx.counts()["total"]
    body, error = judge_command(rx, data, channels=CMD_CHANNELS)
    assert (body is None) != (error is None)
    assert rx.counts()["total"] == before + (body is None)
    if body is not None:
        assert isinstance(body["cmd"], str)
        assert body == wire.command(wire.encode(body))
    return body, error


def three_ways(payload: bytes, i: int) -> list[tuple[str, bytes]]:
    """The payload unsigned, signed with a wrong key, and signed with the team key."""
    return [("unsigned", payload),
            ("forged", auth.seal(WRONG, CMD, "gs-x", 1, i + 1, wall_ms(), payload)),
            ("member", auth.seal(KEY, CMD, "gs-m", 1, i + 1, wall_ms(), payload))]


def test_the_corpus_at_the_command_queryable() -> None:
    keyed, unkeyed = Guard(KEY, "uav1", 1), Guard(None, "uav1", 1)
    through: Counter[str] = Counter()
    for i, (_, payload) in enumerate(corpus()):
        if i % 4:  # a quarter of it (every kind of payload is there): ~3 s
            continue
        for how, data in three_ways(payload, i):
            body, error = judged(keyed, data)
            if body is not None:
                through[how] += 1
            elif how != "member":
                assert error is not None and error.startswith("refused: "), error
        judged(unkeyed, payload)
    # msgpack is not JSON: nothing of the market corpus is a command, however it comes.
    assert through == Counter()
    reasons = keyed.counts()["by_reason"]
    assert set(reasons) == {"unsigned", "bad_signature", "malformed"}, reasons


@FUZZ
@given(payload=hostile_json(SAMPLE_COMMANDS), i=st.integers(0, 2**31))
def test_any_command_payload_is_refused_or_typed_never_raised(payload: bytes, i: int) -> None:
    keyed, unkeyed = Guard(KEY, "uav1", 1), Guard(None, "uav1", 1)
    for how, data in three_ways(payload, i):
        body, _ = judged(keyed, data)
        if how == "forged":
            assert body is None
        if how == "unsigned" and body is not None:  # only a plain status/ping, nothing else
            assert body in ({"cmd": "status"}, {"cmd": "ping"})
    judged(unkeyed, payload)


def test_size_then_signature_then_parse() -> None:
    rx = Guard(KEY, "uav1", 1)
    big = b'{"cmd": "status", "pad": "' + b"x" * (50 * 1024 * 1024) + b'"}'
    assert judged(rx, big)[1] == (f"refused: oversized: a command of {len(big)} bytes is "
                                  f"over the {wire.MAX_COMMAND_BYTES}-byte limit")
    assert "unsigned" in str(judged(rx, b"[" * 60_000)[1])
    assert "bad command" in str(judged(rx, three_ways(b"[" * 60_000, 1)[2][1])[1])
    assert judged(rx, b'{"cmd": "status"}')[0] == {"cmd": "status"}
    assert "unsigned" in str(judged(rx, b'{"cmd": "activate"}')[1])
    assert judged(rx, three_ways(b'{"cmd": "activate"}', 2)[2][1])[0] == {"cmd": "activate"}
    assert rx.counts()["by_reason"] == {"oversized": 1, "unsigned": 2, "malformed": 1}


# --- answers, at the ground station --------------------------------------------------------

GS_KEY_GUARD = "gs-fuzz"
NONCE = "n0nce"


def answer_frame(body: dict[str, Any], *, by: str = "uav1", on: str = CMD,
                 key: TeamKey | None = KEY, nonce: str | None = NONCE) -> bytes:
    """An answer as a daemon sends it (`Command.reply`): its nonce, signed for its key."""
    data = wire.answer_bytes({**body, **({} if nonce is None else {"nonce": nonce})})
    return data if key is None else Guard(key, by, 1).seal(on, data)


def test_only_the_vehicles_own_answer_to_this_request_is_genuine() -> None:
    ok = {"vehicle": "uav1", "cmd": "activate", "ok": True, "t": 0.0}

    def judge(data: bytes, guard: Guard | None = None, on: str = CMD) -> str:
        r = read_answer(guard or Guard(KEY, GS_KEY_GUARD, 1), "t", on, data, nonce=NONCE,
                        cmd="activate")
        assert (r.answer is None) != (r.refused is None)
        return "genuine" if r.answer is not None else str(r.refused)

    assert judge(answer_frame(ok)) == "genuine"
    assert judge(answer_frame(ok, key=None)) == "unsigned"
    assert judge(answer_frame(ok, key=WRONG)) == "bad_signature"
    assert judge(answer_frame(ok, nonce="other")) == "replay"
    assert judge(answer_frame(ok, nonce=None)) == "replay"
    assert judge(answer_frame({**ok, "cmd": "status"})) == "replay"
    assert judge(answer_frame(ok, on="ecops/t/cmd/uav1"), on="ecops/t/cmd/uav2") == \
        "wrong_channel"
    assert judge(answer_frame(ok, by="uav2", on="ecops/t/cmd/uav2"), on="ecops/t/cmd/uav2") \
        == "wrong_sender"
    assert judge(answer_frame({**ok, "vehicle": "uav2"})) == "wrong_sender"
    assert judge(answer_frame(ok), on="ecops/t/cmd/*") == "wrong_channel"
    assert judge(answer_frame(ok), on="ecops/other/cmd/uav1") == "wrong_channel"
    odd = "ecops/t/cmd/uav1\nuav2"  # a key to be printed: the name shown is "?"
    r = read_answer(Guard(KEY, GS_KEY_GUARD, 1), "t", odd, answer_frame(ok, on=odd),
                    nonce=NONCE, cmd="activate")
    assert (r.vehicle, r.refused) == ("?", "wrong_channel")
    # Without a key the shape is all a reader can check: a signed answer is read, unverified.
    keyless = Guard(None, GS_KEY_GUARD, 1)
    assert judge(answer_frame(ok, key=WRONG), keyless) == "genuine"
    assert judge(answer_frame(ok, key=None), keyless) == "genuine"
    assert judge(answer_frame(ok, key=None, nonce="other"), keyless) == "replay"
    assert judge(answer_frame(ok, on="ecops/t/cmd/uav2"), keyless) == "wrong_channel"
    r = read_answer(Guard(KEY, GS_KEY_GUARD, 1), "t", CMD, answer_frame(ok), nonce=NONCE,
                    cmd="activate")
    assert r.answer == ok  # decoded, the nonce consumed


@FUZZ
@given(payload=hostile_json(SAMPLE_ANSWERS),
       how=st.sampled_from(["plain", "member", "wrong"]),
       on=st.sampled_from([CMD, "ecops/t/cmd/uav2", "ecops/t/cmd/", "ecops/t/cmd/a/b",
                           "ecops/t/state/uav1", "x"]),
       keyed=st.booleans())
def test_any_reply_is_judged_never_raised(payload: bytes, how: str, on: str,
                                          keyed: bool) -> None:
    data = payload if how == "plain" else auth.seal(KEY if how == "member" else WRONG, on,
                                                    "uav1", 1, 1, 0, payload)
    guard = Guard(KEY if keyed else None, GS_KEY_GUARD, 1)
    r = read_answer(guard, "t", on, data, nonce=NONCE, cmd="status")
    assert (r.answer is None) != (r.refused is None)
    assert guard.counts()["total"] == (r.answer is None)
    if r.answer is not None:
        assert on == CMD and r.answer["vehicle"] == "uav1"
        if keyed:
            assert how == "member"
        json.dumps(r.answer)


# --- states, plans, events, at the ground station ------------------------------------------

@FUZZ
@given(state=hostile_json([SAMPLE_STATE]), plan=hostile_json([SAMPLE_PLAN]),
       event=hostile_json([SAMPLE_EVENT]))
def test_any_put_decodes_or_is_refused(state: bytes, plan: bytes, event: bytes) -> None:
    for decode_, data in ((wire.state, state), (wire.plan, plan), (wire.event, event),
                          (wire.visit, event)):
        try:
            msg = decode_(data)
        except wire.WireError as exc:
            assert exc.reason in ("malformed", "oversized")
            continue
        json.dumps(wire.plain(msg))
    # The one-parse decoding that keeps every key (what `ecops-sitl fly` records) takes exactly
    # what the typed decoding takes.
    for cls, limit, data in ((wire.State, wire.MAX_STATE_BYTES, state),
                             (wire.Plan, wire.MAX_PLAN_BYTES, plan),
                             (wire.Event, wire.MAX_EVENT_BYTES, event)):
        try:
            wire.decode(cls, data, limit)
            typed_ok = True
        except wire.WireError:
            typed_ok = False
        try:
            obj = wire.decode_object(cls, data, limit)
        except wire.WireError as exc:
            assert not typed_ok, exc
            continue
        assert typed_ok and isinstance(obj, dict)
