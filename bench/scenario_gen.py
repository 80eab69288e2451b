"""Random scenario documents for tests and benchmarks: always valid, always flyable.

`random_scenario` builds a scenario document (the dict `tomllib` would return for a scenario
file, SPEC 5.2) from an injected `numpy.random.Generator`: a field of a few km, home, airborne
starts, targets, hard no-fly polygons and uncertain threats placed so that nothing covers home,
a start or a target, and so that corridors of at least `clearance_m` separate obstacles from
each other, from the points of interest and from the field edge. `dump_scenario` turns it into
TOML text; `parse_scenario` accepts every document this module makes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.ops import unary_union

from ecops.geo import GeoPoint, LocalFrame
from ecops.mission import ObjectiveWeights
from ecops.scenario import EVENT_KINDS

__all__ = ["DEFAULT_ORIGIN", "random_scenario"]

DEFAULT_ORIGIN = GeoPoint(37.7405, -92.1402, 0.0)
"""Fort Leonard Wood, Missouri: where the paper's flight tests were flown (SPEC 5.2 example)."""

_ATTEMPTS = 400


class _Placer:
    def __init__(self, rng: np.random.Generator, region: BaseGeometry) -> None:
        self.rng = rng
        self.region = region
        minx, miny, maxx, maxy = region.bounds
        self.lo = np.array([minx, miny])
        self.hi = np.array([maxx, maxy])

    def point(
        self, ok: Callable[[Point], bool], what: str, near: tuple[Point, float] | None = None
    ) -> Point:
        for _ in range(_ATTEMPTS):
            if near is None:
                xy = self.rng.uniform(self.lo, self.hi)
            else:
                ang = self.rng.uniform(0.0, 2.0 * math.pi)
                rad = near[1] * math.sqrt(self.rng.uniform())
                xy = np.array([near[0].x + rad * math.cos(ang), near[0].y + rad * math.sin(ang)])
            p = Point(float(xy[0]), float(xy[1]))
            if self.region.contains(p) and ok(p):
                return p
        raise _NoRoom(f"random_scenario: no room for {what}; ask for fewer or a bigger field")


def random_scenario(
    rng: np.random.Generator,
    n_vehicles: int,
    n_targets: int,
    n_nofly: int = 2,
    n_threats: int = 1,
    *,
    n_popups: int = 0,
    n_moving: int = 0,
    windows: bool = False,
    events: Sequence[str] = (),
    field_size_m: tuple[float, float] | None = None,
    clearance_m: float = 300.0,
    origin: GeoPoint | None = None,
    time_limit_s: float | None = None,
    name: str = "random",
) -> dict[str, Any]:
    """A valid scenario document with the given numbers of things.

    `field_size_m` bounds the field's width and height (default 2.5-4 km, grown with the
    number of things to place); `clearance_m` is the smallest corridor
    left between obstacles, the field edge and the points of interest (home, starts, targets).
    `n_popups` of the targets get `appears_at_s > 0`, `n_moving` of them a small velocity (kept
    inside the field for the whole mission); `windows` gives every target a time window;
    `events` lists event kinds to schedule (one each, random vehicle and time). `time_limit_s`
    defaults to enough for one vehicle to fly every target at cruise speed, with margin.
    Raises `ValueError` only when the request cannot fit the field.
    """
    if n_vehicles < 1 or n_targets < 1:
        raise ValueError("random_scenario: need at least one vehicle and one target")
    if min(n_nofly, n_threats, n_popups, n_moving) < 0:
        raise ValueError("random_scenario: counts must be >= 0")
    if n_popups > n_targets or n_moving > n_targets:
        raise ValueError("random_scenario: n_popups and n_moving must be <= n_targets")
    for kind in events:
        if kind not in EVENT_KINDS:
            raise ValueError(f"random_scenario: unknown event kind {kind!r}")
    home = origin if origin is not None else DEFAULT_ORIGIN
    args = (n_vehicles, n_targets, n_nofly, n_threats, n_popups, n_moving, windows,
            tuple(events), clearance_m, home, time_limit_s, name)
    if field_size_m is not None:
        return _build(rng, field_size_m, *args)
    crowd = math.sqrt(max(1.0, (n_vehicles / 2 + n_targets + 2 * (n_nofly + n_threats)) / 8))
    for grow in range(8):  # an unlucky layout: try again in a larger field
        size = 1.15**grow * crowd
        try:
            return _build(rng, (2500.0 * size, 4000.0 * size), *args)
        except _NoRoom:
            continue
    raise _NoRoom("random_scenario: no room even in a larger field; ask for fewer things")


