"""Paths: our evolutionary planner vs OMPL (Dubins state space; RRT* and BIT*) on obstacle
fields with a turn-radius limit, against the visibility-graph lower bound.

Instances are `bench.planner.instances.crossing(seed)`: a vehicle with a start heading crosses a
4 km field of 3-6 convex no-fly polygons to home, turn radius 60 m. Every planner gets the same
CPU budget (`time.process_time`; OMPL's solve resumed until its CPU time is spent), a fresh
start per budget for OMPL, one run checked at each budget for ours (it is anytime).

One independent check decides feasibility for all: the path is densified from its own
closed-form geometry (straights and arcs for ours, OMPL's Dubins interpolation for OMPL) every
2 m and must stay inside the field, meet no no-fly polygon (shapely) and end at home; ours is
also checked for curvature and continuity (OMPL's Dubins segments have them by construction).
OMPL's goal is a full Dubins state: home, with the heading of the visibility graph's last leg
(the heading the shortest path arrives with); ours may arrive at home with any heading.
"""

from __future__ import annotations

import math
import time

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.prepared import prep

from bench.planner.instances import RADIUS_M, crossing
from bench.planner.visgraph import shortest_path
from ecops.mission import Mission
from ecops.planner import Plan, Segment, VehiclePlanner, VehicleState

CHECK_STEP_M = 2.0


def segment_points(seg: Segment, step_m: float = CHECK_STEP_M) -> np.ndarray:
    """Points along a straight or constant-radius arc, from its start, heading and curvature."""
    n = max(math.ceil(seg.length_m / step_m), 1)
    s = np.linspace(0.0, seg.length_m, n + 1)
    n0, e0 = seg.start_ne
    h = seg.heading_rad
    if seg.curvature_per_m == 0.0:
        return np.stack([n0 + s * math.cos(h), e0 + s * math.sin(h)], axis=1)
    r = 1.0 / seg.curvature_per_m
    cn, ce = n0 - r * math.sin(h), e0 + r * math.cos(h)
    a = h + seg.curvature_per_m * s
    return np.stack([cn + r * np.sin(a), ce - r * np.cos(a)], axis=1)


def polyline_ok(pts: np.ndarray, mission: Mission, start: VehicleState) -> bool:
    if len(pts) < 2 or math.dist(pts[0], start.ne) > 1.0:
        return False
    if math.dist(pts[-1], mission.home_ne) > 1.0:
        return False
    line = LineString(pts)
    if not Polygon(mission.field_ne).contains(line):
        return False
    return not any(Polygon(z.polygon_ne).intersects(line) for z in mission.no_fly)


def plan_ok(plan: Plan, mission: Mission, start: VehicleState) -> bool:
    if not plan.segments:
        return False
    r_min = mission.vehicle(plan.vehicle_id).min_turn_radius_m
    if any(abs(s.curvature_per_m) > 1.0 / r_min + 1e-9 for s in plan.segments):
        return False
    for a, b in zip(plan.segments, plan.segments[1:], strict=False):
        end = segment_points(a, max(a.length_m, 1.0))[-1]
        head = a.heading_rad + a.curvature_per_m * a.length_m
        dh = abs((head - b.heading_rad + math.pi) % (2 * math.pi) - math.pi)
        if math.dist(end, b.start_ne) > 1e-3 or dh > 1e-6:
            return False
    pts = np.concatenate([segment_points(s) for s in plan.segments])
    return polyline_ok(pts, mission, start)


def ours(mission: Mission, start: VehicleState, budgets_s: tuple[float, ...],
         seed: int) -> list[tuple[float, bool, float]]:
    """(length, feasible, cpu) after each cumulative CPU budget."""
    out = []
    c0 = time.process_time()
    p = VehiclePlanner(mission, "uav1", np.random.default_rng(seed), start=start)
    for b in budgets_s:
        while time.process_time() - c0 < b:
            p.step(1)
        plan = p.best()
        out.append((plan.length_m, plan.feasible and plan_ok(plan, mission, start),
                    time.process_time() - c0))
    return out


