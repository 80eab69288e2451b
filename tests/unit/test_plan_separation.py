"""The planners keep clear of their peers' committed plans (issue 21, "In the plan";
docs/separation.md section 2): the objective's separation term, the planner's `set_peers`,
the book of peers' plans, and the ways plans reach it: the daemon's `plan/<vehicle>` through
the typed wire layer, and the fleet harness's plan sharing."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.planner.missions import make_mission, target
from companion import wire
from companion.network import Network
from companion.separation import peer_plan
from ecops.fleet import Fleet, op
from ecops.market.config import MarketConfig
from ecops.market.messages import Activate
from ecops.market.planner_valuer import PlannerValuer
from ecops.market.tasks import spec_of
from ecops.mission import Mission
from ecops.planner import Plan, VehiclePlanner, VehicleState
from ecops.separation.penalty import plan_separation
from ecops.separation.plans import ENDED, MALFORMED, STALE, TAKEN, PeerPlan, PeerPlanBook
from ecops.separation.tracks import TimedPath

from .daemon_helpers import daemon

ALT_M = 100.0


def _head_on() -> Mission:
    """Two vehicles at one height, 3 km apart on the east axis, each with the task where the
    other starts: their best paths meet head-on at the origin at the same time (t = 83 s)."""
    return make_mission(targets=(target("e", (0.0, 1500.0)), target("w", (0.0, -1500.0))),
                        n_vehicles=2)


def _valuer(mission: Mission, vehicle: str, start: VehicleState, task: str,
            seed: int) -> PlannerValuer:
    p = VehiclePlanner(mission, vehicle, np.random.default_rng(seed), start=start)
    p.set_tasks([task])
    return PlannerValuer(p)


def _uav1(mission: Mission, seed: int = 1) -> PlannerValuer:
    return _valuer(mission, "uav1", VehicleState(0.0, -1500.0, math.pi / 2), "e", seed)


def _peer_path(mission: Mission, alt_m: float = ALT_M, commit_s: float = 120.0) -> TimedPath:
    """uav2's plan (westward, to `w`), committed for `commit_s`, flown at `alt_m`."""
    b = _valuer(mission, "uav2", VehicleState(0.0, 1500.0, 3 * math.pi / 2), "w", 2)
    b.step(20)
    return b.published_plan(commit_s, alt_m=alt_m).committed()


def _margin(plan: Plan, peer: TimedPath, mission: Mission, alt_m: float = ALT_M) -> float:
    t, ne = plan.sample_every(2.0)  # finer than the planner's samples
    return float(plan_separation(t, ne[None], alt_m, [peer], mission.safety).min_margin[0])


def test_head_on_at_one_height_the_plan_keeps_clear_of_the_peers_committed_plan() -> None:
    m = _head_on()
    assert m.layer_height_m("uav1") == m.layer_height_m("uav2")
    peer = _peer_path(m, alt_m=m.layer_height_m("uav2"))
    alone = _uav1(m)
    without = alone.step(40)
    assert without.feasible and without.task_order == ("e",)
    assert _margin(without, peer, m, m.layer_height_m("uav1")) < 0.0  # they would collide

    a = _uav1(m)
    a.set_peers([peer])  # at its layer: the same height as the peer's
    for _ in range(8):
        plan = a.step(5)
        assert plan.feasible  # a conflict-free plan is found at once and kept
        assert _margin(plan, peer, m, m.layer_height_m("uav1")) >= 0.0
    assert plan.task_order == ("e",)
    assert plan.J > without.J - 5.0  # a small detour, not a skipped task


@settings(max_examples=6, deadline=None)
@given(gap_m=st.floats(30.0, 400.0), above=st.booleans(), seed=st.integers(0, 50))
def test_peers_a_vertical_minimum_apart_change_nothing(gap_m: float, above: bool,
                                                       seed: int) -> None:
    m = _head_on()
    own = m.layer_height_m("uav1")
    peer = _peer_path(m, alt_m=own + (gap_m if above else -gap_m))
    a, b = _uav1(m, seed), _uav1(m, seed)
    b.set_peers([peer])
    assert b.planner.peers is None  # left out: it can never conflict
    for _ in range(3):
        pa, pb = a.step(5), b.step(5)
        assert np.array_equal(pa.path_ne, pb.path_ne) and pa.J == pb.J
        assert a.value_of(frozenset()) == b.value_of(frozenset())


