"""The trading protocol in a fault-free fleet and at the level of single agents."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from ecops.fleet import Fleet, op
from ecops.market.config import MarketConfig
from ecops.market.messages import (
    OPERATOR,
    Activate,
    AddTarget,
    EpochNotice,
    InitialResults,
    MarketItems,
    Member,
    Message,
    SellRequest,
    TaskSpec,
)
from ecops.market.node import MarketNode
from ecops.market.vehicle_agent import VehicleAgent
from tests.unit.market_helpers import Invariants, make_fleet, single_owner_everywhere

CFG = MarketConfig(quiet_rounds=4)


def test_fleet_allocates_every_task_once_and_converges() -> None:
    fleet, inst = make_fleet(3, 3, 8, CFG)
    inv = Invariants(strict=True)
    fleet.observe(inv)
    assert fleet.run_until_quiet(120.0)
    assert not inv.violations
    assert single_owner_everywhere(fleet) == []
    assert sorted(t for s in fleet.allocation().values() for t in s) == sorted(
        t.id for t in inst.tasks
    )
    kinds = {ev.kind for _, ev in fleet.events}
    assert {"coordinator_elected", "term_synced", "allocation", "round"} <= kinds
    assert fleet.acks and fleet.acks[0].ok
    # Same seed, same run.
    again, _ = make_fleet(3, 3, 8, CFG)
    again.run_until_quiet(120.0)
    assert again.allocation() == fleet.allocation() and again.stats == fleet.stats


def test_phases_close_at_their_deadline_when_nobody_answers() -> None:
    cfg = MarketConfig(phase_limit_s=0.5)
    roster = ("uav1", "uav2")
    fleet, inst = make_fleet(1, 2, 3, cfg)
    fleet.run_until_quiet(60.0)
    c = fleet.nodes["uav1"]
    assert c.is_coordinator
    # uav2 stays in uav1's view but is struck dumb (its node no longer answers).
    fleet.nodes["uav2"].receive = lambda msg, now: None  # type: ignore[method-assign]
    fleet.operator(fleet.now, op(AddTarget, task=dataclasses.replace(inst.tasks[0], id="pop")))
    starts: list[tuple[str, float, float | None]] = []

    def watch(f: Fleet, kind: str) -> None:
        co = f.nodes["uav1"].coordinator
        if not starts or starts[-1][0] != co.phase:
            starts.append((co.phase, f.now, co.deadline))

    fleet.observe(watch)
    fleet.run_until(fleet.now + 10.0)
    waited = [(p, t, d) for p, t, d in starts if p in ("alloc", "sell", "buy")]
    assert waited, starts
    for (p, t, d), nxt in itertools.pairwise(starts):
        if p in ("alloc", "sell", "buy"):
            assert d == pytest.approx(t + 0.5)
            assert nxt[1] == pytest.approx(d)  # closed exactly at the deadline, not before
    assert roster


def test_stale_epoch_messages_change_nothing() -> None:
    fleet, _ = make_fleet(4, 3, 6, CFG)
    heard: list[tuple[str, Message]] = []
    fleet.tap(lambda to, msg, now: heard.append((to, msg)))
    assert fleet.run_until_quiet(120.0)
    old = fleet.coordinator()
    assert old is not None and old.id == "uav1"
    old_epoch = old.coordinator.epoch
    # The coordinator dies; a new term starts; every message of the old term is now stale.
    fleet.crash(fleet.now, "uav1")
    assert fleet.run_until_quiet(fleet.now + 60.0)
    new = fleet.coordinator()
    assert new is not None and new.id == "uav2" and new.coordinator.epoch > old_epoch
    stale = [m for _, m in heard if m.epoch <= old_epoch and m.sender != OPERATOR]
    assert {type(m).__name__ for m in stale} >= {"SellRequest", "SellBid", "FinalResults"}
    # Replay them as they were, and as forgeries of every older epoch.
    replay = stale + [
        dataclasses.replace(m, epoch=e) for m in stale[-40:] for e in range(old_epoch + 1)
    ]
    for v in fleet.live():
        node = fleet.nodes[v]
        before = node.snapshot()
        for m in replay:
            node.receive(m, fleet.now)
        assert node.snapshot() == before, v
        # At most a notice of the newer term, to the stale sender.
        out = node.messages_to_send()
        assert all(isinstance(o.msg, EpochNotice) and o.to == "uav1" for o in out), v
        assert all(o.msg.epoch == new.coordinator.epoch for o in out), v
        assert node.drain_events() == [], v


def test_repeated_mission_load_at_a_new_coordinator_keeps_the_allocation() -> None:
    fleet, inst = make_fleet(8, 3, 6, CFG)
    assert fleet.run_until_quiet(120.0)
    fleet.crash(fleet.now, "uav1")
    assert fleet.run_until_quiet(fleet.now + 60.0)
    before = fleet.allocation()
    assert sum(len(s) for s in before.values()) == 6
    fleet.load(fleet.now, "test", inst.tasks)  # the operator retries its mission load
    fleet.run_until(fleet.now + 0.5)
    assert fleet.acks[-1].ok and "already loaded" in fleet.acks[-1].detail
    assert fleet.allocation() == before


def test_operator_popup_is_auctioned_at_once_and_activation_spreads() -> None:
    fleet, _inst = make_fleet(5, 3, 5, CFG)
    fleet.run_until_quiet(120.0)
    t0 = fleet.now
    pop = TaskSpec(id="pop1", lat=0.0, lon=0.0, north_m=100.0, east_m=100.0, reward=80.0)
    fleet.operator(t0, op(AddTarget, task=pop))
    fleet.operator(t0, op(Activate))
    fleet.run_until(t0 + CFG.phase_limit_s * 4 + CFG.round_gap_s + 0.2)
    assert len(fleet.owners().get("pop1", [])) == 1
    assert all(fleet.nodes[v].activated for v in fleet.live())
    assert {a.request for a in fleet.acks} >= {2, 3}


def test_a_repeated_activation_is_answered_but_happens_once() -> None:
    """Relays repeat the operator's Activate until it is acknowledged (40 copies reached a
    busy coordinator in one step): each is acknowledged, one `operator` event is made."""
    fleet, _inst = make_fleet(5, 3, 5, CFG)
    fleet.run_until_quiet(120.0)
    t0 = fleet.now
    for _ in range(5):
        fleet.operator(t0, op(Activate))
    fleet.run_until(t0 + 2.0)
    coord = next(v for v in fleet.live() if fleet.nodes[v].is_coordinator)
    said = [ev for who, ev in fleet.events
            if ev.kind == "operator" and ev.data.get("detail") == "activated" and who == coord]
    assert len(said) == 1
    details = [a.detail for a in fleet.acks]
    assert details.count("activated") == 1 and "already activated" in details
    assert all(a.ok for a in fleet.acks)
    assert all(fleet.nodes[v].activated for v in fleet.live())


def test_completed_task_leaves_the_market() -> None:
    fleet, _ = make_fleet(6, 2, 4, CFG)
    fleet.run_until_quiet(60.0)
    owner, tasks = next((v, s) for v, s in fleet.allocation().items() if s)
    t = sorted(tasks)[0]
    fleet.visit(fleet.now, owner, t)
    fleet.run_until(fleet.now + 5.0)
    assert t not in fleet.owners()
    for v in fleet.live():
        assert t in fleet.nodes[v].vehicle.done
        assert t not in fleet.nodes[v].coordinator.rows
    assert any(ev.kind == "task_done" for _, ev in fleet.events)


def test_buyer_retracts_when_the_item_is_done_before_confirmation() -> None:
    from ecops.market.instances import random_instance
    from ecops.market.messages import PROTOCOL_VERSION, Award, Ownership, TradeItem

    inst = random_instance(np.random.default_rng(0), 2, 3)
    agent = VehicleAgent("uav1", inst.roster, inst.valuer("uav1"), CFG)
    agent.learn(inst.tasks)
    hdr = {"version": PROTOCOL_VERSION, "sender": "uav2", "epoch": 1, "round": 1}
    members = (Member(id="uav1", incarnation=0), Member(id="uav2", incarnation=0))
    rows = tuple(
        Ownership(task_id=t.id, owner="uav2", epoch=1, seq=i + 1) for i, t in enumerate(inst.tasks)
    )
    agent.receive(
        SellRequest(
            **hdr,
            phase="sell",
            members=members,
            table_seq=3,
            table=rows,
            done=(),
            activated=False,
            deadline_s=1.0,
        ),
        0.0,
    )
    item = TradeItem(item_id=0, seller="uav2", task_ids=("t1",), reserve=-1000.0)
    agent.receive(
        MarketItems(
            **hdr, phase="buy", members=members, items=(item,), tasks=inst.tasks, deadline_s=2.0
        ),
        0.1,
    )
    bids = agent.messages_to_send()
    assert [type(o.msg).__name__ for o in bids] == ["SellBid", "BuyBid"]
    assert bids[1].msg.item_id == 0  # type: ignore[union-attr]
    agent.task_completed("t1", 0.2)  # e.g. the seller flew over it meanwhile
    agent.messages_to_send()
    agent.receive(
        InitialResults(
            **hdr,
            phase="confirm",
            members=members,
            awards=(Award(item_id=0, buyer="uav1", price=5.0),),
            deadline_s=3.0,
        ),
        0.3,
    )
    (conf,) = agent.messages_to_send()
    assert type(conf.msg).__name__ == "Confirm" and conf.msg.accept is False  # type: ignore[union-attr]


def test_node_refuses_to_settle_never_on_input() -> None:
    inst_node = MarketNode("uav1", ("uav1",), make_fleet(0, 1, 1)[1].valuer("uav1"))
    inst_node.presence_changed(frozenset({"uav1"}), 0.0)
    inst_node.handle_timer(10.0)
    assert inst_node.is_coordinator and inst_node.epoch >= 1


def test_bundles_reach_the_market_and_trade() -> None:
    sizes: list[int] = []
    traded: list[int] = []
    for seed in range(3000, 3004):
        fleet, _ = make_fleet(seed, 3, 8, MarketConfig())
        fleet.tap(
            lambda to, m, now: (
                sizes.extend(len(i.task_ids) for i in m.items)
                if isinstance(m, MarketItems)
                else None
            )
        )
        assert fleet.run_until_quiet(300.0)
        traded += [
            len(it["tasks"])  # type: ignore[index]
            for _, e in fleet.events
            if e.kind == "trade"
            for it in e.data["items"]  # type: ignore[attr-defined]
        ]
    assert max(sizes) >= 3  # whole holdings and nearest-task bundles are offered
    assert max(traded) >= 2  # and a bundle changed hands as one item


def test_phases_close_early_once_everyone_answered() -> None:
    fleet, _ = make_fleet(11, 4, 8, CFG)
    spans: list[tuple[str, float]] = []
    state: dict[str, tuple[str, int, float]] = {}

    def watch(f: Fleet, kind: str) -> None:
        c = f.coordinator()
        if c is None:
            return
        phase, rnd = c.coordinator.phase, c.coordinator.round
        prev = state.get("p")
        if prev is None or prev[:2] != (phase, rnd):
            if prev is not None and prev[0] in ("alloc", "sell", "buy", "confirm"):
                spans.append((prev[0], f.now - prev[2]))
            state["p"] = (phase, rnd, f.now)

    fleet.observe(watch)
    assert fleet.run_until_quiet(120.0)
    assert {p for p, _ in spans} >= {"alloc", "sell", "buy"}
    # One-way delays are at most 20 ms: every phase closed long before its 1 s limit.
    assert max(d for _, d in spans) < 0.1 * CFG.phase_limit_s, [s for s in spans if s[1] > 0.05]


def test_a_vehicle_that_missed_a_table_claims_nothing_until_it_has_the_newest() -> None:
    from ecops.market.instances import random_instance
    from ecops.market.messages import PROTOCOL_VERSION, FinalResults, Ownership

    inst = random_instance(np.random.default_rng(1), 2, 2)
    agent = VehicleAgent("uav1", inst.roster, inst.valuer("uav1"), CFG)
    hdr = {"version": PROTOCOL_VERSION, "sender": "uav2", "epoch": 1}
    members = (Member(id="uav1", incarnation=0), Member(id="uav2", incarnation=0))
    mine = (Ownership(task_id="t1", owner="uav1", epoch=1, seq=5),)
    agent.receive(
        SellRequest(
            **hdr,
            round=3,
            phase="sell",
            members=members,
            current_seq=5,
            table_seq=5,
            table=mine,
            done=(),
            activated=False,
            deadline_s=1.0,
        ),
        0.0,
    )
    assert agent.owned(0.1) == {"t1"}
    # Tables 6 and 7 were lost (t1 went elsewhere); a broadcast without a table says so.
    agent.receive(
        MarketItems(
            **hdr,
            round=4,
            phase="buy",
            members=members,
            current_seq=7,
            items=(),
            tasks=(),
            deadline_s=2.0,
        ),
        0.2,
    )
    assert agent.owned(0.3) == frozenset()
    theirs = (Ownership(task_id="t1", owner="uav2", epoch=1, seq=7),)
    agent.receive(
        FinalResults(
            **hdr,
            round=4,
            phase="transfer",
            members=members,
            current_seq=7,
            table_seq=7,
            table=theirs,
            done=(),
            activated=False,
            transferred=(),
        ),
        0.4,
    )
    assert agent.owned(0.5) == frozenset() and agent.claims() == frozenset()


def test_task_done_is_repeated_until_a_table_lists_it() -> None:
    from ecops.market.instances import random_instance
    from ecops.market.messages import PROTOCOL_VERSION, Heartbeat, Ownership, TaskDone

    inst = random_instance(np.random.default_rng(2), 2, 2)
    agent = VehicleAgent("uav1", inst.roster, inst.valuer("uav1"), CFG)
    hdr = {"version": PROTOCOL_VERSION, "sender": "uav2", "epoch": 1, "round": 2, "phase": "idle"}
    members = (Member(id="uav1", incarnation=0), Member(id="uav2", incarnation=0))
    rows = (Ownership(task_id="t1", owner="uav1", epoch=1, seq=3),)

    def beat(seq: int, done: tuple[str, ...]) -> Heartbeat:
        return Heartbeat(
            **hdr,
            members=members,
            current_seq=seq,
            table_seq=seq,
            table=() if done else rows,
            done=done,
            activated=True,
        )

    agent.receive(beat(3, ()), 0.0)
    agent.messages_to_send()
    agent.task_completed("t1", 1.0)
    sent = [o.msg for o in agent.messages_to_send()]
    assert [type(m) for m in sent] == [TaskDone]
    agent.receive(beat(3, ()), 2.0)  # the coordinator has not heard: say it again
    assert [type(o.msg) for o in agent.messages_to_send()] == [TaskDone]
    agent.receive(beat(4, ("t1",)), 3.0)
    assert agent.messages_to_send() == []
    agent.receive(beat(4, ("t1",)), 4.0)
    assert agent.messages_to_send() == []


@pytest.mark.parametrize("bad", [
    {"round_gap_s": float("nan")}, {"min_gain": float("nan")}, {"round_gap_s": -1.0},
    {"min_gain": -1e-3}, {"phase_limit_s": float("inf")}, {"heartbeat_s": 0.0},
    {"alloc_awards_per_round": -1}, {"max_bundle": 0},
])
def test_market_config_refuses_knobs_that_would_disable_a_rule(bad: dict[str, float]) -> None:
    """A NaN deadline or gain threshold compares false everywhere: refused when made."""
    with pytest.raises(ValueError, match="|".join(bad)):
        MarketConfig(**bad)  # type: ignore[arg-type]
    assert MarketConfig().scaled(10.0).phase_limit_s == pytest.approx(0.1)
