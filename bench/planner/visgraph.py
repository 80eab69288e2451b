"""Visibility-graph shortest path around polygons: the lower bound the planner is measured by.

It ignores the turn radius (a path may turn on the spot at a polygon corner), so no flyable
path is shorter. Nodes are the start, the goal and every obstacle vertex; an edge is kept when
the straight line between its ends stays inside the field and meets no obstacle except along its
boundary. Dijkstra on that graph gives the length.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence

from shapely.geometry import LineString, Point, Polygon
from shapely.prepared import prep

from ecops.mission import NE


def shortest_path(
    start: NE, goal: NE, obstacles: Sequence[Sequence[NE]], field: Sequence[NE] | None = None
) -> tuple[float, list[NE]]:
    """(length, polyline) of the shortest start -> goal path avoiding the obstacles' interiors."""
    polys = [Polygon(o) for o in obstacles]
    interiors = [prep(p.buffer(-1e-6)) for p in polys]
    field_poly = prep(Polygon(field).buffer(1e-6)) if field is not None else None
    nodes: list[NE] = [start, goal]
    for p in polys:
        nodes.extend((float(x), float(y)) for x, y in p.exterior.coords[:-1])
    if field_poly is not None:
        nodes = [n for i, n in enumerate(nodes) if i < 2 or field_poly.contains(Point(n))]

    def visible(a: NE, b: NE) -> bool:
        line = LineString([a, b])
        if field_poly is not None and not field_poly.contains(line):
            return False
        return not any(inner.intersects(line) for inner in interiors)

    n = len(nodes)
    dist = [math.inf] * n
    prev = [-1] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    done = [False] * n
    while heap:
        d, i = heapq.heappop(heap)
        if done[i]:
            continue
        done[i] = True
        if i == 1:
            break
        for j in range(n):
            if done[j] or j == i:
                continue
            step = math.dist(nodes[i], nodes[j])
            if d + step < dist[j] and visible(nodes[i], nodes[j]):
                dist[j] = d + step
                prev[j] = i
                heapq.heappush(heap, (dist[j], j))
    path: list[NE] = []
    k = 1
    while k != -1 and dist[1] < math.inf:
        path.append(nodes[k])
        k = prev[k]
    return dist[1], path[::-1]
