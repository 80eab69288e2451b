"""Soft checks: a valid mission that is probably not what its author meant, one line each."""

from __future__ import annotations

import math

from shapely.geometry import Point, Polygon

from ecops.mission import (
    NE,
    Mission,
)
from ecops.scenario.parse import MIN_HOLD_HEIGHT_M


def scenario_warnings(mission: Mission) -> tuple[str, ...]:
    """Soft problems of a valid mission, one line each, for the operator to read at load time.

    Nothing here stops a mission: a tight corridor or a short time limit may be deliberate.
    """
    out: list[str] = []
    src = mission.source
    nofly = [(z, Polygon(z.polygon_ne)) for z in mission.no_fly]
    tightest = max(v.min_turn_radius_m for v in mission.vehicles)
    fastest = max(v.cruise_speed_mps for v in mission.vehicles)
    for v in mission.vehicles:
        height = v.start.alt_m - mission.home.alt_m
        if height < MIN_HOLD_HEIGHT_M:
            out.append(f"{src}: vehicle {v.id!r} holds only {height:g} m above home")
        if v.endurance_s < mission.time_limit_s:
            out.append(f"{src}: vehicle {v.id!r}: endurance_s = {v.endurance_s:g} is shorter "
                       f"than time_limit_s = {mission.time_limit_s:g}")
    for i, a in enumerate(mission.vehicles):
        for b in mission.vehicles[i + 1 :]:
            gap = math.dist(a.start_ne, b.start_ne)
            room = a.min_turn_radius_m + b.min_turn_radius_m
            v_m = mission.safety.min_vertical_m
            if gap < room and abs(a.start.alt_m - b.start.alt_m) < v_m:
                out.append(f"{src}: vehicles {a.id!r} and {b.id!r} hold {gap:.0f} m apart "
                           f"within {v_m:g} m of height: their holding circles overlap "
                           f"(they hold at {mission.layer_height_m(a.id):g} m and "
                           f"{mission.layer_height_m(b.id):g} m above home instead)")
    for t in mission.targets:
        p = Point(*t.position_ne)
        for z, shape in nofly:
            gap = shape.distance(p)
            if gap < 2.0 * tightest:
                out.append(f"{src}: target {t.id!r} is {gap:.0f} m from no-fly area {z.id!r}: "
                           f"tight for a {tightest:g} m turn radius")
        for h in mission.threats:
            if math.dist(h.center_ne, t.position_ne) < h.radius_m:
                out.append(f"{src}: target {t.id!r} lies inside threat {h.id!r} "
                           f"(lethality {h.lethality:g})")
        if t.window_s is not None:
            # A pop-up may find a vehicle next to it; a known target is reached from a start.
            reach_s = t.appears_at_s if t.is_popup else min(
                math.dist(v.start_ne, t.position_ne) / v.cruise_speed_mps
                for v in mission.vehicles
            )
            if reach_s > t.window_s[1]:
                out.append(f"{src}: target {t.id!r}: its window closes at {t.window_s[1]:g} s "
                           f"but no vehicle can be there before {reach_s:.0f} s")
    tour_m = 0.0
    here: NE = (0.0, 0.0)
    left = [t.position_ne for t in mission.targets]
    while left:
        nxt = min(left, key=lambda q: math.dist(here, q))
        tour_m += math.dist(here, nxt)
        left.remove(nxt)
        here = nxt
    tour_m += math.dist(here, (0.0, 0.0))
    need_s = tour_m / len(mission.vehicles) / fastest
    if need_s > mission.time_limit_s:
        out.append(f"{src}: time_limit_s = {mission.time_limit_s:g} is probably too short: "
                   f"visiting every target takes about {need_s:.0f} s even shared out")
    for i, e in enumerate(mission.events):
        if e.duration_s is not None and e.at_s + e.duration_s > mission.time_limit_s:
            out.append(f"{src}: events[{i}] ({e.kind}) lasts past time_limit_s")
    return tuple(out)

