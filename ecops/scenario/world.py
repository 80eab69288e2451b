"""Geometry checks in the mission's local frame: polygons, and a target against the field,
the no-fly areas and the time limit (`target_from_document`, for pop-ups too)."""

from __future__ import annotations

from collections.abc import Mapping, Set
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Final

import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.ops import unary_union

from ecops.geo import GeoPoint, LocalFrame
from ecops.mission import (
    NE,
    Mission,
    NoFlyZone,
    Target,
)
from ecops.scenario.reader import Reader, scenario_error
from ecops.toml_input import TomlInputError, check_document

_TARGET_KEYS: Final = (
    "id", "lat", "lon", "reward", "window_s", "velocity_mps", "appears_at_s",
)


@dataclass
class Poly:
    geo: tuple[GeoPoint, ...]
    ne: tuple[NE, ...]
    shape: Polygon



def ne_of(frame: LocalFrame, p: GeoPoint) -> NE:
    arr = frame.point(p)
    return (float(arr[0]), float(arr[1]))


def read_polygon(r: Reader, frame: LocalFrame, value: object, key: str) -> Poly:
    items = r.array(value, key)
    pts: list[GeoPoint] = []
    for j, item in enumerate(items):
        lat, lon = r.vec2(item, f"{key}[{j}]")
        pts.append(GeoPoint(r.lat(lat, f"{key}[{j}][0]"), r.lon(lon, f"{key}[{j}][1]")))
    if len(pts) >= 2 and pts[0] == pts[-1]:
        pts.pop()  # an explicitly closed ring is fine
    if len(pts) < 3:
        r.fail(key, value, f"a polygon needs at least 3 distinct vertices, has {len(pts)}")
    for j in range(len(pts)):
        if pts[j] == pts[(j + 1) % len(pts)]:
            r.fail(f"{key}[{j}]", value[j], "repeats the next vertex")  # type: ignore[index]
    ne_arr = frame.to_local([p.lat for p in pts], [p.lon for p in pts])
    ne = tuple((float(n), float(e)) for n, e in ne_arr)
    # shapely x/y = north/east: handedness does not matter for these checks.
    shape = Polygon(ne)
    if not shape.exterior.is_simple:
        r.fail(key, value, "polygon edges cross each other (not a simple polygon)")
    if shape.area < 1.0:
        r.fail(key, value, f"polygon has zero area ({shape.area:.2g} m^2)")
    if not shape.is_valid:
        r.fail(key, value, f"invalid polygon: {shapely.is_valid_reason(shape)}")
    return Poly(tuple(pts), ne, shape)


@dataclass(frozen=True)
class World:
    """What a target is checked against: the field, the no-fly areas, the time limit."""

    frame: LocalFrame
    field_shape: Polygon
    no_fly: tuple[NoFlyZone, ...]
    no_fly_shapes: tuple[Polygon, ...]
    no_fly_labels: tuple[str, ...]
    time_limit_s: float
    no_fly_margin_m: float = 0.0
    visit_radius_m: float = 0.0

    @cached_property
    def reachable(self) -> BaseGeometry:
        """The part of the field a vehicle can reach from home without entering a no-fly area."""
        free = self.field_shape
        if self.no_fly_shapes:
            free = self.field_shape.difference(unary_union(self.no_fly_shapes))
        home = Point(0.0, 0.0)
        parts = getattr(free, "geoms", [free])
        return next((g for g in parts if g.covers(home)), free)

    @classmethod
    def of(cls, mission: Mission) -> World:
        shapes = tuple(Polygon(z.polygon_ne) for z in mission.no_fly)
        return cls(mission.frame, Polygon(mission.field_ne), mission.no_fly, shapes,
                   tuple(repr(z.id) for z in mission.no_fly), mission.time_limit_s,
                   mission.no_fly_margin_m, mission.visit_radius_m)


