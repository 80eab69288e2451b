"""A node that was not running (SIGSTOP, a hung host) for longer than the team needs to see it
gone (issue 8, the silent coordinator): when it runs again it resigns its term, suspends its
claims and rejoins the term the team elected meanwhile, so no task gets two owners and no
second election follows. With every market message broadcast to every node, as the daemons do,
a notice meant for a stale coordinator does not make the current one claim again."""

from __future__ import annotations

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ecops.fleet import Fleet, NetConfig
from ecops.market.config import MarketConfig
from ecops.market.messages import PROTOCOL_VERSION, EpochNotice
from tests.unit.market_helpers import Invariants, make_fleet, single_owner_everywhere

CFG = MarketConfig(quiet_rounds=3)
NET = NetConfig(presence_timeout_s=CFG.presence_timeout_s, broadcast_all=True)


def _claims_overlap(fleet: Fleet) -> list[str]:
    """Tasks in the claims of two running vehicles: what their daemons would both fly."""
    seen: dict[str, str] = {}
    bad = []
    for v in fleet.live():
        if v in fleet.frozen:
            continue
        for t in fleet.nodes[v].vehicle.claims():
            if t in seen:
                bad.append(f"{fleet.now:.3f}: {t} claimed by {seen[t]} and {v}")
            seen[t] = v
    return bad


def _freeze_coordinator(seed: int, frozen_s: float) -> None:
    fleet, _ = make_fleet(seed, 3, 8, CFG, NET)
    inv = Invariants()
    fleet.observe(inv)
    assert fleet.run_until_quiet(120.0)
    old = fleet.coordinator()
    assert old is not None and old.vehicle.claims(), seed
    t0 = fleet.now
    fleet.freeze(t0, old.id)
    fleet.thaw(t0 + frozen_s, old.id)
    fleet.run_until(t0 + frozen_s - 1e-6)
    new = [n for n in fleet.coordinators() if n.id != old.id]
    assert len(new) == 1, (seed, [n.id for n in new])
    successor = new[0]
    fleet.run_until(t0 + frozen_s + 1e-6)  # the node has run again, once
    assert not old.is_coordinator and not old.vehicle.claims()
    overlaps: list[str] = []
    fleet.observe(lambda f, _kind: overlaps.extend(_claims_overlap(f)))
    elections_before = sum(1 for _, ev in fleet.events if ev.kind == "coordinator_elected")
    fleet.run_until(fleet.now + 2 * CFG.presence_timeout_s)  # it hears the new term
    assert fleet.run_until_quiet(fleet.now + 60.0)
    assert overlaps == []
    assert not inv.violations, inv.violations
    assert single_owner_everywhere(fleet) == []
    assert [n.id for n in fleet.coordinators()] == [successor.id]
    assert sum(1 for _, ev in fleet.events if ev.kind == "coordinator_elected") == (
        elections_before
    )
    assert any(v == old.id and ev.kind == "coordinator_resigned" for v, ev in fleet.events)


@pytest.mark.parametrize("seed", [3, 5, 8])
def test_a_thawed_coordinator_rejoins_the_new_term_without_two_owners(seed: int) -> None:
    _freeze_coordinator(seed, frozen_s=4 * CFG.presence_timeout_s)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000),
       frozen_s=st.floats(2.0 * CFG.presence_timeout_s, 8.0 * CFG.presence_timeout_s))
@pytest.mark.heavy
def test_thaw_after_any_long_freeze(seed: int, frozen_s: float) -> None:
    fleet, _ = make_fleet(seed, 3, 8, CFG, NET)
    assert fleet.run_until_quiet(120.0)
    c = fleet.coordinator()
    assume(c is not None and c.vehicle.claims())  # the set-up needs a coordinator that flies
    _freeze_coordinator(seed, frozen_s)


def test_a_short_stall_changes_nothing() -> None:
    fleet, _ = make_fleet(3, 3, 8, CFG, NET)
    assert fleet.run_until_quiet(120.0)
    old = fleet.coordinator()
    assert old is not None
    epoch, claims = old.coordinator.epoch, old.vehicle.claims()
    fleet.freeze(fleet.now, old.id)
    fleet.thaw(fleet.now + 0.5 * CFG.presence_timeout_s, old.id)
    fleet.run_until(fleet.now + CFG.presence_timeout_s)
    assert old.is_coordinator and old.coordinator.epoch == epoch
    assert old.vehicle.claims() == claims


@pytest.mark.parametrize(("addressee", "reclaims"), [("uav3", False), ("uav1", True),
                                                      (None, True)])
def test_an_epoch_notice_for_another_coordinator_is_ignored(addressee: str | None,
                                                            reclaims: bool) -> None:
    fleet, _ = make_fleet(3, 3, 8, CFG, NET)
    assert fleet.run_until_quiet(120.0)
    c = fleet.nodes["uav1"]
    assert c.is_coordinator
    epoch = c.coordinator.epoch
    notice = EpochNotice(version=PROTOCOL_VERSION, sender="uav2", epoch=epoch, round=0,
                         phase="idle", addressee=addressee)
    c.receive(notice, fleet.now)
    assert c.is_coordinator
    assert (c.coordinator.epoch > epoch) == reclaims


@pytest.mark.parametrize("seed", [3, 5])
def test_a_thawed_follower_follows_its_term_again_and_nobody_is_elected(seed: int) -> None:
    """A follower stopped past the presence timeout forgets its term and hears it again: it
    must follow that same term's coordinator (once its status said "no coordinator" for good,
    and the roster's first vehicle, so stopped, went on to claim a term of its own)."""
    fleet, _ = make_fleet(seed, 3, 8, CFG, NET)
    inv = Invariants()
    fleet.observe(inv)
    assert fleet.run_until_quiet(120.0)
    first = fleet.nodes["uav1"]
    assert first.is_coordinator
    # uav1 stops long enough to lose its term to uav2 and rejoins as a follower ...
    fleet.freeze(fleet.now, "uav1")
    fleet.thaw(fleet.now + 4 * CFG.presence_timeout_s, "uav1")
    fleet.run_until(fleet.now + 4 * CFG.presence_timeout_s + 10.0)
    assert fleet.run_until_quiet(fleet.now + 60.0)
    (coord,) = fleet.coordinators()
    assert coord.id != "uav1" and first.vehicle.coordinator == coord.id
    for follower in ("uav1", next(v for v in ("uav2", "uav3") if v != coord.id)):
        # ... then a follower stops as long; the coordinator's term goes on meanwhile.
        elections = sum(1 for _, ev in fleet.events if ev.kind == "coordinator_elected")
        fleet.freeze(fleet.now, follower)
        fleet.thaw(fleet.now + 4 * CFG.presence_timeout_s, follower)
        fleet.run_until(fleet.now + 4 * CFG.presence_timeout_s + 10.0)
        assert fleet.run_until_quiet(fleet.now + 60.0)
        node = fleet.nodes[follower].vehicle
        assert node.coordinator == coord.id and node.epoch == coord.coordinator.epoch
        assert node.listed and [n.id for n in fleet.coordinators()] == [coord.id]
        assert sum(1 for _, ev in fleet.events if ev.kind == "coordinator_elected") == elections
    assert not inv.violations, inv.violations
    assert single_owner_everywhere(fleet) == []
