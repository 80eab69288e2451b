"""The market under faults: lost vehicles, lost coordinators, rejoins, and hypothesis-generated
schedules of delay, loss, crashes, partitions and pop-ups checked against the invariants."""

from __future__ import annotations

import os
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecops.fleet import Fleet, NetConfig, op
from ecops.market.config import MarketConfig
from ecops.market.messages import AddTarget, TaskSpec
from tests.unit.market_helpers import Invariants, make_fleet, single_owner_everywhere

CFG = MarketConfig(quiet_rounds=3)


def _rounds_started(fleet: Fleet, after: float) -> list[float]:
    return [ev.t_s for _, ev in fleet.events if ev.kind == "round" and ev.t_s > after]


def test_a_lost_vehicles_tasks_are_reowned_within_two_trading_rounds() -> None:
    for seed in range(5):
        fleet, _ = make_fleet(seed + 20, 4, 10, CFG)
        assert fleet.run_until_quiet(120.0)
        victim = max(fleet.live()[1:], key=lambda v: len(fleet.allocation()[v]))
        lost = fleet.allocation()[victim]
        assert lost
        t0 = fleet.now
        fleet.crash(t0, victim)
        # Run until the coordinator has noticed and finished two more trading rounds.
        noticed: list[float] = []

        def two_rounds(f: Fleet, noticed: list[float] = noticed) -> bool:
            if not noticed:
                noticed.extend(ev.t_s for _, ev in f.events if ev.kind == "vehicle_lost")
                return False
            return len(_rounds_started(f, noticed[0])) >= 2

        fleet.run_until(t0 + 60.0, two_rounds)
        assert noticed, seed
        owners = fleet.owners()
        assert all(len(owners.get(t, [])) == 1 for t in lost), (seed, lost, owners)
        assert single_owner_everywhere(fleet) == []


def test_a_lost_coordinator_is_replaced_by_exactly_one_within_timeout_plus_a_phase() -> None:
    net = NetConfig(presence_timeout_s=CFG.presence_timeout_s)
    for seed in range(4):
        fleet, _ = make_fleet(seed + 40, 4, 8, CFG, net)
        assert fleet.run_until_quiet(120.0)
        old = fleet.coordinator()
        assert old is not None
        t0 = fleet.now
        fleet.nodes[old.id].receive = lambda msg, now: None  # type: ignore[method-assign]
        fleet.partition(t0, [[old.id], [v for v in fleet.roster if v != old.id]])
        limit = t0 + net.presence_timeout_s + CFG.phase_limit_s + 0.05
        fleet.run_until(limit)
        others = [n for n in fleet.coordinators() if n.id != old.id]
        assert len(others) == 1, seed
        assert others[0].coordinator.epoch > old.coordinator.epoch
        assert fleet.run_until_quiet(fleet.now + 60.0)
        assert all(t for t in fleet.owners())


def test_a_restarted_vehicle_rejoins_without_two_owners() -> None:
    fleet, _ = make_fleet(7, 3, 8, CFG)
    inv = Invariants(strict=True)
    fleet.observe(inv)
    assert fleet.run_until_quiet(120.0)
    victim = "uav2"
    assert fleet.allocation()[victim]
    t0 = fleet.now
    fleet.crash(t0, victim)
    fleet.restart(t0 + 0.5, victim)  # back before anyone noticed a timeout: claims are void
    fleet.run_until(t0 + 20.0)
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert fleet.nodes[victim].vehicle.incarnation == 1
    assert not inv.violations
    assert single_owner_everywhere(fleet) == []


def test_a_partition_heals_into_one_term_and_one_owner_per_task() -> None:
    fleet, _ = make_fleet(9, 4, 8, CFG)
    inv = Invariants()
    fleet.observe(inv)
    assert fleet.run_until_quiet(120.0)
    t0 = fleet.now
    fleet.partition(t0, [["uav1", "uav2"], ["uav3", "uav4"]])
    fleet.run_until(t0 + 15.0)
    assert len(fleet.coordinators()) == 2  # each side carries on
    fleet.heal(fleet.now)
    fleet.run_until(fleet.now + 10.0)
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert not inv.violations
    assert single_owner_everywhere(fleet) == []


