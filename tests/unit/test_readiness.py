"""Readiness to activate (groundstation/readiness.py) and the market's term view it reads."""

from __future__ import annotations

import dataclasses
from typing import Any

from ecops.market.config import MarketConfig
from groundstation.readiness import judge
from tests.unit.market_helpers import make_fleet


def _state(coordinator: str | None, epoch: int, members: list[str], listed: bool = True,
           converged: bool = True) -> dict[str, Any]:
    return {"coordinator": coordinator, "epoch": epoch,
            "term": {"members": members, "listed": listed, "converged": converged}}


def test_a_formed_converged_team_is_ready() -> None:
    both = ["uav1", "uav2"]
    r = judge({"uav1": _state("uav1", 2, both), "uav2": _state("uav1", 2, both)}, both)
    assert r.ready and r.formed and r.converged and r.coordinator == "uav1"


def test_a_formed_team_still_trading_is_formed_not_ready() -> None:
    both = ["uav1", "uav2"]
    r = judge({"uav1": _state("uav1", 2, both, converged=False),
               "uav2": _state("uav1", 2, both, converged=False)}, both)
    assert r.formed and not r.ready and "still trading" in r.summary()


def test_what_keeps_a_team_from_forming_is_named() -> None:
    both = ["uav1", "uav2"]
    # The failure seen in CI: uav2 had just stepped down and was not yet counted in uav1's term.
    r = judge({"uav1": _state("uav1", 2, ["uav1"]),
               "uav2": _state("uav1", 2, ["uav1"], listed=False)}, both)
    assert not r.formed and "uav2 not yet counted in uav1's term" in r.summary()
    r = judge({"uav1": _state("uav1", 2, ["uav1"]), "uav2": _state("uav2", 1, ["uav2"])}, both)
    assert not r.formed and "different coordinators" in r.summary()
    assert "uav2 -> uav2 (epoch 1)" in r.summary()
    r = judge({"uav1": _state("uav1", 2, both)}, both)
    assert not r.formed and "no answer from uav2" in r.summary()
    r = judge({"uav1": _state(None, 0, []), "uav2": _state(None, 0, [])}, both)
    assert not r.formed and "follow no coordinator" in r.summary()
    # An old daemon without the term in its status is never taken as formed.
    r = judge({"uav1": {"coordinator": "uav1", "epoch": 2},
               "uav2": {"coordinator": "uav1", "epoch": 2}}, both)
    assert not r.formed
    assert judge({}, both).problems == ("no answer from uav1, uav2",)


def test_a_subset_activated_need_not_be_the_whole_term() -> None:
    both = ["uav1", "uav2"]
    r = judge({"uav1": _state("uav1", 2, both)}, ["uav1"])
    assert r.ready


def test_every_vehicle_learns_its_term_and_when_the_market_converged() -> None:
    fleet, inst = make_fleet(5, 3, 6, MarketConfig(quiet_rounds=3))
    assert fleet.run_until_quiet(120.0)
    fleet.run_until(fleet.now + 2.0)  # a heartbeat carries the settled table to everyone
    for node in fleet.nodes.values():
        v = node.vehicle
        assert v.listed and sorted(v.term_members) == sorted(inst.roster)
        assert v.converged
    # A new target unsettles the market; every vehicle hears so with the next table.
    fleet.load(fleet.now, "test", [*inst.tasks, dataclasses.replace(inst.tasks[0], id="pop")])
    fleet.run_until(fleet.now + 0.5)
    assert not any(n.vehicle.converged for n in fleet.nodes.values())
    assert fleet.run_until_quiet(fleet.now + 120.0)
