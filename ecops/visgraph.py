"""Visibility graph over (dilated) no-fly polygons, used to seed the planner with detours.

The vertex-to-vertex visibility is computed once, in numpy; each query connects its two end
points and runs Dijkstra on the small dense graph. A segment is visible when it properly crosses
no polygon edge and none of its interior sample points lies inside a polygon or outside the
field. The result is a polyline that ignores the turn radius; the planner turns it into arcs and
straights and lets evolution polish it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ecops.paths import BoolArray, FloatArray, points_in_polygon

_FRACTIONS = np.array([0.25, 0.5, 0.75])


def _orient(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    return np.asarray(
        (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
        - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]),
        dtype=np.float64,
    )


class VisibilityGraph:
    def __init__(self, polygons: Sequence[FloatArray], field: FloatArray | None = None):
        self.polygons = [np.asarray(p, dtype=float) for p in polygons]
        self.field = None if field is None else np.asarray(field, dtype=float)
        edges = [np.stack([p, np.roll(p, -1, axis=0)], axis=1) for p in self.polygons]
        if self.field is not None:
            edges.append(np.stack([self.field, np.roll(self.field, -1, axis=0)], axis=1))
        self.edges = np.concatenate(edges) if edges else np.zeros((0, 2, 2))
        # corners nudged outward so a corner does not count as inside its own polygon
        pushed = []
        for poly in self.polygons:
            out = poly - poly.mean(axis=0)
            pushed.append(poly + 0.5 * out / np.maximum(np.linalg.norm(out, axis=1), 1e-9)[:, None])
        nodes = np.concatenate(pushed) if pushed else np.zeros((0, 2))
        if nodes.size:
            nodes = nodes[self._free(nodes)]
        self.nodes = nodes
        n = len(nodes)
        a = np.repeat(nodes, n, axis=0)
        b = np.tile(nodes, (n, 1))
        vis = self.visible(a, b).reshape(n, n)
        dist = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=-1)
        self.adjacency = np.where(vis, dist, np.inf)
        np.fill_diagonal(self.adjacency, np.inf)

    def _free(self, pts: FloatArray) -> BoolArray:
        ok = np.ones(pts.shape[:-1], dtype=bool)
        for poly in self.polygons:
            ok &= ~points_in_polygon(pts, poly)
        if self.field is not None:
            ok &= points_in_polygon(pts, self.field)
        return ok

    def visible(self, a: FloatArray, b: FloatArray) -> BoolArray:
        """Whether each straight segment a[i] -> b[i] stays clear."""
        if a.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        ok = np.ones(a.shape[0], dtype=bool)
        if self.edges.shape[0]:
            p, q = self.edges[None, :, 0], self.edges[None, :, 1]
            aa, bb = a[:, None, :], b[:, None, :]
            d1 = _orient(aa, bb, p)
            d2 = _orient(aa, bb, q)
            d3 = _orient(p, q, aa)
            d4 = _orient(p, q, bb)
            tol = 1e-9
            proper = (d1 * d2 < -tol) & (d3 * d4 < -tol)
            ok &= ~proper.any(axis=1)
        mids = a[:, None, :] + (b - a)[:, None, :] * _FRACTIONS[None, :, None]
        ok &= self._free(mids).all(axis=1)
        return ok

    def shortest_path(self, start: FloatArray, goal: FloatArray) -> tuple[float, FloatArray]:
        """(length, polyline (m, 2) from start to goal); (inf, [start, goal]) if none."""
        start = np.asarray(start, dtype=float)
        goal = np.asarray(goal, dtype=float)
        direct = self.visible(start[None], goal[None])[0]
        if direct or len(self.nodes) == 0:
            length = float(np.linalg.norm(goal - start)) if direct else np.inf
            return length, np.stack([start, goal])
        n = len(self.nodes)
        from_start = self.visible(np.repeat(start[None], n, axis=0), self.nodes)
        to_goal = self.visible(self.nodes, np.repeat(goal[None], n, axis=0))
        d_start = np.where(from_start, np.linalg.norm(self.nodes - start, axis=1), np.inf)
        d_goal = np.where(to_goal, np.linalg.norm(self.nodes - goal, axis=1), np.inf)
        dist = d_start.copy()
        prev = np.full(n, -1)
        done = np.zeros(n, dtype=bool)
        for _ in range(n):
            cand = np.where(done, np.inf, dist)
            i = int(np.argmin(cand))
            if not np.isfinite(cand[i]):
                break
            done[i] = True
            alt = dist[i] + self.adjacency[i]
            better = (alt < dist) & ~done
            dist = np.where(better, alt, dist)
            prev = np.where(better, i, prev)
        total = dist + d_goal
        last = int(np.argmin(total))
        if not np.isfinite(total[last]):
            return np.inf, np.stack([start, goal])
        chain = [last]
        while prev[chain[-1]] >= 0:
            chain.append(int(prev[chain[-1]]))
        pts = [start, *self.nodes[chain[::-1]], goal]
        return float(total[last]), np.stack(pts)
