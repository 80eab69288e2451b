"""Ours on a routing instance: the market protocol (`ecops.fleet.Fleet`, simulated network)
with each vehicle's evolutionary planner (`ecops.planner.VehiclePlanner`) as its valuer.

The instance becomes a `Mission` (no obstacles, a field with room to turn, visit radius 50 m,
a small turn radius so straight-line distances are a fair model of the flown ones). The fleet
trades until it is quiet, then each planner polishes its plan for `polish_generations` (what
the 1 Hz planning cycle does in the first seconds of flight). The routes handed to
`bench.routing.evaluate` are each plan's visiting order (`Plan.task_order`); the planner's own
J (which flies turns and may cut corners within the visit radius) is not used.

`market_tour` is the same market with `ecops.market.TourValuer` (exact straight-line tours,
no windows, visits every task it owns) to separate the protocol from the planner.
"""

from __future__ import annotations

import math
import time

import numpy as np

from bench.planner.missions import FRAME, ORIGIN, _geo, target
from bench.routing import Result, RoutingInstance
from ecops.fleet import Fleet
from ecops.market.config import MarketConfig
from ecops.market.tasks import spec_of
from ecops.market.valuation import TourValuer
from ecops.mission import Mission, ObjectiveWeights, VehicleSpec
from ecops.planner import PlannerConfig, VehiclePlanner, VehicleState

TURN_RADIUS_M = 30.0
VISIT_RADIUS_M = 50.0


def mission_of(inst: RoutingInstance) -> Mission:
    pts = np.vstack([inst.starts, inst.targets, np.array([inst.home])])
    half = float(np.abs(pts).max()) + 600.0
    field = ((-half, -half), (-half, half), (half, half), (half, -half))
    vehicles = tuple(
        VehicleSpec(f"uav{k + 1}", k, _geo((float(s[0]), float(s[1]))),
                    (float(s[0]), float(s[1])), inst.speed_mps, TURN_RADIUS_M, inst.endurance_s)
        for k, s in enumerate(inst.starts))
    targets = tuple(
        target(f"t{i}", (float(p[0]), float(p[1])), float(inst.rewards[i]),
               None if inst.windows is None else (float(inst.windows[i, 0]),
                                                  float(inst.windows[i, 1])))
        for i, p in enumerate(inst.targets))
    return Mission(
        name=inst.name, time_limit_s=inst.endurance_s, visit_radius_m=VISIT_RADIUS_M,
        home=ORIGIN, frame=FRAME, field_polygon=tuple(_geo(p) for p in field), field_ne=field,
        objective=ObjectiveWeights(vehicle_value=500.0, fuel_value=inst.fuel_value,
                                   out_of_window_fraction=0.0),
        vehicles=vehicles, targets=targets,
        no_fly_margin_m=0.0)  # the anchors route points in the plane: no edge to keep off


def start_state(inst: RoutingInstance, k: int) -> VehicleState:
    """Airborne at the start, heading for home (the instance has no start heading)."""
    n, e = (float(c) for c in inst.starts[k])
    return VehicleState(n, e, math.atan2(-e, -n) % (2 * math.pi), 0.0, 1.0)


def _run_market(inst: RoutingInstance, make_valuer: object, seed: int,
                t_max_s: float, awards_per_round: int = 1) -> Fleet:
    mission = mission_of(inst)
    roster = tuple(v.id for v in mission.vehicles)
    cfg = MarketConfig(alloc_awards_per_round=awards_per_round)
    fleet = Fleet(roster, make_valuer, np.random.default_rng(seed), cfg)  # type: ignore[arg-type]
    fleet.load(0.0, inst.name, [spec_of(t) for t in mission.targets])
    fleet.run_until_quiet(t_max_s)
    return fleet


def market_planner(inst: RoutingInstance, seed: int = 0, polish_generations: int = 30,
                   t_max_s: float = 600.0, config: PlannerConfig | None = None,
                   awards_per_round: int = 1) -> Result:
    t0, c0 = time.perf_counter(), time.process_time()
    mission = mission_of(inst)
    planners: dict[str, VehiclePlanner] = {}

    def make(vid: str) -> VehiclePlanner:
        k = mission.vehicle(vid).index
        p = VehiclePlanner(mission, vid, np.random.default_rng(seed * 1000 + k),
                           config or PlannerConfig(), start_state(inst, k))
        planners[vid] = p
        return p

    fleet = _run_market(inst, make, seed, t_max_s, awards_per_round)
    routes: dict[int, list[int]] = {}
    alloc = fleet.allocation()
    for vid, p in planners.items():
        p.set_tasks(sorted(alloc.get(vid, frozenset())))
        plan = p.step(polish_generations)
        routes[mission.vehicle(vid).index] = [int(t[1:]) for t in plan.task_order]
    res = Result("market + planner", routes)
    return _finish(res, fleet, t0, c0)


def market_tour(inst: RoutingInstance, seed: int = 0, t_max_s: float = 600.0,
                awards_per_round: int = 1) -> Result:
    t0, c0 = time.perf_counter(), time.process_time()
    mission = mission_of(inst)
    valuers: dict[str, TourValuer] = {}

    def make(vid: str) -> TourValuer:
        v = TourValuer.for_vehicle(mission, vid)
        for t in mission.targets:
            v.update_target(t)
        valuers[vid] = v
        return v

    fleet = _run_market(inst, make, seed, t_max_s, awards_per_round)
    routes: dict[int, list[int]] = {}
    for vid, owned in fleet.allocation().items():
        order, _ = valuers[vid].route(owned)
        routes[mission.vehicle(vid).index] = [int(t[1:]) for t in order]
    return _finish(Result("market + tour valuer", routes), fleet, t0, c0)


def _finish(res: Result, fleet: Fleet, t0: float, c0: float) -> Result:
    c = fleet.coordinator()
    res.rounds = c.coordinator.round if c is not None else None
    res.messages = fleet.stats.messages
    res.extra["bytes"] = float(fleet.stats.bytes)
    res.extra["sim_s"] = float(fleet.now)
    res.wall_s = time.perf_counter() - t0
    res.cpu_s = time.process_time() - c0
    return res
