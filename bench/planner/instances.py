"""Random planning instances for the benchmark and the quality tests (deterministic per seed).

* `crossing(seed)`: one vehicle crossing a field of convex no-fly polygons to home.
* `tour(seed, n)`: one vehicle, n targets, no obstacles, no windows (sequencing).
"""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import Point, Polygon

from bench.planner.missions import make_mission, no_fly, target
from ecops.mission import NE, Mission
from ecops.planner import VehicleState

HALF_FIELD_M = 2000.0
RADIUS_M = 60.0


def crossing(seed: int, n_obstacles: int | None = None) -> tuple[Mission, VehicleState]:
    """Start ~3.2 km from home on a random bearing, 3-6 obstacles (200-700 m) in between.

    Obstacles keep 2.5 turn radii apart from each other and from start and home, so a flyable
    path close to the visibility-graph bound exists; the start heading is within 60 degrees of
    the bearing to home.
    """
    rng = np.random.default_rng(seed)
    count = int(n_obstacles if n_obstacles is not None else rng.integers(3, 7))
    bearing = rng.uniform(0, 2 * math.pi)
    dist = 0.8 * HALF_FIELD_M
    start = (dist * math.cos(bearing), dist * math.sin(bearing))
    # home is the origin; put the start opposite too so the crossing is long
    start = (start[0] * 1.0, start[1] * 1.0)
    polys: list[Polygon] = []
    clearance = 2.5 * RADIUS_M
    keep_out = [Point(start).buffer(3 * RADIUS_M), Point(0, 0).buffer(3 * RADIUS_M)]
    field = Polygon([(-HALF_FIELD_M, -HALF_FIELD_M), (-HALF_FIELD_M, HALF_FIELD_M),
                     (HALF_FIELD_M, HALF_FIELD_M), (HALF_FIELD_M, -HALF_FIELD_M)])
    inner = field.buffer(-clearance)
    tries = 0
    while len(polys) < count and tries < 2000:
        tries += 1
        f = rng.uniform(0.15, 0.85)
        off = rng.normal(0, 250.0)
        cn = start[0] * (1 - f) - off * math.sin(bearing)
        ce = start[1] * (1 - f) + off * math.cos(bearing)
        w, h = rng.uniform(200, 700, 2)
        ang = rng.uniform(0, math.pi)
        corners = [(-w / 2, -h / 2), (-w / 2, h / 2), (w / 2, h / 2), (w / 2, -h / 2)]
        ca, sa = math.cos(ang), math.sin(ang)
        pts = [(cn + x * ca - y * sa, ce + x * sa + y * ca) for x, y in corners]
        poly = Polygon(pts)
        if not inner.contains(poly):
            continue
        if any(poly.distance(p) < clearance for p in polys):
            continue
        if any(poly.intersects(k) for k in keep_out):
            continue
        polys.append(poly)
    zones = [no_fly(f"o{i + 1}", [(float(x), float(y)) for x, y in p.exterior.coords[:-1]])
             for i, p in enumerate(polys)]
    mission = make_mission(
        field_ne=[(float(x), float(y)) for x, y in field.exterior.coords[:-1]],
        no_fly_zones=zones, start_ne=start, radius_m=RADIUS_M,
        no_fly_margin_m=0.0,  # measured against the exact geometry's shortest path
    )
    home_bearing = math.atan2(-start[1], -start[0])
    heading = home_bearing + rng.uniform(-math.pi / 3, math.pi / 3)
    return mission, VehicleState(start[0], start[1], heading % (2 * math.pi), 0.0, 1.0)


def tour(seed: int, n: int = 8) -> tuple[Mission, VehicleState]:
    """n targets uniform in a 3 km square around home, start at a random point, no obstacles."""
    rng = np.random.default_rng(10_000 + seed)
    pts: list[NE] = [(float(a), float(b)) for a, b in rng.uniform(-1500, 1500, (n, 2))]
    start: NE = (float(rng.uniform(-1500, 1500)), float(rng.uniform(-1500, 1500)))
    mission = make_mission(
        targets=[target(f"t{i + 1}", p) for i, p in enumerate(pts)], start_ne=start,
        radius_m=RADIUS_M,
    )
    return mission, VehicleState(start[0], start[1], float(rng.uniform(0, 2 * math.pi)), 0.0, 1.0)


def optimal_tour_length(points: np.ndarray, start: NE, home: NE) -> float:
    """Exhaustive straight-line optimum of start -> all points -> home (all n! orders at once)."""
    import itertools

    n = len(points)
    perms = np.array(list(itertools.permutations(range(n))), dtype=np.intp)
    return float(tour_lengths(perms, points, start, home).min())


def optimal_flown_tour_length(points: np.ndarray, start: VehicleState, home: NE,
                              radius_m: float) -> float:
    """Exhaustive optimum over all n! orders of the flyable direct tour: from the start state,
    turn at minimum radius toward the next target and fly straight to it, ..., then home."""
    import itertools

    from ecops.paths import advance, turn_then_straight

    n = len(points)
    perms = np.array(list(itertools.permutations(range(n))), dtype=np.intp)
    p = perms.shape[0]
    pos = np.tile(np.array(start.ne, float), (p, 1))
    head = np.full(p, start.heading_rad)
    total = np.zeros(p)
    for leg in range(n + 1):
        goal = points[perms[:, leg]] if leg < n else np.tile(np.array(home, float), (p, 1))
        k, arc, straight = turn_then_straight(pos, head, goal, radius_m)
        pos, head = advance(pos, head, k, arc)
        pos, head = advance(pos, head, np.zeros(p), straight)
        total += arc + straight
    return float(total.min())


def tour_lengths(orders: np.ndarray, points: np.ndarray, start: NE, home: NE) -> np.ndarray:
    seq = points[orders]
    p = orders.shape[0]
    full = np.concatenate([np.tile(np.array(start, float), (p, 1, 1)), seq,
                           np.tile(np.array(home, float), (p, 1, 1))], axis=1)
    return np.asarray(np.linalg.norm(np.diff(full, axis=1), axis=-1).sum(axis=1), dtype=float)