class _NoRoom(ValueError):
    pass


def _build(
    rng: np.random.Generator,
    field_size_m: tuple[float, float],
    n_vehicles: int,
    n_targets: int,
    n_nofly: int,
    n_threats: int,
    n_popups: int,
    n_moving: int,
    windows: bool,
    events: tuple[str, ...],
    clearance_m: float,
    home: GeoPoint,
    time_limit_s: float | None,
    name: str,
) -> dict[str, Any]:
    frame = LocalFrame(home)
    # shapely x = north, y = east throughout (the [north_m, east_m] convention).
    field = _random_field(rng, field_size_m, clearance_m)
    inner = field.buffer(-clearance_m)
    home_pt = Point(0.0, 0.0)

    speeds = rng.uniform(15.0, 22.0, n_vehicles).round(1)
    radii = rng.uniform(50.0, 80.0, n_vehicles).round(0)

    placer = _Placer(rng, inner)
    starts: list[Point] = []
    for i in range(n_vehicles):
        spacing = 2.0 * float(radii[i]) + 20.0
        def start_ok(p: Point, sp: float = spacing) -> bool:
            return all(p.distance(q) >= sp for q in starts)

        starts.append(placer.point(
            start_ok,
            f"the start of vehicle {i + 1}",
            near=(home_pt, 400.0 + 150.0 * n_vehicles),
        ))

    targets: list[Point] = []
    for i in range(n_targets):
        def target_ok(p: Point) -> bool:
            return p.distance(home_pt) >= clearance_m and all(
                p.distance(q) >= 150.0 for q in (*starts, *targets)
            )

        targets.append(placer.point(
            target_ok,
            f"target {i + 1}",
        ))

    cruise = float(speeds.min())
    if time_limit_s is None:
        tour = _nearest_neighbour_tour_m(home_pt, targets)
        time_limit_s = float(60.0 * math.ceil((1.5 * tour / cruise + 180.0) / 60.0))
    horizon = time_limit_s
    endurance = rng.uniform(max(1800.0, 1.2 * time_limit_s), max(3600.0, 2.0 * time_limit_s),
                            n_vehicles).round(0)

    popups = set(rng.choice(n_targets, size=n_popups, replace=False).tolist())
    moving = set(rng.choice(n_targets, size=n_moving, replace=False).tolist())
    velocities: list[tuple[float, float]] = []
    tracks: list[BaseGeometry] = []
    for i, p in enumerate(targets):
        vel = (0.0, 0.0)
        track: BaseGeometry = p
        if i in moving:
            for attempt in range(40):  # slower and slower until it stays in the field
                heading = rng.uniform(0.0, 2.0 * math.pi)
                speed = rng.uniform(0.5, 3.0) * (1.0 - attempt / 50.0)
                v = (round(speed * math.cos(heading), 3), round(speed * math.sin(heading), 3))
                line = LineString([p, (p.x + v[0] * horizon, p.y + v[1] * horizon)])
                if inner.contains(line):
                    vel, track = v, line
                    break
        velocities.append(vel)
        tracks.append(track)

    keep_out = unary_union([home_pt, *starts, *tracks]).buffer(clearance_m)
    obstacle_region = inner
    placed: list[BaseGeometry] = []

    def room_for(shape: BaseGeometry) -> bool:
        return (
            obstacle_region.contains(shape)
            and not shape.intersects(keep_out)
            and all(shape.distance(o) >= clearance_m for o in placed)
        )

    no_fly: list[Polygon] = []
    for i in range(n_nofly):
        poly = _place(rng, placer, room_for, f"no-fly area {i + 1}",
                      lambda c, s: _random_convex(rng, c, s), (150.0, 600.0)).shape
        assert isinstance(poly, Polygon)
        no_fly.append(poly)
        placed.append(poly)

    threats: list[tuple[Point, float, float]] = []
    for i in range(n_threats):
        # Radius + 2 sigma is what must stay clear of home, the starts and the targets.
        sigma_frac = float(rng.uniform(0.0, 0.4))
        def disc(c: Point, size: float, f: float = sigma_frac) -> BaseGeometry:
            return c.buffer(size / 2.0 * (1.0 + 2.0 * f))

        shape = _place(rng, placer, room_for, f"threat {i + 1}", disc, (150.0, 500.0))
        centre, size = shape.centre, shape.size
        radius = round(size / 2.0, 1)
        threats.append((centre, radius, round(radius * sigma_frac, 1)))
        placed.append(shape.shape)

    def geo(p: tuple[float, float]) -> tuple[float, float]:
        lat, lon = frame.to_geo([p[0], p[1]])
        return round(float(lat), 7), round(float(lon), 7)

    def ring(poly: Polygon) -> list[list[float]]:
        return [list(geo(xy)) for xy in list(poly.exterior.coords)[:-1]]

    doc: dict[str, Any] = {
        "name": name,
        "description": (
            f"random: {n_vehicles} vehicle(s), {n_targets} target(s), {n_nofly} no-fly "
            f"area(s), {n_threats} threat(s)"
        ),
        "time_limit_s": time_limit_s,
        "visit_radius_m": 50.0,
        "home": {"lat": home.lat, "lon": home.lon, "alt_m": home.alt_m},
        "field": {"polygon": ring(field)},
        "objective": _objective_table(),
        "vehicles": [],
        "targets": [],
        "obstacles": [],
    }
    for i, p in enumerate(starts):
        lat, lon = geo((p.x, p.y))
        doc["vehicles"].append({
            "id": f"uav{i + 1}",
            "start": {"lat": lat, "lon": lon, "alt_m": home.alt_m + 100.0 + 25.0 * i},
            "cruise_speed_mps": float(speeds[i]),
            "min_turn_radius_m": float(radii[i]),
            "endurance_s": float(endurance[i]),
        })
    for i, p in enumerate(targets):
        lat, lon = geo((p.x, p.y))
        t: dict[str, Any] = {
            "id": f"t{i + 1}", "lat": lat, "lon": lon,
            "reward": float(rng.integers(5, 21) * 10),
        }
        if windows:
            w0 = float(rng.uniform(0.0, 0.3) * time_limit_s)
            w1 = float(w0 + rng.uniform(0.4, 0.7) * time_limit_s)
            t["window_s"] = [round(w0, 1), round(w1, 1)]
        if velocities[i] != (0.0, 0.0):
            t["velocity_mps"] = list(velocities[i])
        if i in popups:
            t["appears_at_s"] = round(float(rng.uniform(30.0, 0.4 * time_limit_s)), 1)
        doc["targets"].append(t)
    for i, poly in enumerate(no_fly):
        doc["obstacles"].append({"id": f"nf{i + 1}", "polygon": ring(poly)})
    for i, (c, radius, sigma) in enumerate(threats):
        lat, lon = geo((c.x, c.y))
        doc["obstacles"].append({
            "id": f"th{i + 1}", "center": {"lat": lat, "lon": lon}, "radius_m": radius,
            "sigma_m": sigma, "lethality": round(float(rng.uniform(0.2, 0.9)), 2),
        })
    if events:
        doc["events"] = [_random_event(rng, kind, n_vehicles, time_limit_s) for kind in events]
    return doc