def test_a_peer_within_the_vertical_minimum_is_avoided_like_one_at_the_same_height() -> None:
    m = _head_on()
    own = m.layer_height_m("uav1")
    peer = _peer_path(m, alt_m=own + 20.0)  # 20 m above: within the 30 m minimum
    a = _uav1(m)
    a.set_peers([peer])
    assert a.planner.peers is not None
    plan = a.step(20)
    assert plan.feasible and _margin(plan, peer, m, own) >= 0.0


def test_no_peers_is_exactly_no_term_and_the_value_cache_follows_the_peers() -> None:
    m = _head_on()
    a, b = _uav1(m, 3), _uav1(m, 3)
    b.set_peers([])
    r0 = b.revision
    pa, pb = a.step(10), b.step(10)
    assert np.array_equal(pa.path_ne, pb.path_ne) and b.revision == r0
    peer = _peer_path(m, alt_m=m.layer_height_m("uav1"))
    b.set_peers([peer])
    assert b.revision > r0  # a new world: the back-off and the value cache start over
    r1 = b.revision
    b.set_peers([peer])  # the same objects again: nothing changed
    assert b.revision == r1


# --- the book ---------------------------------------------------------------------------


def _plan(vehicle: str = "uav2", sent_s: float = 10.0, n: int = 5, dt_s: float = 10.0,
          committed_s: float = math.inf) -> PeerPlan:
    t = sent_s + dt_s * np.arange(n)
    ne = np.stack([np.zeros(n), 18.0 * dt_s * np.arange(n)], axis=1)
    return PeerPlan(vehicle, sent_s, t, ne, ALT_M, committed_s)


def test_book_takes_the_newest_and_refuses_stale_and_malformed_ones() -> None:
    book = PeerPlanBook("uav1")
    assert book.offer(_plan(sent_s=10.0), 12.0) == TAKEN
    (path,) = book.paths(12.0)
    assert book.paths(12.0) == (path,)  # the same objects until something changes
    assert book.offer(_plan(sent_s=10.0), 13.0) == STALE  # the same again
    assert book.offer(_plan(sent_s=5.0), 13.0) == STALE  # out of order
    assert book.offer(_plan(sent_s=20.0), 20.0 + 200.0) == STALE  # too old
    assert book.offer(_plan(vehicle="uav1", sent_s=20.0), 20.0) == MALFORMED  # our own name
    assert book.offer(_plan(sent_s=100.0), 20.0) == MALFORMED  # from the future
    bad = PeerPlan("uav2", 20.0, np.array([20.0, 20.0, 30.0]), np.zeros((3, 2)), ALT_M)
    assert book.offer(bad, 21.0) == MALFORMED  # times not increasing
    assert book.refused == {STALE: 3, MALFORMED: 3} and book.taken == 1
    # newer, committed to nothing ahead any more (circling home): the kept one is dropped
    assert book.offer(_plan(sent_s=20.0, committed_s=25.0), 30.0) == ENDED
    assert book.paths(30.0) == () and book.ended == 1
    assert book.offer(_plan(sent_s=15.0), 30.0) == STALE  # older than the one that ended it
    cut = _plan(sent_s=21.0, committed_s=35.0)
    assert book.offer(cut, 21.0) == TAKEN
    (path,) = book.paths(21.0)
    assert path.end_s == 35.0 and path.times_s[-1] == 35.0  # cut at the committed end
    assert np.allclose(path.ne_m[-1], (0.0, 18.0 * 14.0))
    assert book.paths(36.0) == ()  # flown: dropped


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["uav1", "uav2", "uav3"]), st.floats(0.0, 300.0),
                          st.floats(0.0, 300.0), st.floats(1.0, 400.0)), max_size=20))
def test_book_keeps_at_most_the_newest_fresh_plan_of_each_peer(
        offers: list[tuple[str, float, float, float]]) -> None:
    book = PeerPlanBook("uav1")
    newest: dict[str, float] = {}  # the newest taken or ended per peer
    kept: set[str] = set()
    for vehicle, sent, now, commit in offers:
        reason = book.offer(_plan(vehicle, sent, committed_s=sent + commit), now)
        if reason == TAKEN:
            assert vehicle != "uav1" and sent > newest.get(vehicle, -math.inf)
            assert now - 180.0 <= sent <= now + 10.0 and sent + commit >= now
            newest[vehicle] = sent
            kept.add(vehicle)
        elif reason == ENDED:
            assert sent > newest.get(vehicle, -math.inf)
            newest[vehicle] = sent
            kept.discard(vehicle)
    assert book.taken + book.ended + sum(book.refused.values()) == len(offers)
    for vehicle in ("uav2", "uav3"):
        plan = book.plan_of(vehicle)
        assert (plan is None) == (vehicle not in kept)
        if plan is not None:
            assert plan.sent_s == newest[vehicle]


