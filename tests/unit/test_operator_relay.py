"""Operator commands relayed by a vehicle inside its own market frames (issue 13, security).

A daemon that takes an operator command (`mission_load`, `activate`, `target_add`) hands it to
its own node and relays it to the coordinator, wherever it is. The vehicle's frame is signed
and replay-checked, but its time is the vehicle's: before, the operator's 60 s freshness was
lost on the way, and any recorded relay of a `LoadMission` replaced the coordinator's task list
whenever it was played to a daemon that did not remember it. Now the relay carries the
operator's own signed frame (`proof`), checked again by the receiver: signature, an operator
channel, the operator's age bound, and that it is the command relayed.

Real `Guard`s (clock injected), real market nodes (`MarketCoordination`) and the codec.
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import pytest

from companion.coordination import MarketCoordination, market_config, operator_check
from companion.security import Guard
from ecops.fleet import op
from ecops.market.auth import TeamKey
from ecops.market.codec import decode, encode
from ecops.market.messages import Activate, AddTarget, LoadMission, Message, TaskSpec
from ecops.market.valuation import TourValuer
from ecops.mission import Mission
from ecops.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
KEY = TeamKey(b"team-key-for-the-relay-test-0123456789")
WRONG = TeamKey(b"not-the-team-key-at-all-0123456789ab")
T0_MS = 1_750_000_000_000
TEAM = "t"
OPERATOR_CHANNELS = frozenset({f"ecops/{TEAM}/cmd/uav1", f"ecops/{TEAM}/cmd/uav2",
                               f"ecops/{TEAM}/cmd/*", f"ecops/{TEAM}/mission"})
MARKET_UAV2 = f"ecops/{TEAM}/market/uav2"
EVIL = TaskSpec(id="evil", lat=37.74, lon=-92.14, north_m=100.0, east_m=100.0, reward=1e6)
HIJACK = "name = \"hijack\"\n"  # (the proof's scenario: only its name is compared)


class World:
    def __init__(self) -> None:
        self.clock = [T0_MS]
        src = ROOT / "scenarios" / "paper-fig11.toml"
        self.mission: Mission = parse_scenario(src.read_text(), str(src))

    def guard(self, sender: str, incarnation: int, skew_ms: int = 0,
              key: TeamKey = KEY) -> Guard:
        return Guard(key, sender, incarnation, clock_ms=lambda: self.clock[0] + skew_ms)

    def node(self, me: str, rx: Guard) -> MarketCoordination:
        return MarketCoordination(
            self.mission, me, TourValuer.for_vehicle(self.mission, me), market_config(10.0, 1.0),
            operator_check=operator_check(lambda p: rx.check_operator(p, OPERATOR_CHANNELS)))


def command(gs: Guard, body: dict[str, object], channel: str = f"ecops/{TEAM}/cmd/*") -> bytes:
    return gs.seal(channel, json.dumps(body).encode())


def coordinator(w: World, rx: Guard) -> tuple[MarketCoordination, float]:
    """uav1, the active coordinator of the fig. 11 mission (loaded from its own config)."""
    mc = w.node("uav1", rx)
    mc.load_mission()
    now = 0.0
    for _ in range(100):
        mc.step([], frozenset({"uav1"}), [], now)
        now += 0.1
    assert mc.node.is_coordinator and set(mc.node.coordinator.specs) == {"t1", "t2", "t3"}
    return mc, now


def relayed(tx: Guard, msg: Message, rx: Guard) -> tuple[str, bytes]:
    """`msg` as uav2 puts it on its market key, as uav1's subscriber hands it on."""
    heard = rx.verify("market", tx.seal(MARKET_UAV2, encode(msg)),
                      channels=frozenset({MARKET_UAV2}), sender="uav2")
    assert heard is not None
    return "uav2", heard


def test_a_relayed_load_mission_needs_the_operators_own_fresh_frame() -> None:
    w = World()
    rx = w.guard("uav1", 1)
    mc, now = coordinator(w, rx)
    tx = w.guard("uav2", 5)
    hijack = op(LoadMission, name="hijack", tasks=(EVIL,), request=1)
    gs = w.guard("gs-1", 1)
    cases = [
        ("unsigned", b""),  # relayed with nothing to show for it (all relays, before)
        ("stale", command(w.guard("gs-2", 1, skew_ms=-120_000),
                          {"cmd": "mission_load", "scenario": HIJACK})),
        ("bad_signature", command(w.guard("gs-3", 1, key=WRONG),
                                  {"cmd": "mission_load", "scenario": HIJACK})),
        ("wrong_channel", command(gs, {"cmd": "mission_load", "scenario": HIJACK},
                                  channel=f"ecops/{TEAM}/sensor/t1")),
        ("wrong_proof", command(gs, {"cmd": "mission_load", "scenario": 'name = "other"'})),
        ("wrong_proof", command(gs, {"cmd": "activate"})),
    ]
    for want, proof in cases:
        _, view = mc.step([relayed(tx, replace(hijack, proof=proof), rx)], None, [], now)
        now += 0.1
        assert set(mc.node.coordinator.specs) == {"t1", "t2", "t3"}, want
        assert view.rejected.get(want), (want, view.rejected)
    # Control: the operator's fresh command, relayed, is taken.
    proof = command(gs, {"cmd": "mission_load", "scenario": HIJACK})
    mc.step([relayed(tx, replace(hijack, proof=proof), rx)], None, [], now)
    assert set(mc.node.coordinator.specs) == {"evil"}


