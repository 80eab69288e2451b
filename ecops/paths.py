"""Path geometry for the planner: chains of straight lines and constant-radius arcs.

A segment is (start position, start heading, signed curvature, length). Curvature 0 is a
straight line; curvature k > 0 turns right (compass heading grows), k < 0 turns left; radius is
1/|k|. Positions are [north_m, east_m], headings compass radians (see `ecops.geo`).

Everything here works on whole populations at once: arrays shaped (P, S) for P candidate paths
of S padded segments (zero-length segments are no-ops), so the planner never loops over
candidates in Python. The go-to-goal completion (`turn_then_straight`) is the shorter of the two
"turn at minimum radius toward the goal, then fly straight at it" paths (Dubins CS curves), which
always exists when the goal is not inside the turning circle on both sides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

TWO_PI = 2.0 * np.pi


def wrap_2pi(angle: FloatArray) -> FloatArray:
    return np.mod(angle, TWO_PI)


def advance(
    pos: FloatArray, heading: FloatArray, curvature: FloatArray, length: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """End state after flying `length` metres at `curvature` from (pos (...,2), heading (...)).

    Uses the chord form (chord = s * sinc(dtheta / 2), direction heading + dtheta / 2), which is
    exact for arcs and straights alike and has no 1/k singularity.
    """
    half = 0.5 * curvature * length
    small = np.abs(half) < 1e-6
    safe = np.where(small, 1.0, half)
    ratio = np.where(small, 1.0 - half * half / 6.0, np.sin(safe) / safe)
    chord = length * ratio
    mid = heading + half
    end = np.empty(pos.shape if pos.shape[:-1] == mid.shape else (*mid.shape, 2))
    end[..., 0] = pos[..., 0] + chord * np.cos(mid)
    end[..., 1] = pos[..., 1] + chord * np.sin(mid)
    return end, heading + 2.0 * half


def turn_then_straight(
    pos: FloatArray, heading: FloatArray, goal: FloatArray, radius_m: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Go-to-goal completion: (signed curvature, arc length, straight length) for each row.

    Of the right-turn and left-turn "arc at `radius_m`, then straight to the goal" paths, the
    shorter feasible one (the goal must lie outside that side's turning circle). At least one side
    is always feasible unless the goal is within 2 r laterally on both sides, which cannot happen.
    """
    best_len = np.full(heading.shape, np.inf)
    best_k = np.zeros(heading.shape)
    best_arc = np.zeros(heading.shape)
    best_straight = np.zeros(heading.shape)
    for sign in (1.0, -1.0):
        # centre of the turning circle: radius r to the right (sign +1) or left of the heading
        centre = pos + (sign * radius_m) * np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        w = goal - centre
        dist2 = np.einsum("...i,...i->...", w, w)
        ok = dist2 >= radius_m * radius_m * (1.0 - 1e-9)
        tangent = np.sqrt(np.maximum(dist2 - radius_m * radius_m, 0.0))
        psi = np.arctan2(w[..., 1], w[..., 0])
        final_heading = psi + sign * np.arctan2(radius_m, tangent)
        turn = wrap_2pi(sign * (final_heading - heading))
        turn = np.where(turn > TWO_PI - 1e-9, 0.0, turn)
        arc = radius_m * turn
        total = np.where(ok, arc + tangent, np.inf)
        better = total < best_len
        best_len = np.where(better, total, best_len)
        best_k = np.where(better, sign / radius_m, best_k)
        best_arc = np.where(better, arc, best_arc)
        best_straight = np.where(better, tangent, best_straight)
    return best_k, best_arc, best_straight