def read_target(
    r: Reader, world: World, raw: object, path: str, taken_ids: Set[str]
) -> Target:
    tt = r.table(raw, path)
    r.keys(tt, path, _TARGET_KEYS)
    tid = r.ident(r.get(tt, path, "id"), f"{path}.id")
    if tid in taken_ids:
        r.fail(f"{path}.id", tid, "duplicate target id")
    pos = GeoPoint(
        r.lat(r.get(tt, path, "lat"), f"{path}.lat"),
        r.lon(r.get(tt, path, "lon"), f"{path}.lon"),
    )
    reward = r.bounded(r.get(tt, path, "reward"), f"{path}.reward", "targets.reward")
    window: tuple[float, float] | None = None
    if "window_s" in tt:
        w0, w1 = r.vec2(tt["window_s"], f"{path}.window_s")
        if w0 < 0.0:
            r.fail(f"{path}.window_s", tt["window_s"], "window cannot open before t = 0")
        if w0 > w1:
            r.fail(f"{path}.window_s", tt["window_s"], "window opens after it closes")
        for j, w in enumerate((w0, w1)):
            r.bounded(w, f"{path}.window_s[{j}]", "targets.window_s[]")
        window = (w0, w1)
    velocity = (0.0, 0.0)
    if "velocity_mps" in tt:
        velocity = r.velocity(tt["velocity_mps"], f"{path}.velocity_mps")
    appears = 0.0
    if "appears_at_s" in tt:
        appears = r.bounded(tt["appears_at_s"], f"{path}.appears_at_s", "targets.appears_at_s")
        if appears > world.time_limit_s:
            r.fail(f"{path}.appears_at_s", tt["appears_at_s"],
                   f"pop-up after the time limit ({world.time_limit_s:g} s)")
    t = Target(tid, pos, ne_of(world.frame, pos), reward, window, velocity, appears)

    val = {"lat": t.position.lat, "lon": t.position.lon}
    kind = "pop-up target" if t.is_popup else "target"
    p = Point(*t.position_ne)
    if not world.field_shape.covers(p):
        r.fail(path, val, f"{kind} {t.id!r} is outside the field")
    for shape, label in zip(world.no_fly_shapes, world.no_fly_labels, strict=True):
        if shape.covers(p):
            r.fail(path, val, f"{kind} {t.id!r} is inside no-fly area {label}")
    if not world.reachable.covers(p):
        r.fail(path, val, f"{kind} {t.id!r} is walled off from home by no-fly areas")
    # The planner keeps no_fly_margin_m clear and visits from visit_radius_m away: a target
    # nearer an edge than that can never be visited by a plan it accepts.
    room = world.no_fly_margin_m - world.visit_radius_m
    edges = [(world.field_shape.exterior.distance(p), "the field edge")]
    edges += [(shape.distance(p), f"no-fly area {label}")
              for shape, label in zip(world.no_fly_shapes, world.no_fly_labels, strict=True)]
    for gap, what in edges:
        if gap < room:
            r.fail(path, val, f"{kind} {t.id!r} is {gap:.0f} m from {what}; with "
                   f"no_fly_margin_m = {world.no_fly_margin_m:g} and visit_radius_m = "
                   f"{world.visit_radius_m:g} no plan can reach it")
    if t.velocity_mps != (0.0, 0.0):
        # A moving target must stay in the field while it can still be visited.
        horizon = world.time_limit_s
        if t.window_s is not None:
            horizon = min(t.window_s[1], horizon)
        end = Point(*t.position_at(horizon))
        track = LineString([p, end]) if not end.equals(p) else p
        if not world.field_shape.covers(track):
            r.fail(f"{path}.velocity_mps", tt["velocity_mps"],
                   f"{kind} {t.id!r} leaves the field before t = {horizon:g} s")
    return t


def target_from_document(
    mission: Mission,
    table: Mapping[str, Any],
    source: str = "<command line>",
    key: str = "target",
) -> Target:
    """Validate one new target (a `[[targets]]` table) against `mission`'s world.

    For pop-up targets added while the mission runs (`groundstation target add`): the same
    checks as in a scenario file, and its id must not be taken. Raises `ScenarioError`.
    """
    world = World.of(mission)
    if isinstance(table, Mapping):
        try:
            check_document(table)
        except TomlInputError as exc:
            raise scenario_error(source, exc) from None
    return read_target(Reader(source), world, table, key, {t.id for t in mission.targets})