# --- the daemon: plan/<vehicle> through the typed wire layer ----------------------------


def test_wire_plans_are_decoded_to_committed_plans_or_refused() -> None:
    m = _head_on()
    frame = m.frame
    geo = frame.to_geo(np.array([[0.0, 0.0], [0.0, 180.0], [0.0, 360.0]]))
    good = {"vehicle": "uav2", "t": 40.0, "phase": "online", "waypoints": geo.tolist(),
            "times_s": [40.0, 50.0, 60.0], "committed_s": 55.0, "alt_m": 130.0}
    plan = peer_plan(wire.plan(wire.encode(good)), frame, 100.0)
    assert plan is not None and plan.alt_m == 130.0 and plan.committed_until_s == 55.0
    assert np.allclose(plan.ne_m, [[0.0, 0.0], [0.0, 180.0], [0.0, 360.0]], atol=1e-6)
    no_alt = peer_plan(wire.plan(wire.encode({**good, "alt_m": None})), frame, 100.0)
    assert no_alt is not None and no_alt.alt_m == 100.0  # its layer
    assert peer_plan(wire.plan(wire.encode({**good, "phase": "offline"})), frame, 100.0) is None
    for bad in ({"times_s": [40.0, None, 60.0]}, {"times_s": [40.0, 50.0]},
                {"times_s": [40.0, 60.0, 50.0]}, {"t": None}, {"alt_m": 1e9},
                {"waypoints": [[1.0, 1.0]] * 3}):
        with pytest.raises(ValueError):
            peer_plan(wire.plan(wire.encode({**good, **bad})), frame, 100.0)
    with pytest.raises(wire.WireError):  # the wire layer's own bounds
        wire.plan(wire.encode({**good, "waypoints": [[91.0, 0.0]] * 3}))