def _objective_table() -> dict[str, float]:
    w = ObjectiveWeights()
    return {
        "vehicle_value": w.vehicle_value,
        "fuel_value": w.fuel_value,
        "loss_scale": w.loss_scale,
        "out_of_window_fraction": w.out_of_window_fraction,
    }


def _random_event(
    rng: np.random.Generator, kind: str, n_vehicles: int, time_limit_s: float
) -> dict[str, Any]:
    spec = EVENT_KINDS[kind]
    event: dict[str, Any] = {
        "at_s": round(float(rng.uniform(0.2, 0.6) * time_limit_s), 1),
        "kind": kind,
    }
    if spec.vehicle != "forbidden":
        event["vehicle"] = f"uav{int(rng.integers(n_vehicles)) + 1}"
    if spec.duration == "required":
        event["duration_s"] = round(float(rng.uniform(5.0, 30.0)), 1)
    if kind == "target_turn":  # the first target stops: its truth stays inside the field
        event |= {"target": "t1", "velocity_mps": [0.0, 0.0]}
    return event


def _random_field(
    rng: np.random.Generator, size_m: tuple[float, float], clearance_m: float
) -> Polygon:
    """A star-shaped polygon of 5-8 vertices around a centre offset from home (the origin)."""
    lo, hi = size_m
    for _ in range(_ATTEMPTS):
        half = rng.uniform(lo, hi, 2) / 2.0
        rot = rng.uniform(0.0, math.pi)
        k = int(rng.integers(5, 9))
        angles = (np.arange(k) + rng.uniform(-0.25, 0.25, k)) * (2.0 * math.pi / k)
        scale = rng.uniform(0.85, 1.0, k)
        x = half[0] * scale * np.cos(angles)
        y = half[1] * scale * np.sin(angles)
        c, s = math.cos(rot), math.sin(rot)
        centre = rng.uniform(-0.25, 0.25, 2) * half
        pts = np.stack([c * x - s * y, s * x + c * y], axis=1) + centre
        field = Polygon(pts.round(1))
        # Home needs room to be circled over, inside the corridor margin.
        if field.is_valid and field.exterior.distance(Point(0.0, 0.0)) > 2.0 * clearance_m:
            return field
    raise _NoRoom("random_scenario: field_size_m too small for the clearance")


