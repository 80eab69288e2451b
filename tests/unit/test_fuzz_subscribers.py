"""The fuzz corpus at the daemon's market subscriber (issue 8, hostile input): every payload is
refused at the right layer and counted by reason, and refused payloads change no state.

Three ways in, as a stranger and as a team member: the corpus as sent (unsigned), signed with
a wrong key, and signed with the team key (a member's bug): the first two never get past the
signature check (`companion.security.Guard`), the third reaches the codec in
`MarketCoordination.step`, which refuses and counts what does not decode, and the node's state
(`MarketNode.snapshot`) is the same after as before.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from companion.coordination import MarketCoordination, market_config
from companion.security import Guard
from ecops.market import auth
from ecops.market.auth import TeamKey
from ecops.market.codec import CodecError, decode
from ecops.market.valuation import TourValuer
from ecops.scenario import parse_scenario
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