@dataclass(frozen=True)
class Fault:
    at_s: float
    kind: str  # crash, restart, partition, heal, popup, loss, visit
    vehicle: int = 0
    split: int = 1


faults = st.builds(
    Fault,
    at_s=st.floats(0.0, 25.0, allow_nan=False),
    kind=st.sampled_from(["crash", "restart", "partition", "heal", "popup", "loss", "visit"]),
    vehicle=st.integers(0, 4),
    split=st.integers(1, 3),
)


def _run(seed: int, n: int, tasks: int, net: NetConfig, schedule: list[Fault]) -> Fleet:
    fleet, _ = make_fleet(seed, n, tasks, CFG, net)
    for i, f in enumerate(sorted(schedule, key=lambda f: f.at_s)):
        v = fleet.roster[f.vehicle % n]
        if f.kind == "crash":
            fleet.crash(f.at_s, v)
        elif f.kind == "restart":
            fleet.restart(f.at_s, v)
        elif f.kind == "partition":
            k = f.split % n or 1
            fleet.partition(f.at_s, [fleet.roster[:k], fleet.roster[k:]])
        elif f.kind == "heal":
            fleet.heal(f.at_s)
        elif f.kind == "loss":
            fleet.set_loss(f.at_s, 0.3 * f.split / 3)
        elif f.kind == "visit":
            fleet.visit(f.at_s, v)
        else:
            pop = TaskSpec(
                id=f"pop{i}",
                lat=0.0,
                lon=0.0,
                north_m=300.0 * f.split,
                east_m=-200.0 * f.vehicle,
                reward=60.0,
            )
            fleet.operator(f.at_s, op(AddTarget, task=pop))
    return fleet


EXAMPLES = int(os.environ.get("MARKET_EXAMPLES", "40"))  # more for a soak run


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 5),
    tasks=st.integers(1, 8),
    delay_hi=st.floats(0.002, 0.4),
    loss=st.floats(0.0, 0.2),
    fifo=st.booleans(),
    schedule=st.lists(faults, max_size=8),
)
@pytest.mark.heavy
def test_invariants_hold_under_random_faults(
    seed: int,
    n: int,
    tasks: int,
    delay_hi: float,
    loss: float,
    fifo: bool,
    schedule: list[Fault],
) -> None:
    net = NetConfig(delay_s=(0.001, delay_hi), loss=loss, fifo=fifo)
    fleet = _run(seed, n, tasks, net, schedule)
    inv = Invariants()
    fleet.observe(inv)
    fleet.run_until(30.0)
    # Then the network recovers: everyone back, no loss, no partition.
    fleet.heal(30.0)
    fleet.set_loss(30.0, 0.0)
    for v in fleet.roster:
        fleet.restart(30.0, v)
    fleet.run_until(40.0)
    assert fleet.run_until_quiet(200.0), "never converged"
    # Let the last round's results land (lossless now; the next round starts after the gap).
    fleet.run_until(fleet.now + delay_hi + 0.005)
    assert not inv.violations, inv.violations[:5]
    assert single_owner_everywhere(fleet) == []


no_partition = st.builds(
    Fault,
    at_s=st.floats(0.0, 25.0, allow_nan=False),
    kind=st.sampled_from(["crash", "restart", "popup", "loss", "visit"]),
    vehicle=st.integers(0, 4),
    split=st.integers(1, 3),
)