def _so2(angle: float) -> float:
    """OMPL's SO(2) wants [-pi, pi) (it silently drops a start outside it)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def ompl_plan(mission: Mission, start: VehicleState, goal_heading: float, planner: str,
              budget_s: float, seed: int) -> tuple[float, bool, float]:
    """(length, feasible, cpu) of OMPL `planner` ("RRTstar" or "BITstar") in `budget_s` CPU."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(seed + 1) if hasattr(ou, "RNG") else None
    c0 = time.process_time()
    field = np.asarray(mission.field_ne, float)
    space = ob.DubinsStateSpace(mission.vehicles[0].min_turn_radius_m)
    bounds = ob.RealVectorBounds(2)
    for d in range(2):
        bounds.setLow(d, float(field[:, d].min()))
        bounds.setHigh(d, float(field[:, d].max()))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    # validity with a 1.5 m margin, like ours (which keeps half a sample step + 1 m): the
    # check below counts touching a polygon's edge as entering it
    zones = [prep(Polygon(z.polygon_ne).buffer(1.5)) for z in mission.no_fly]
    inside = prep(Polygon(mission.field_ne).buffer(-1.5))

    def valid(s: object) -> bool:
        pt = Point(s.getX(), s.getY())  # type: ignore[attr-defined]
        return bool(inside.contains(pt)) and not any(z.contains(pt) for z in zones)

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(CHECK_STEP_M / space.getMaximumExtent())
    st = space.allocState()
    st.setX(start.north_m)
    st.setY(start.east_m)
    st.setYaw(_so2(start.heading_rad))
    gl = space.allocState()
    gl.setX(mission.home_ne[0])
    gl.setY(mission.home_ne[1])
    gl.setYaw(_so2(goal_heading))
    ss.setStartAndGoalStates(st, gl)
    ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    ss.setPlanner(og.BITstar(si) if planner == "BITstar" else og.RRTstar(si))
    # OMPL's limit is wall time (a Python termination callback deadlocks the bindings): keep
    # calling solve, which resumes the same tree, until the CPU budget is spent.
    w0 = time.perf_counter()
    while (left := c0 + budget_s - time.process_time()) > 1e-3:
        ss.solve(max(left, 0.005))
        if time.perf_counter() - w0 > 4 * budget_s + 2:  # starved of CPU: give up honestly
            break
    cpu = time.process_time() - c0
    if not ss.haveExactSolutionPath():
        return math.inf, False, cpu
    path = ss.getSolutionPath()
    length = float(path.length())
    path.interpolate(max(int(length / CHECK_STEP_M), 2))
    pts = np.array([[path.getState(i).getX(), path.getState(i).getY()]
                    for i in range(path.getStateCount())])
    return length, polyline_ok(pts, mission, start), cpu


def have_ompl() -> bool:
    import importlib.util

    return importlib.util.find_spec("ompl") is not None


def run_instance(inst: int, budgets_s: tuple[float, ...],
                 with_ompl: bool = True) -> dict[str, object]:
    """One crossing: its bound, and per planner per budget (length ratio, feasible, cpu)."""
    mission, st = crossing(inst)
    lb, poly = shortest_path(st.ne, mission.home_ne, [z.polygon_ne for z in mission.no_fly],
                             mission.field_ne)
    (a, b) = poly[-2], poly[-1]
    goal_heading = math.atan2(b[1] - a[1], b[0] - a[0]) % (2 * math.pi)
    row: dict[str, object] = {"instance": inst, "bound_m": lb, "zones": len(mission.no_fly)}
    row["ours"] = [(length / lb, ok, cpu) for length, ok, cpu in
                   ours(mission, st, budgets_s, inst)]
    for planner in ("RRTstar", "BITstar") if with_ompl else ():
        res = []
        for budget in budgets_s:
            length, ok, cpu = ompl_plan(mission, st, goal_heading, planner, budget, inst)
            res.append((length / lb, ok, cpu))
        row[planner] = res
    return row


def instance_line(row: dict[str, object]) -> str:
    return (f"  paths instance {row['instance']}: bound {float(row['bound_m']):.0f} m, ours "  # type: ignore[arg-type]
            + " ".join(f"{r:.3f}{'' if ok else '!'}" for r, ok, _ in row["ours"])  # type: ignore[attr-defined]
            + "".join(f", {p} " + " ".join(f"{r:.3f}{'' if ok else '!'}"
                                           for r, ok, _ in row[p])  # type: ignore[attr-defined]
                      for p in ("BITstar", "RRTstar") if p in row))


def result(rows: list[dict[str, object]], budgets_s: tuple[float, ...],
           with_ompl: bool) -> dict[str, object]:
    return {"rows": rows, "budgets_s": budgets_s, "radius_m": RADIUS_M, "ompl": with_ompl}


def run(n_instances: int, budgets_s: tuple[float, ...], log: object = None,
        with_ompl: bool = True) -> dict[str, object]:
    """Per instance: bound, and per planner per budget (length ratio, feasible, cpu)."""
    rows: list[dict[str, object]] = []
    for inst in range(n_instances):
        rows.append(run_instance(inst, budgets_s, with_ompl))
        if callable(log):
            log(instance_line(rows[-1]))
    return result(rows, budgets_s, with_ompl)
