"""Segment geometry: arcs and straights, go-to-goal completion, sampling, point in polygon."""

from __future__ import annotations

import math

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from ecops.paths import PolygonTest, advance, chain, points_in_polygon, turn_then_straight

coord = st.floats(-3000, 3000, allow_nan=False)
angle = st.floats(0, 2 * math.pi, allow_nan=False)


def test_straight_and_quarter_turns() -> None:
    pos, head = advance(np.zeros((1, 2)), np.zeros(1), np.zeros(1), np.array([100.0]))
    assert np.allclose(pos, [[100.0, 0.0]]) and np.allclose(head, 0.0)
    # right quarter turn at r = 50 from heading north: ends 50 north, 50 east, heading east
    pos, head = advance(np.zeros((1, 2)), np.zeros(1), np.array([1 / 50]), np.array([25 * math.pi]))
    assert np.allclose(pos, [[50.0, 50.0]]) and np.allclose(head, math.pi / 2)
    quarter = np.array([25 * math.pi])
    pos, head = advance(np.zeros((1, 2)), np.zeros(1), np.array([-1 / 50]), quarter)
    assert np.allclose(pos, [[50.0, -50.0]]) and np.allclose(head, -math.pi / 2)


@settings(max_examples=200, deadline=None)
@given(coord, coord, angle, coord, coord, st.floats(20, 300))
def test_turn_then_straight_reaches_the_goal(n: float, e: float, h: float, gn: float, ge: float,
                                             r: float) -> None:
    pos = np.array([[n, e]])
    goal = np.array([[gn, ge]])
    k, arc, straight = turn_then_straight(pos, np.array([h]), goal, r)
    assert abs(abs(k[0]) - 1 / r) < 1e-12
    assert 0.0 <= arc[0] <= 2 * math.pi * r + 1e-6 and straight[0] >= 0.0
    p1, h1 = advance(pos, np.array([h]), k, arc)
    p2, _ = advance(p1, h1, np.zeros(1), straight)
    assert np.linalg.norm(p2 - goal) < 1e-5 * max(1.0, float(np.linalg.norm(goal - pos)))


def test_turn_then_straight_picks_the_shorter_side() -> None:
    # goal behind on the right: turning right is shorter
    behind_right = np.array([[-500.0, 300.0]])
    k, _, _ = turn_then_straight(np.zeros((1, 2)), np.zeros(1), behind_right, 60.0)
    assert k[0] > 0
    # goal inside the right turning circle must be reached by turning left
    k, _, _ = turn_then_straight(np.zeros((1, 2)), np.zeros(1), np.array([[10.0, 40.0]]), 60.0)
    assert k[0] < 0


def test_chain_is_continuous_and_samples_lie_on_it() -> None:
    rng = np.random.default_rng(3)
    k = rng.uniform(-1 / 60, 1 / 60, (5, 7)) * (rng.random((5, 7)) < 0.6)
    ln = rng.uniform(0, 300, (5, 7)) * (rng.random((5, 7)) < 0.8)
    segs = chain(np.zeros((5, 2)), rng.uniform(0, 6, 5), k, ln)
    for j in range(6):
        end, head = advance(segs.start_ne[:, j], segs.start_heading[:, j], k[:, j], ln[:, j])
        assert np.allclose(end, segs.start_ne[:, j + 1])
        assert np.allclose(head, segs.start_heading[:, j + 1])
    s = np.linspace(0, segs.total_length.min(), 400)
    pos, _, _ = segs.sample(s)
    steps = np.linalg.norm(np.diff(pos, axis=1), axis=-1)
    assert np.all(steps <= s[1] - s[0] + 1e-6)  # arc length between samples bounds the chord


def test_points_in_polygon_matches_shapely() -> None:
    rng = np.random.default_rng(5)
    pts = rng.uniform(-1200, 1200, (4000, 2))
    polys = [
        Polygon([(0, 0), (1000, 0), (1000, 1000), (500, 300), (0, 1000)]),  # concave
        Polygon([(-800, -800), (-800, 0), (0, 0), (0, -800)]),
        Polygon([(-100, 100), (300, 900), (-900, 500)]),
    ]
    for poly in polys:
        expect = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
        got = points_in_polygon(pts, np.asarray(poly.exterior.coords[:-1]))
        assert np.array_equal(expect, got)


def test_prepared_polygon_test_matches_shapely() -> None:
    rng = np.random.default_rng(6)
    pts = rng.uniform(-1200, 1200, (3000, 2))
    rings = [
        [(0, 0), (1000, 0), (1000, 1000), (500, 300), (0, 1000)],
        [(-800, -800), (-800, 0), (0, 0), (0, -800)],
        [(-800, -800), (0, -800), (0, 0), (-800, 0)],  # other orientation
        [(-1100, -1100), (-1100, 1100), (1100, 1100), (1100, -1100)],  # covers most points
    ]
    for ring in rings:
        poly = Polygon(ring)
        expect = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
        got = PolygonTest(np.asarray(ring, dtype=float)).contains(pts.reshape(30, 100, 2))
        assert np.array_equal(expect, got.ravel())