@settings(max_examples=EXAMPLES // 2, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 4),
    tasks=st.integers(1, 6),
    delay_hi=st.floats(0.002, 0.4),
    fifo=st.booleans(),
    schedule=st.lists(no_partition, max_size=6),
)
@pytest.mark.heavy
def test_without_partitions_no_task_ever_has_two_owners(
    seed: int, n: int, tasks: int, delay_hi: float, fifo: bool, schedule: list[Fault]
) -> None:
    """Crashes, restarts, pop-ups, loss and delay, but one network: never two owners for a
    task among live vehicles, whatever terms they follow, at any moment."""
    fleet = _run(seed, n, tasks, NetConfig(delay_s=(0.001, delay_hi), fifo=fifo), schedule)
    inv = Invariants(strict=True)
    fleet.observe(inv)
    fleet.run_until(30.0)
    fleet.set_loss(30.0, 0.0)
    for v in fleet.roster:
        fleet.restart(30.0, v)
    fleet.run_until(40.0)
    assert fleet.run_until_quiet(200.0), "never converged"
    # Let the last round's results land (lossless now; the next round starts after the gap).
    fleet.run_until(fleet.now + delay_hi + 0.005)
    assert not inv.violations, inv.violations[:5]
    assert single_owner_everywhere(fleet) == []


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), schedule=st.lists(faults, max_size=5))
def test_same_seed_same_run(seed: int, schedule: list[Fault]) -> None:
    net = NetConfig(delay_s=(0.001, 0.1), loss=0.1, fifo=False)
    runs = []
    for _ in range(2):
        fleet = _run(seed, 3, 5, net, schedule)
        fleet.run_until(40.0)
        events = [(v, e.t_s, e.kind) for v, e in fleet.events]
        runs.append((fleet.stats, fleet.allocation(), events))
    assert runs[0] == runs[1]


def test_a_coordinator_cut_off_from_a_newer_term_reclaims_above_it() -> None:
    fleet, _ = make_fleet(13, 3, 6, CFG)
    inv = Invariants()
    fleet.observe(inv)
    assert fleet.run_until_quiet(120.0)
    assert fleet.coordinator() is not None and fleet.coordinator().id == "uav1"  # type: ignore[union-attr]
    t0 = fleet.now
    fleet.partition(t0, [["uav1"], ["uav2", "uav3"]])  # uav2 starts a newer term for uav3
    fleet.run_until(t0 + 8.0)
    newer = fleet.nodes["uav3"].epoch
    assert fleet.nodes["uav2"].is_coordinator and newer > fleet.nodes["uav1"].epoch
    # Now uav3 can reach only uav1, which never heard of the newer term.
    fleet.partition(fleet.now, [["uav1", "uav3"], ["uav2"]])
    fleet.run_until(fleet.now + 8.0)
    assert any(
        v == "uav1" and ev.kind == "coordinator_elected" and int(ev.data["epoch"]) > newer  # type: ignore[call-overload]
        for v, ev in fleet.events
    )
    assert fleet.nodes["uav3"].vehicle.coordinator == "uav1"
    assert fleet.nodes["uav3"].epoch == fleet.nodes["uav1"].coordinator.epoch > newer
    fleet.heal(fleet.now)
    fleet.run_until(fleet.now + 10.0)
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert not inv.violations
    assert single_owner_everywhere(fleet) == []


def test_a_coordinator_restarted_faster_than_presence_noticed_is_replaced() -> None:
    fleet, _ = make_fleet(17, 3, 6, CFG)
    assert fleet.run_until_quiet(120.0)
    old = fleet.coordinator()
    assert old is not None and old.id == "uav1"
    epoch = old.coordinator.epoch
    t0 = fleet.now
    fleet.crash(t0, "uav1")
    fleet.restart(t0, "uav1")  # same instant: the others' presence never shows it gone
    fleet.run_until(t0 + 0.01)
    assert fleet.run_until_quiet(t0 + 60.0)
    new = fleet.coordinator()
    assert new is not None and new.coordinator.epoch > epoch  # not its former epoch again
    assert len(fleet.coordinators()) == 1
    assert single_owner_everywhere(fleet) == []
    # Now uav2 coordinates and uav1 only follows; uav2 restarts unnoticed and, not being the
    # lowest index, never claims: the others count its silent term as lost.
    fleet.crash(fleet.now, "uav1")
    fleet.run_until(fleet.now + 10.0)
    assert fleet.nodes["uav2"].is_coordinator
    fleet.restart(fleet.now, "uav1")
    fleet.run_until(fleet.now + 5.0)
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert fleet.coordinator() is fleet.nodes["uav2"]
    assert fleet.nodes["uav1"].vehicle.coordinator == "uav2"
    epoch = fleet.nodes["uav2"].coordinator.epoch
    t1 = fleet.now
    fleet.crash(t1, "uav2")
    fleet.restart(t1, "uav2")
    fleet.run_until(t1 + 0.01)
    assert fleet.run_until_quiet(t1 + 60.0)
    assert [n.id for n in fleet.coordinators()] == ["uav1"]
    assert fleet.nodes["uav1"].coordinator.epoch > epoch
    assert single_owner_everywhere(fleet) == []