@dataclass(frozen=True, eq=False)
class SegmentArrays:
    """A population of segment chains: every array is (P, S) (positions (P, S, 2))."""

    start_ne: FloatArray
    start_heading: FloatArray
    curvature: FloatArray
    length: FloatArray

    @property
    def cum_start(self) -> FloatArray:
        c = np.cumsum(self.length, axis=1)
        return np.concatenate([np.zeros((c.shape[0], 1)), c[:, :-1]], axis=1)

    @property
    def total_length(self) -> FloatArray:
        return np.asarray(self.length.sum(axis=1), dtype=np.float64)

    def end_state(self) -> tuple[FloatArray, FloatArray]:
        """Final (position (P, 2), heading (P,)) of each chain."""
        last_pos, last_h = advance(
            self.start_ne[:, -1], self.start_heading[:, -1],
            self.curvature[:, -1], self.length[:, -1],
        )
        return last_pos, last_h

    def sample(self, arc_s: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        """Positions (P, Q, 2), headings (P, Q) and segment indices (P, Q) at arc lengths (Q,).

        Arc lengths beyond a chain's end give positions past its last segment's end (callers
        mask them with `arc_s <= total_length`).
        """
        n_paths, n_segs = self.length.shape
        arc_s = np.asarray(arc_s, dtype=np.float64)
        n_q = arc_s.size
        sort = None
        if n_q > 1 and bool(np.any(arc_s[1:] < arc_s[:-1])):
            sort = np.argsort(arc_s, kind="stable")
            arc_s = arc_s[sort]
        cum = self.cum_start
        # Segment of each query: the last one starting at or before it, i.e. (number of
        # segment starts <= the query) - 1, counted per row from where each start falls among
        # the (sorted) queries. Row by row, so a path's samples do not depend on the batch.
        first_q = np.searchsorted(arc_s, cum.ravel(), side="left").reshape(n_paths, n_segs)
        flat_at = (np.arange(n_paths)[:, None] * (n_q + 1) + first_q).ravel()
        marks = np.bincount(flat_at, minlength=n_paths * (n_q + 1)).reshape(n_paths, n_q + 1)
        seg = np.clip(np.cumsum(marks[:, :n_q], axis=1) - 1, 0, n_segs - 1)
        row = np.repeat(np.arange(n_paths), n_q)
        idx = (seg + np.arange(n_paths)[:, None] * n_segs).ravel()
        local = (arc_s[None, :] - np.take_along_axis(cum, seg, axis=1)).ravel()
        if sort is not None:
            inv = np.empty_like(sort)
            inv[sort] = np.arange(n_q)
            back = (np.arange(n_paths)[:, None] * n_q + inv[None, :]).ravel()
            idx, local = idx[back], local[back]
            arc_s = arc_s[inv]
        pos, head = advance(
            self.start_ne.reshape(-1, 2)[idx],
            self.start_heading.ravel()[idx],
            self.curvature.ravel()[idx],
            local,
        )
        return (
            pos.reshape(n_paths, arc_s.size, 2),
            head.reshape(n_paths, arc_s.size),
            (idx - row * n_segs).reshape(n_paths, arc_s.size),
        )


def chain(
    start_ne: FloatArray, start_heading: FloatArray, curvature: FloatArray, length: FloatArray
) -> SegmentArrays:
    """Lay segments (P, S) end to end from start states (P, 2), (P,): the continuity rule."""
    n_paths, n_segs = length.shape
    starts = np.empty((n_paths, n_segs, 2))
    heads = np.empty((n_paths, n_segs))
    pos, head = start_ne, start_heading
    for j in range(n_segs):
        starts[:, j] = pos
        heads[:, j] = head
        pos, head = advance(pos, head, curvature[:, j], length[:, j])
    return SegmentArrays(starts, heads, curvature, length)


def points_in_polygon(points: FloatArray, polygon: FloatArray) -> BoolArray:
    """Even-odd rule: which of `points` (..., 2) lie inside the closed `polygon` (V, 2)."""
    shape = points.shape[:-1]
    pts = points.reshape(-1, 2)
    inside = np.zeros(pts.shape[0], dtype=bool)
    lo = polygon.min(axis=0)
    hi = polygon.max(axis=0)
    px, py = pts[:, 0], pts[:, 1]
    box = (px >= lo[0]) & (px <= hi[0]) & (py >= lo[1]) & (py <= hi[1])
    cand = np.flatnonzero(box)
    if cand.size == 0:
        return inside.reshape(shape)
    x = px[cand]
    y = py[cand]
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    if _is_convex(polygon):
        # inside a convex ring = on the same side of every edge
        sides = [(bx - ax) * (y - ay) - (by - ay) * (x - ax)
                 for (ax, ay), (bx, by) in zip(a, b, strict=True)]
        st = np.stack(sides)
        inside[cand] = np.all(st >= 0, axis=0) | np.all(st <= 0, axis=0)
        return inside.reshape(shape)
    hit = np.zeros(cand.size, dtype=bool)
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        if ay == by:
            continue
        crosses = (ay > y) != (by > y)
        x_cross = ax + (y - ay) * (bx - ax) / (by - ay)
        hit ^= crosses & (x < x_cross)
    inside[cand] = hit
    return inside.reshape(shape)


def _is_convex(polygon: FloatArray) -> bool:
    d1 = np.roll(polygon, -1, axis=0) - polygon
    d2 = np.roll(d1, -1, axis=0)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return bool(np.all(cross >= -1e-9) or np.all(cross <= 1e-9))


class PolygonTest:
    """Point-in-polygon for one ring, prepared once: bounding-box prefilter, then half-planes
    (one matrix product) for a convex ring or the even-odd rule otherwise."""

    def __init__(self, ring: FloatArray):
        self.ring = np.asarray(ring, dtype=float)
        self.lo = self.ring.min(axis=0)
        self.hi = self.ring.max(axis=0)
        self.convex = _is_convex(self.ring)
        a = self.ring
        b = np.roll(self.ring, -1, axis=0)
        normals = np.stack([b[:, 1] - a[:, 1], a[:, 0] - b[:, 0]], axis=1)
        offsets = np.einsum("ij,ij->i", normals, a)
        centre = self.ring.mean(axis=0)
        flip = np.where(normals @ centre - offsets > 0, -1.0, 1.0)
        self.normals = (normals * flip[:, None]).T.copy()  # (2, E): inside <=> p @ N <= off
        self.offsets = offsets * flip

    def contains(self, points: FloatArray) -> BoolArray:
        shape = points.shape[:-1]
        pts = points.reshape(-1, 2)
        px, py = pts[:, 0], pts[:, 1]
        box = (px >= self.lo[0]) & (px <= self.hi[0]) & (py >= self.lo[1]) & (py <= self.hi[1])
        if not self.convex:
            inside = np.zeros(pts.shape[0], dtype=bool)
            cand = np.flatnonzero(box)
            if cand.size:
                inside[cand] = points_in_polygon(pts[cand], self.ring)
            return inside.reshape(shape)
        if box.mean() > 0.5:
            inside = box & np.all(pts @ self.normals <= self.offsets, axis=1)
            return np.asarray(inside.reshape(shape), dtype=bool)
        inside = np.zeros(pts.shape[0], dtype=bool)
        cand = np.flatnonzero(box)
        if cand.size:
            inside[cand] = np.all(pts[cand] @ self.normals <= self.offsets, axis=1)
        return inside.reshape(shape)