def _random_convex(rng: np.random.Generator, centre: Point, size_m: float) -> Polygon:
    """Convex hull of 5-8 points in an ellipse of about `size_m` across."""
    k = int(rng.integers(5, 9))
    ang = rng.uniform(0.0, 2.0 * math.pi, k)
    aspect = rng.uniform(0.5, 1.0)
    rot = rng.uniform(0.0, math.pi)
    rad = size_m / 2.0 * np.sqrt(rng.uniform(0.5, 1.0, k))
    x, y = rad * np.cos(ang), aspect * rad * np.sin(ang)
    c, s = math.cos(rot), math.sin(rot)
    pts = np.stack([c * x - s * y + centre.x, s * x + c * y + centre.y], axis=1)
    hull = Polygon(pts).convex_hull
    if not isinstance(hull, Polygon) or hull.area < 0.05 * size_m * size_m:
        hull = centre.buffer(size_m / 3.0, quad_segs=2)  # an octagon: never degenerate
    return Polygon(np.asarray(hull.exterior.coords).round(1))


class _Placed:
    def __init__(self, shape: BaseGeometry, centre: Point, size: float) -> None:
        self.shape, self.centre, self.size = shape, centre, size


def _place(
    rng: np.random.Generator,
    placer: _Placer,
    room_for: Callable[[BaseGeometry], bool],
    what: str,
    make: Callable[[Point, float], BaseGeometry],
    size_range: tuple[float, float],
) -> _Placed:
    lo, hi = size_range
    for attempt in range(_ATTEMPTS):
        shrink = 1.0 - 0.75 * attempt / _ATTEMPTS  # smaller and smaller when space is tight
        size = float(rng.uniform(lo, hi)) * shrink
        xy = rng.uniform(placer.lo, placer.hi)
        centre = Point(float(xy[0]), float(xy[1]))
        shape = make(centre, size)
        if room_for(shape):
            return _Placed(shape, centre, size)
    raise _NoRoom(f"random_scenario: no room for {what}; ask for fewer or a bigger field")


def _nearest_neighbour_tour_m(home: Point, points: Sequence[Point]) -> float:
    left = list(points)
    here, total = home, 0.0
    while left:
        nxt = min(left, key=here.distance)
        total += here.distance(nxt)
        left.remove(nxt)
        here = nxt
    return float(total + here.distance(home))