# A term is lost after a presence timeout and a phase limit without a word from it
# (`MarketConfig.term_silence_s`).
SILENCE_S = CFG.presence_timeout_s + CFG.phase_limit_s


def _uav2_coordinating() -> Fleet:
    """A converged team of three whose coordinator is uav2 and whose lowest index, uav1,
    follows it (the election would have uav1 claim the moment it counts uav2's term lost)."""
    fleet, _ = make_fleet(17, 3, 6, CFG)
    assert fleet.run_until_quiet(120.0)
    fleet.crash(fleet.now, "uav1")
    fleet.run_until(fleet.now + 10.0)
    fleet.restart(fleet.now, "uav1")
    fleet.run_until(fleet.now + 5.0)
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert fleet.coordinator() is fleet.nodes["uav2"]
    assert fleet.nodes["uav1"].vehicle.coordinator == "uav2"
    return fleet


def test_a_coordinator_busy_for_longer_than_the_presence_timeout_keeps_its_term() -> None:
    """A coordinator whose daemon's worker is busy (a long planning or valuation step) sends
    nothing, but its process and transport run: the team keeps seeing it present. Its term's
    broadcasts come out of its market steps, and a step may take a phase limit, so the term
    is not lost until a presence timeout and a phase limit have passed without a word (under
    load the daemons' steps took 1.2-1.4 s wall, longer than the 1 s presence timeout, and
    the lowest index claimed a second term)."""
    fleet = _uav2_coordinating()
    coord = fleet.nodes["uav2"]
    epoch = coord.coordinator.epoch
    elections = sum(1 for _, ev in fleet.events if ev.kind == "coordinator_elected")
    busy_s = CFG.presence_timeout_s + 0.5 * CFG.phase_limit_s  # (< SILENCE_S)
    fleet.busy(fleet.now, "uav2", busy_s)
    fleet.run_until(fleet.now + busy_s + 3 * CFG.heartbeat_s)
    assert [n.id for n in fleet.coordinators()] == ["uav2"]
    assert coord.coordinator.epoch == epoch
    assert all(fleet.nodes[v].vehicle.coordinator == "uav2" for v in fleet.live())
    assert sum(1 for _, ev in fleet.events if ev.kind == "coordinator_elected") == elections
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert single_owner_everywhere(fleet) == []


def test_a_coordinator_hung_with_its_transport_alive_is_replaced() -> None:
    """...but one that says nothing for longer than that is counted lost although present:
    the lowest index claims a newer term and the team follows it."""
    fleet = _uav2_coordinating()
    epoch = fleet.nodes["uav2"].coordinator.epoch
    t0 = fleet.now
    fleet.busy(t0, "uav2", 4 * SILENCE_S)
    fleet.run_until(t0 + SILENCE_S + CFG.heartbeat_s + CFG.phase_limit_s)
    uav1 = fleet.nodes["uav1"]
    assert uav1.is_coordinator and uav1.coordinator.epoch > epoch
    assert fleet.nodes["uav3"].vehicle.coordinator == "uav1"
    fleet.run_until(t0 + 4 * SILENCE_S + CFG.phase_limit_s)  # back: it hears the newer term
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert [n.id for n in fleet.coordinators()] == ["uav1"]
    assert fleet.nodes["uav2"].vehicle.coordinator == "uav1"
    assert single_owner_everywhere(fleet) == []