class _Payload:
    """zenoh's ZBytes as far as a subscriber reads it."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = _Payload(payload)


def test_network_decodes_peers_plans_and_counts_what_it_refuses() -> None:
    from companion.config import ZenohConfig

    got: list[wire.Plan] = []

    async def run() -> Network:
        loop = asyncio.get_running_loop()
        net = Network(ZenohConfig(), "t", "uav1", loop)
        net.on_peer_plan = got.append
        good = wire.encode({"vehicle": "uav2", "t": 1.0, "phase": "online"})
        net._on_peer_plan(_Sample("ecops/t/plan/uav2", good))
        net._on_peer_plan(_Sample("ecops/t/plan/uav3", good))  # another's name on the key
        net._on_peer_plan(_Sample("ecops/t/plan/uav2", b"{not json"))
        net._on_peer_plan(_Sample("ecops/t/plan/uav2", b" " * (wire.MAX_PLAN_BYTES + 1)))
        net._on_peer_plan(_Sample("ecops/t/plan/uav1", good))  # our own: not a peer's
        await asyncio.sleep(0)
        return net

    net = asyncio.run(run())
    assert [p.vehicle for p in got] == ["uav2"]
    counts = {k: n for k, n in net.guard.items() if k[0] == "plan"}
    assert counts == {("plan", "malformed"): 2, ("plan", "oversized"): 1}


def test_daemon_takes_peers_plans_hands_them_to_the_planner_and_counts_refusals(
        tmp_path: Path) -> None:
    d, clock, _stall, net = daemon(tmp_path)
    assert d.mission is not None and d.planning is not None and d.plans is not None
    sent: list[dict[str, Any]] = []
    net.publish_plan = sent.append  # type: ignore[attr-defined]
    m = d.mission
    peer = next(v.id for v in m.vehicles if v.id != "uav1")
    own = m.layer_height_m("uav1")
    geo = m.frame.to_geo(np.array([[0.0, -500.0], [0.0, 0.0], [0.0, 500.0]]))
    msg = {"vehicle": peer, "t": 5.0, "phase": "online", "waypoints": geo.tolist(),
           "times_s": [5.0, 33.0, 61.0], "committed_s": 50.0, "alt_m": own}
    d._on_peer_plan(wire.plan(wire.encode(msg)))  # not active yet: no commitments
    assert d.plans.taken == 0
    clock.t = 100.0
    d.active, d.activated_at_s = True, 94.0  # mission time 6 s
    d._on_peer_plan(wire.plan(wire.encode(msg)))
    d._on_peer_plan(wire.plan(wire.encode(msg)))  # the same again
    d._on_peer_plan(wire.plan(wire.encode({**msg, "t": 6.0, "times_s": [5.0, 5.0, 9.0]})))
    d._on_peer_plan(wire.plan(wire.encode({**msg, "vehicle": "stranger"})))  # not the team's
    assert d.plans.taken == 1
    rejected = d.rejected()
    assert rejected["by_channel"].get("plan") == 2
    assert rejected["by_reason"].get("stale") == 1 and rejected["by_reason"].get("malformed") == 1
    peers, alt = d._peer_paths()
    assert peers is not None and len(peers) == 1 and alt == own
    asyncio.run(d.planning.tick(1.0, peers=peers, own_alt_m=alt))
    obstacles = d.planning.valuer.planner.peers
    assert obstacles is not None and obstacles.paths == peers and obstacles.own_alt_m == own
    d.worker.close()  # type: ignore[union-attr]


def test_the_daemons_published_plan_is_what_its_peers_read(tmp_path: Path) -> None:
    d, clock, _stall, net = daemon(tmp_path)
    assert d.mission is not None and d.planning is not None and d.generator is not None
    sent: list[dict[str, Any]] = []
    net.publish_plan = sent.append  # type: ignore[attr-defined]
    net.is_open = True
    clock.t = 10.0
    d.active, d.activated_at_s = True, 10.0
    result = asyncio.run(d.planning.tick(1.0))
    assert result is not None
    out = d.generator.tick(clock.t, d.mission.vehicle("uav1").start_ne,
                           result.trajectory.shifted(10.0))
    assert out.display is not None
    d._publish_plan(out.display, "online", result)
    msg = wire.plan(wire.encode(sent[-1]))
    assert msg.committed_s is not None and msg.alt_m == d.mission.layer_height_m("uav1")
    plan = peer_plan(msg, d.mission.frame, 0.0)
    assert plan is not None and plan.problem() is None
    assert plan.times_s[0] <= 0.0 < plan.committed_until_s <= plan.times_s[-1]
    book = PeerPlanBook("uav2")
    assert book.offer(plan, 0.5) == TAKEN
    d.worker.close()  # type: ignore[union-attr]


# --- the fleet harness --------------------------------------------------------------------


def _fleet(seed: int) -> tuple[Fleet, dict[str, PlannerValuer]]:
    m = _head_on()
    starts = {"uav1": VehicleState(0.0, -1500.0, math.pi / 2),
              "uav2": VehicleState(0.0, 1500.0, 3 * math.pi / 2)}
    valuers = {v: PlannerValuer(VehiclePlanner(m, v, np.random.default_rng(seed + i),
                                               start=starts[v]))
               for i, v in enumerate(("uav1", "uav2"))}
    fleet = Fleet(("uav1", "uav2"), lambda v: valuers[v], np.random.default_rng(seed),
                  MarketConfig(min_gain=0.5, round_gap_s=10.0))
    fleet.enable_planning(5.0, 3)
    fleet.load(0.0, m.name, [spec_of(t) for t in m.known_targets(0.0)])
    assert fleet.run_until_quiet(60.0)
    fleet.operator(fleet.now, op(Activate))
    fleet.enable_kinematics({v: 18.0 for v in valuers}, m.visit_radius_m, dt_s=2.0)
    fleet.enable_plan_sharing(10.0, 30.0)
    return fleet, valuers


def test_fleet_shares_committed_plans_and_refuses_stale_and_malformed_ones() -> None:
    fleet, valuers = _fleet(5)
    fleet.run_until(fleet.now + 25.0)
    for v in ("uav1", "uav2"):
        book = fleet.plan_books[v]
        assert book.taken >= 2 and not book.refused
        assert valuers[v].planner.peers is not None  # one height: the peer counts
    kept = fleet.plan_books["uav1"].plan_of("uav2")
    assert kept is not None
    t = fleet.now
    fleet.send_plan(t, "uav1", _plan("uav2", sent_s=kept.sent_s - 5.0))  # older
    fleet.send_plan(t, "uav1", PeerPlan("uav2", kept.sent_s + 1.0, np.array([1.0, 0.0]),
                                        np.zeros((2, 2)), ALT_M))  # times going back
    fleet.send_plan(t, "uav1", _plan("uav1", sent_s=kept.sent_s + 1.0))  # its own name
    fleet.run_until(t + 1.0)
    assert fleet.plan_books["uav1"].refused == {STALE: 1, MALFORMED: 2}


def test_fleet_with_plan_sharing_is_deterministic() -> None:
    runs = []
    for _ in range(2):
        fleet, valuers = _fleet(9)
        fleet.run_until(fleet.now + 30.0)
        runs.append({v: (val.planner.root, val.plan().J) for v, val in valuers.items()})
    assert runs[0] == runs[1]


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 10_000), n_peers=st.integers(1, 3), climb=st.booleans())
def test_the_objectives_shortcut_finds_exactly_the_conflicts_of_the_full_check(
        seed: int, n_peers: int, climb: bool) -> None:
    """Candidates and samples the objective leaves out of the exact check (too far from the
    peer to be in conflict) change nothing: its seconds in conflict are `plan_separation`'s."""
    from ecops.objective import Objective, PeerObstacles, TaskTable

    rng = np.random.default_rng(seed)
    m = _head_on()
    spec = m.vehicle("uav1")
    obj = Objective(m, spec, 15.0)
    n_p, n_q = 12, 40
    times = 5.0 + np.arange(n_q) * 15.0 / spec.cruise_speed_mps
    start = rng.uniform(-600.0, 600.0, (n_p, 1, 2))
    heading = rng.uniform(0.0, 2 * math.pi, (n_p, 1))
    turn = np.cumsum(rng.normal(0.0, 0.15, (n_p, n_q)), axis=1) + heading
    step = 15.0 * np.stack([np.cos(turn), np.sin(turn)], axis=-1)
    pos = start + np.cumsum(step, axis=1)
    valid = np.arange(n_q)[None, :] < rng.integers(2, n_q + 1, (n_p, 1))
    peers = []
    for k in range(n_peers):
        t = np.sort(rng.uniform(0.0, 60.0, 6)) + np.arange(6) * 1e-3
        ne = rng.uniform(-700.0, 700.0, (2, 2))
        path = ne[0] + (ne[1] - ne[0]) * np.linspace(0.0, 1.0, 6)[:, None]
        alt = ALT_M + (np.linspace(-40.0, 40.0, 6) if climb else np.zeros(6))
        peers.append(TimedPath.straight(t, path, alt, label=f"p{k}"))
    obstacles = PeerObstacles(tuple(peers), ALT_M, m.safety, 0.3)
    obj.set_peers(obstacles)
    ev = obj.evaluate(pos, valid, times, np.full(n_p, 15.0 * n_q), 1.0, TaskTable.of([]))
    full = plan_separation(times, pos, ALT_M, peers, m.safety, valid, 0.3)
    assert np.allclose(ev.conflict_s, full.conflict_s, atol=1e-9)
    assert np.array_equal(ev.violation > 0, full.in_conflict)