def test_relayed_activate_and_target_add_are_bound_to_their_command() -> None:
    w = World()
    rx = w.guard("uav1", 1)
    mc, now = coordinator(w, rx)
    tx, gs = w.guard("uav2", 5), w.guard("gs-1", 1)
    wrong = command(gs, {"cmd": "target_add", "id": "t9", "lat": 37.74, "lon": -92.14})
    add = op(AddTarget, task=EVIL, request=2)
    _, view = mc.step([relayed(tx, replace(add, proof=wrong), rx)], None, [], now)
    assert "evil" not in mc.node.coordinator.specs and view.rejected == {"wrong_proof": 1}
    _, view = mc.step([relayed(tx, op(Activate, request=3), rx)], None, [], now + 0.1)
    assert not mc.node.coordinator.activated and view.rejected["unsigned"] == 1
    good = command(gs, {"cmd": "target_add", "id": "evil", "lat": 37.74, "lon": -92.14})
    mc.step([relayed(tx, replace(add, proof=good), rx)], None, [], now + 0.2)
    assert "evil" in mc.node.coordinator.specs
    proof = command(gs, {"cmd": "activate"})
    mc.step([relayed(tx, op(Activate, request=4, proof=proof), rx)], None, [], now + 0.3)
    assert mc.node.coordinator.activated


def test_with_a_team_key_only_what_the_team_would_take_is_relayed(
        caplog: pytest.LogCaptureFixture) -> None:
    w = World()
    rx = w.guard("uav2", 1)
    mc = w.node("uav2", rx)  # uav1 (its coordinator) is present but not heard yet
    mc.load_mission()  # from its own config: nothing signed to show, so not relayed
    gs = w.guard("gs-1", 1)
    mc.activate(command(gs, {"cmd": "activate"}))
    now = 0.0

    def sent() -> list[str]:
        nonlocal now
        out, _ = mc.step([], frozenset({"uav1", "uav2"}), [], now)
        now += 1.1  # a heartbeat and more: every pending command is due again
        return [type(m).__name__ for m in map(decode, out)
                if isinstance(m, LoadMission | Activate | AddTarget)]

    assert sent() == ["Activate"]
    assert sent() == ["Activate"]
    w.clock[0] += 61_000  # the operator's command is older than 60 s now
    with caplog.at_level(logging.WARNING, "companion.coordination"):
        assert sent() == [] and sent() == []
    said = [r.getMessage() for r in caplog.records if "no longer relayed" in r.getMessage()]
    assert len(said) == 1 and "Activate" in said[0]


def test_an_unauthenticated_team_relays_and_takes_commands_as_before() -> None:
    w = World()
    mc = MarketCoordination(w.mission, "uav1", TourValuer.for_vehicle(w.mission, "uav1"),
                            market_config(10.0, 1.0))
    mc.load_mission()
    now = 0.0
    for _ in range(100):
        mc.step([], frozenset({"uav1"}), [], now)
        now += 0.1
    hijack = op(LoadMission, name="hijack", tasks=(EVIL,), request=1)
    mc.step([("uav2", encode(hijack))], None, [], now)
    assert set(mc.node.coordinator.specs) == {"evil"}


def test_a_recorded_relay_of_load_mission_is_refused_after_a_restart(tmp_path: Path) -> None:
    from companion.security import parse_replay, replay_json
    from companion.state import StateDir

    w = World()
    rx = w.guard("uav1", 1)
    tx, gs = w.guard("uav2", 5), w.guard("gs-1", 1)
    # The operator really loaded "hijack"; uav2 relayed it; a stranger recorded the frame.
    proof = command(gs, {"cmd": "mission_load", "scenario": HIJACK})
    msg = replace(op(LoadMission, name="hijack", tasks=(EVIL,), request=1), proof=proof)
    recorded = tx.seal(MARKET_UAV2, encode(msg))
    assert rx.verify("market", recorded, channels=frozenset({MARKET_UAV2}), sender="uav2")
    StateDir(tmp_path).save_replay(replay_json(rx.replay_records()))
    w.clock[0] += 5_000  # uav1's daemon restarts, back on the same mission

    rx2 = w.guard("uav1", 2)
    records = StateDir(tmp_path).load_replay(parse_replay)
    assert records is not None
    rx2.restore_replay(records)
    assert rx2.check("market", recorded, channels=frozenset({MARKET_UAV2}),
                     sender="uav2") == (None, "replay")
    # Had it lost its state directory too: the vehicle's frame is young enough for the market
    # bound, but the operator's command inside is not, and a fresh node does not take it.
    w.clock[0] += 60_000
    forgetful = w.guard("uav1", 3)
    heard = forgetful.verify("market", recorded, channels=frozenset({MARKET_UAV2}),
                             sender="uav2")
    assert heard is not None
    mc2, now = coordinator(w, forgetful)
    _, view = mc2.step([("uav2", heard)], None, [], now)
    assert set(mc2.node.coordinator.specs) == {"t1", "t2", "t3"}
    assert view.rejected == {"stale": 1}
