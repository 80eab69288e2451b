"""Altitude layers: one holding/cruise/return height per vehicle, pairwise separated.

At mission load every vehicle gets a height above home that it holds at, flies its mission
at, returns at and circles home at (also on the autopilot's own RTL: the same height goes
into its RTL altitude, the way ArduPilot swarms stagger `RTL_ALTITUDE`). Heights are pairwise
at least the standard's `min_vertical_m` apart and inside `[floor_m, ceiling_m]`.

The operator's requested heights change as little as possible, in total metres: the layers
solve

    minimise  sum_i |h_i - r_i|
    subject   h_(k+1) - h_(k) >= V   (vehicles sorted by requested height, ties by index)
              floor <= h_i <= ceiling

Keeping the requested order turns the gaps into an ordering: with `g_k = h_(k) - k V` the
constraints are `g_0 <= g_1 <= ...` and `floor <= g <= ceiling - (n-1) V`, an L1 isotonic
regression of `r_(k) - k V` in a box. An optimal solution takes its values among the (clipped)
data and the two bounds, so a dynamic programme over those few candidates finds it exactly
(O(n^2), n <= 255). Of several optimal solutions the highest is kept (a vehicle climbs away
from its neighbour rather than descend towards the ground): two vehicles asking for 100 m get
100 m and 130 m. Heights already separated and inside the bounds come back unchanged.

Feasible exactly when `(n - 1) * V <= ceiling - floor` (n layers need n - 1 gaps); otherwise the
answer is a `LayerError` naming the vehicles and the room needed and available.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ecops.separation.standard import SeparationStandard

_TOL_M = 1e-9


@dataclass(frozen=True)
class LayerAssignment:
    """Heights above home (m) per vehicle, in the order the vehicles were given."""

    ids: tuple[str, ...]
    requested_m: tuple[float, ...]
    heights_m: tuple[float, ...]
    min_vertical_m: float

    def height_of(self, vehicle_id: str) -> float:
        return self.heights_m[self.ids.index(vehicle_id)]

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.ids, self.heights_m, strict=True))

    @property
    def changed(self) -> tuple[str, ...]:
        """Vehicles whose height is not the one asked for."""
        return tuple(
            v for v, r, h in zip(self.ids, self.requested_m, self.heights_m, strict=True)
            if abs(h - r) > _TOL_M * max(1.0, abs(r))
        )

    def notes(self) -> tuple[str, ...]:
        """One line per changed vehicle, for the operator."""
        out = []
        for v in self.changed:
            i = self.ids.index(v)
            out.append(
                f"vehicle {v!r} holds, flies and returns at {_m(self.heights_m[i])} above home, "
                f"not {_m(self.requested_m[i])}: altitude layers "
                f"{_m(self.min_vertical_m)} apart"
            )
        return tuple(out)


@dataclass(frozen=True)
class LayerError:
    """The vehicles do not fit between floor and ceiling `min_vertical_m` apart."""

    ids: tuple[str, ...]
    needed_m: float  # (n - 1) * V
    available_m: float  # ceiling - floor
    floor_m: float
    ceiling_m: float
    min_vertical_m: float

    @property
    def message(self) -> str:
        names = ", ".join(self.ids)
        return (
            f"cannot give {len(self.ids)} vehicles ({names}) altitudes "
            f"{_m(self.min_vertical_m)} apart between {_m(self.floor_m)} and "
            f"{_m(self.ceiling_m)} above home: they need {_m(self.needed_m)} of height, "
            f"{_m(self.available_m)} is available"
        )

    def __str__(self) -> str:
        return self.message


def _m(x: float) -> str:
    return f"{round(x, 1):g} m"


def assign_layers(
    requested_heights_m: Mapping[str, float],
    standard: SeparationStandard,
    floor_m: float,
    ceiling_m: float,
) -> LayerAssignment | LayerError:
    """Separated heights above home for the vehicles (in roster order: the mapping's order is
    the vehicle index, which breaks ties). Raises ValueError on unusable arguments
    (non-finite numbers, floor above ceiling)."""
    ids = tuple(requested_heights_m)
    req = tuple(float(requested_heights_m[v]) for v in ids)
    for v, r in zip(ids, req, strict=True):
        if not math.isfinite(r):
            raise ValueError(f"vehicle {v!r}: requested height {r!r} is not a finite number")
    if not (math.isfinite(floor_m) and math.isfinite(ceiling_m)):
        raise ValueError(f"altitude limits must be finite: floor {floor_m!r}, "
                         f"ceiling {ceiling_m!r}")
    if floor_m > ceiling_m:
        raise ValueError(f"altitude floor {floor_m:g} m is above the ceiling {ceiling_m:g} m")
    sep = standard.min_vertical_m
    n = len(ids)
    needed = (n - 1) * sep if n else 0.0
    room = ceiling_m - floor_m
    if needed > room + _TOL_M * max(1.0, abs(ceiling_m), abs(floor_m)):
        return LayerError(ids, needed, room, floor_m, ceiling_m, sep)
    if n == 0:
        return LayerAssignment((), (), (), sep)
    order = sorted(range(n), key=lambda i: (req[i], i))
    k = np.arange(n, dtype=np.float64)
    y = np.array([req[i] for i in order]) - k * sep
    lo = floor_m
    hi = max(ceiling_m - needed, lo)
    g = _isotonic_l1_box(y, lo, hi)
    heights = np.empty(n)
    prev = -math.inf
    for rank, i in enumerate(order):
        h = float(g[rank] + rank * sep)
        # g is non-decreasing, so the gaps are >= V up to rounding; keep them exactly so.
        h = max(h, prev + sep)
        heights[i] = h
        prev = h
    # Unchanged where the solution is the request itself (no rounding drift).
    out = tuple(r if abs(h - r) <= _TOL_M * max(1.0, abs(r)) else float(h)
                for r, h in zip(req, heights, strict=True))
    return LayerAssignment(ids, req, out, sep)


def _isotonic_l1_box(y: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Non-decreasing g in [lo, hi] minimising sum |g - y|; the highest of the optimal ones.

    Dynamic programme over candidate values (the clipped data and the bounds): cost[j] after
    k items is the least cost of the first k with g_(k-1) = c_j; the next item's cost at c_j
    is |y_k - c_j| + min over j' <= j (a prefix minimum)."""
    cand = np.unique(np.concatenate([np.clip(y, lo, hi), [lo, hi]]))
    n, m = y.size, cand.size
    cost = np.zeros(m)
    best_prev = np.zeros((n, m), dtype=np.intp)  # argmin over j' <= j, highest on ties
    for k in range(n):
        if k:
            pm, arg = _prefix_min_highest(cost)
            best_prev[k] = arg
            cost = np.abs(y[k] - cand) + pm
        else:
            cost = np.abs(y[k] - cand)
    scale = 1e-12 * (1.0 + float(np.abs(cost).max()))
    j = int(np.flatnonzero(cost <= cost.min() + scale)[-1])
    g = np.empty(n)
    for k in range(n - 1, -1, -1):
        g[k] = cand[j]
        if k:
            j = int(best_prev[k][j])
    return g


def _prefix_min_highest(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prefix minimum of `cost` and, for each j, the highest index j' <= j attaining it."""
    m = cost.size
    pm = np.empty(m)
    arg = np.empty(m, dtype=np.intp)
    best, where = math.inf, 0
    scale = 1e-12 * (1.0 + float(np.abs(cost).max()))
    for j in range(m):
        c = float(cost[j])
        if c <= best + scale:
            if c < best:
                best = c
            where = j
        pm[j] = best
        arg[j] = where
    return pm, arg
