"""The fleet harness with real planners and idealised kinematics: the paper's Fig. 12 story
(a pop-up reaches the team through the coordinator while the UAVs fly; it is auctioned at once,
visited, and everyone returns home), with the protocol invariants checked throughout."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from ecops.fleet import Fleet, op
from ecops.market.config import MarketConfig
from ecops.market.messages import Activate, AddTarget
from ecops.market.planner_valuer import PlannerValuer
from ecops.market.tasks import spec_of
from ecops.mission import Mission
from ecops.planner import VehiclePlanner
from ecops.scenario import mission_from_document
from tests.unit.market_helpers import Invariants

FIG12 = Path(__file__).resolve().parents[2] / "scenarios" / "paper-fig12.toml"


def _without_windows() -> Mission:
    """Fig. 12 with constant rewards. The shipped file's windows (t1, t2 within 180 s) make a
    marginal-value query's quick estimate swing by a target's whole reward with the route it
    happens to find, and the no-trade-lowers-J invariant checked here compares such estimates
    taken at different moments; the story this test tells does not need the windows."""
    doc = tomllib.loads(FIG12.read_text())
    for t in doc["targets"]:
        t.pop("window_s", None)
    return mission_from_document(doc, str(FIG12))


@pytest.mark.heavy
def test_fig12_popup_is_auctioned_in_flight_and_visited() -> None:
    mission = _without_windows()
    roster = tuple(v.id for v in mission.vehicles)
    valuers = {
        v: PlannerValuer(VehiclePlanner(mission, v, np.random.default_rng(i)))
        for i, v in enumerate(roster)
    }
    # Trading rounds every 10 s once quiet (a pop-up or a lost vehicle starts one at once).
    cfg = MarketConfig(min_gain=0.5, round_gap_s=10.0)
    fleet = Fleet(roster, lambda v: valuers[v], np.random.default_rng(12), cfg)
    inv = Invariants()
    fleet.observe(inv)
    fleet.enable_planning(5.0, 3)
    fleet.load(0.0, mission.name, [spec_of(t) for t in mission.known_targets(0.0)])
    assert fleet.run_until_quiet(60.0)
    t_act = fleet.now
    fleet.operator(t_act, op(Activate))
    fleet.enable_kinematics(
        {v.id: v.cruise_speed_mps for v in mission.vehicles}, mission.visit_radius_m, dt_s=3.0
    )
    popups = [t for t in mission.targets if t.is_popup]
    assert popups
    for t in popups:
        fleet.operator(t_act + t.appears_at_s, op(AddTarget, task=spec_of(t)))
    flown: dict[str, list[tuple[float, float]]] = {v: [] for v in roster}

    def track(f: Fleet, kind: str) -> None:
        if kind == "kinematics":
            for v in roster:
                flown[v].append(valuers[v].planner.root.ne)

    fleet.observe(track)

    def all_home(f: Fleet) -> bool:
        return len(f.completed) == len(mission.targets) and all(
            f._flight_t.get(v, 0.0) >= valuers[v].plan().end_time_s for v in roster
        )

    fleet.run_until(t_act + mission.time_limit_s, all_home)
    assert all_home(fleet)
    assert sorted(fleet.completed) == sorted(t.id for t in mission.targets)
    assert not inv.violations, inv.violations[:3]
    # The pop-up was allocated by the coordinator right after it arrived.
    pop_alloc = [
        ev.t_s for _, ev in fleet.events
        if ev.kind == "allocation" and popups[0].id in ev.data["awards"].values()  # type: ignore[attr-defined]
    ]
    assert pop_alloc and pop_alloc[0] - (t_act + popups[0].appears_at_s) < 3 * cfg.phase_limit_s
    # The flown tracks stay in the field and out of the no-fly areas.
    field = Polygon(mission.field_ne)
    nofly = [Polygon(z.polygon_ne) for z in mission.no_fly]
    for v in roster:
        for p in flown[v]:
            assert field.contains(Point(p))
            assert not any(z.contains(Point(p)) for z in nofly)
