"""A vehicle restarted with what its state directory saved (`VehicleAgent.restore`, issue 8):
its visits are never re-auctioned, its saved claims stand only where no newer row names someone
else, and no task ever has two owners."""

from __future__ import annotations

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ecops.market.config import MarketConfig
from ecops.market.vehicle_agent import VehicleAgent
from tests.unit.market_helpers import Invariants, make_fleet, single_owner_everywhere

CFG = MarketConfig(quiet_rounds=3)


def _crash_and_restore(seed: int, down_s: float, report_visit: bool) -> None:
    fleet, _ = make_fleet(seed, 3, 8, CFG)
    inv = Invariants(strict=True)
    fleet.observe(inv)
    assert fleet.run_until_quiet(120.0)
    victim = max(fleet.live()[1:], key=lambda v: len(fleet.allocation()[v]))
    mine = sorted(fleet.allocation()[victim])
    assert len(mine) >= 2, (seed, fleet.allocation())
    versions = fleet.nodes[victim].vehicle.claim_versions()
    visited = mine[0]
    t0 = fleet.now
    if report_visit:  # the visit was told to the team just before the crash
        fleet.visit(t0, victim, visited)
    # else: the daemon saved the visit, then died before its TaskDone left
    fleet.crash(t0 + 0.001, victim)
    fleet.restart(t0 + down_s, victim)

    def restore() -> None:
        node = fleet.nodes[victim]
        node.vehicle.restore({t: versions[t] for t in mine}, [visited], activated=True)

    fleet.at(t0 + down_s, restore)  # the same instant as the restart, before any message
    fleet.run_until(t0 + down_s + 20.0)
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert not inv.violations, inv.violations
    assert single_owner_everywhere(fleet) == []
    for v in fleet.live():
        n = fleet.nodes[v]
        assert visited not in n.owned(fleet.now), (v, visited)
        assert visited in n.vehicle.done
    assert visited in fleet.coordinator().coordinator.done  # type: ignore[union-attr]
    assert fleet.nodes[victim].vehicle.incarnation == 1


@pytest.mark.parametrize("down_s", [0.3, 4.0])
@pytest.mark.parametrize("report_visit", [True, False])
@pytest.mark.heavy
def test_a_restored_vehicle_never_gets_back_what_it_visited(down_s: float,
                                                           report_visit: bool) -> None:
    for seed in (7, 11, 23):
        _crash_and_restore(seed, down_s, report_visit)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), down_s=st.floats(0.05, 8.0),
       report_visit=st.booleans())
@pytest.mark.heavy
def test_restore_keeps_one_owner_per_task(seed: int, down_s: float, report_visit: bool) -> None:
    fleet, _ = make_fleet(seed, 3, 8, CFG)
    assert fleet.run_until_quiet(120.0)
    # the set-up needs a victim with two tasks
    assume(all(len(fleet.allocation()[v]) >= 2 for v in fleet.live()[1:]))
    _crash_and_restore(seed, down_s, report_visit)


def test_restore_only_before_a_term_is_followed() -> None:
    fleet, _ = make_fleet(3, 2, 4, CFG)
    assert fleet.run_until_quiet(60.0)
    agent: VehicleAgent = fleet.nodes["uav2"].vehicle
    with pytest.raises(ValueError):
        agent.restore({}, [], activated=True)
