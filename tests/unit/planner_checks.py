"""Independent geometric checks of a planner `Plan` (shapely + closed-form arc geometry)."""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import LineString, Point, Polygon

from ecops.mission import Mission
from ecops.planner import Plan, Segment


def _segment_points(seg: Segment, step_m: float) -> np.ndarray:
    """Points along a segment from its centre-of-turn description (not the planner's code)."""
    n = max(math.ceil(seg.length_m / step_m), 1)
    s = np.linspace(0.0, seg.length_m, n + 1)
    n0, e0 = seg.start_ne
    h = seg.heading_rad
    if seg.curvature_per_m == 0.0:
        return np.stack([n0 + s * math.cos(h), e0 + s * math.sin(h)], axis=1)
    r = 1.0 / seg.curvature_per_m  # signed
    cn, ce = n0 - r * math.sin(h), e0 + r * math.cos(h)
    a = h + seg.curvature_per_m * s
    return np.stack([cn + r * np.sin(a), ce - r * np.cos(a)], axis=1)


def _segment_end(seg: Segment) -> tuple[tuple[float, float], float]:
    pts = _segment_points(seg, max(seg.length_m, 1.0))
    head = seg.heading_rad + seg.curvature_per_m * seg.length_m
    return (float(pts[-1, 0]), float(pts[-1, 1])), head


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def assert_flyable(plan: Plan, mission: Mission, step_m: float = 2.0) -> None:
    """Continuous in position and heading, no arc tighter than the minimum radius, inside the
    field, outside every no-fly polygon, from the start state to home."""
    vehicle = mission.vehicle(plan.vehicle_id)
    assert plan.feasible
    assert plan.segments, "empty plan"
    first = plan.segments[0]
    assert math.dist(first.start_ne, plan.start.ne) < 1e-6
    assert _angle_diff(first.heading_rad, plan.start.heading_rad) < 1e-6
    for a, b in zip(plan.segments, plan.segments[1:], strict=False):
        end, head = _segment_end(a)
        assert math.dist(end, b.start_ne) < 1e-3, (a, b)
        assert _angle_diff(head, b.heading_rad) < 1e-6, (a, b)
    for seg in plan.segments:
        assert seg.length_m >= 0.0
        assert abs(seg.curvature_per_m) <= 1.0 / vehicle.min_turn_radius_m + 1e-9, seg
    end, _ = _segment_end(plan.segments[-1])
    assert math.dist(end, mission.home_ne) < 1.0, end
    pts = np.concatenate([_segment_points(s, step_m) for s in plan.segments])
    line = LineString(pts)
    assert Polygon(mission.field_ne).contains(line), "leaves the field"
    for zone in mission.no_fly:
        assert not Polygon(zone.polygon_ne).intersects(line), f"enters no-fly zone {zone.id}"
    # the plan's own samples lie on that geometry
    dense = LineString(pts)
    far = max(dense.distance(Point(p)) for p in plan.path_ne[:: max(len(plan.path_ne) // 50, 1)])
    assert far < 0.5, far