_num = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True),
                 st.floats(-200.0, 200.0))


@settings(max_examples=200, deadline=None)
@given(t=_num, committed=_num, alt=_num, phase=st.sampled_from(["online", "offline", ""]),
       times=st.lists(_num, max_size=6),
       waypoints=st.lists(st.tuples(st.floats(37.70, 37.78), st.floats(-92.2, -92.1)),
                          max_size=6),
       now=st.floats(-10.0, 400.0))
def test_any_plan_message_is_decoded_taken_or_refused_never_raises_otherwise(
        t: float | None, committed: float | None, alt: float | None, phase: str,
        times: list[float | None], waypoints: list[tuple[float, float]], now: float) -> None:
    m = _head_on()
    data = wire.encode({"vehicle": "uav2", "t": t, "phase": phase, "waypoints": waypoints,
                        "times_s": times, "committed_s": committed, "alt_m": alt})
    book = PeerPlanBook("uav1")
    try:
        msg = wire.plan(data)
        plan = peer_plan(msg, m.frame, 100.0)
    except ValueError:  # (WireError is one) refused, one line
        return
    if plan is None:
        assert phase != "online"
        return
    assert plan.problem() is None and math.isfinite(plan.alt_m)
    assert book.offer(plan, now) in (TAKEN, ENDED, STALE, MALFORMED)
    for path in book.paths(now):
        assert np.isfinite(path.times_s).all() and np.isfinite(path.ne_m).all()
