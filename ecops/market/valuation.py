"""What a task bundle is worth to one vehicle: the `TaskValuer` protocol and `TourValuer`.

Agents price bids with `value_of(tasks)`: the vehicle's objective J_v (SPEC 2.4, eq. 12) if it
owned exactly `tasks`. The evolutionary planner (`ecops.planner.VehiclePlanner`) implements
this protocol for the real world with obstacles and windows. `TourValuer` is the exact answer
for an obstacle-free, window-free world: J_v = sum of rewards - fuel_value * fuel fraction of
the shortest straight-line tour start -> tasks -> home (exact Held-Karp DP up to
`EXACT_MAX_TASKS` tasks, cheapest insertion + 2-opt above).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol, runtime_checkable

import numpy as np

from ecops.geo import FloatArray
from ecops.mission import NE, Mission, Target

EXACT_MAX_TASKS = 9


@runtime_checkable
class TaskValuer(Protocol):
    """The vehicle agent's view of its planner."""

    def value_of(self, task_ids: frozenset[str]) -> float:
        """Best known J_v if this vehicle owned exactly `task_ids` (all known targets)."""
        ...

    def update_target(self, target: Target) -> None:
        """A target became known or changed."""
        ...

    def remove_target(self, target_id: str) -> None:
        """A target was completed or withdrawn."""
        ...

    def set_tasks(self, task_ids: frozenset[str]) -> None:
        """The tasks this vehicle now owns (what its planner should plan for)."""
        ...


@runtime_checkable
class ScreeningValuer(TaskValuer, Protocol):
    """A valuer that can also rank candidates cheaply before valuing the best few exactly."""

    def insertion_gains(self, candidates: Iterable[str]) -> dict[str, float]:
        """Estimated marginal value of adding each candidate to the tasks it plans for now
        (for ranking only; never a price)."""
        ...

    def removal_losses(self, bundles: Iterable[frozenset[str]]) -> list[float]:
        """Estimated value lost by giving up each bundle of its own tasks (for ranking)."""
        ...


class TourValuer:
    """Exact J_v for straight-line flight with no obstacles and no time windows."""

    def __init__(
        self,
        start_ne: NE,
        home_ne: NE,
        speed_mps: float,
        endurance_s: float,
        fuel_value: float,
        vehicle_value: float = 0.0,
    ) -> None:
        self._start = np.asarray(start_ne, float)
        self._home = np.asarray(home_ne, float)
        self._range_m = speed_mps * endurance_s
        self._fuel_value = fuel_value
        self._vehicle_value = vehicle_value
        self._targets: dict[str, Target] = {}
        self._owned: frozenset[str] = frozenset()
        self._cache: dict[frozenset[str], tuple[float, tuple[str, ...]]] = {}

    @classmethod
    def for_vehicle(cls, mission: Mission, vehicle_id: str) -> TourValuer:
        v = mission.vehicle(vehicle_id)
        return cls(
            v.start_ne,
            mission.home_ne,
            v.cruise_speed_mps,
            v.endurance_s,
            mission.objective.fuel_value,
            mission.objective.vehicle_value,
        )

    # --- TaskValuer ----------------------------------------------------------------------
    def value_of(self, task_ids: frozenset[str]) -> float:
        ids = frozenset(t for t in task_ids if t in self._targets)
        length, _ = self._tour(ids)
        reward = sum(self._targets[t].reward for t in ids)
        fuel = length / self._range_m
        lost = self._vehicle_value if fuel > 1.0 else 0.0  # out of fuel before home
        return float(reward - self._fuel_value * fuel - lost)

    def update_target(self, target: Target) -> None:
        self._targets[target.id] = target
        self._cache.clear()

    def remove_target(self, target_id: str) -> None:
        if self._targets.pop(target_id, None) is not None:
            self._cache.clear()
        self._owned = self._owned - {target_id}

    def set_tasks(self, task_ids: frozenset[str]) -> None:
        self._owned = frozenset(task_ids)

    # --- kinematics / previews -----------------------------------------------------------
    @property
    def owned(self) -> frozenset[str]:
        return self._owned

    def set_start(self, start_ne: NE) -> None:
        """The vehicle moved: tours now start here."""
        self._start = np.asarray(start_ne, float)
        self._cache.clear()

    def route(self, task_ids: Iterable[str] | None = None) -> tuple[tuple[str, ...], FloatArray]:
        """Visiting order and polyline start -> tasks -> home for `task_ids` (default: owned)."""
        ids = frozenset(self._owned if task_ids is None else task_ids) & frozenset(self._targets)
        _, order = self._tour(ids)
        pts = [self._start, *(np.asarray(self._targets[t].position_ne) for t in order)]
        return order, np.vstack([*pts, self._home])

    # --- tours ---------------------------------------------------------------------------
    def _tour(self, ids: frozenset[str]) -> tuple[float, tuple[str, ...]]:
        hit = self._cache.get(ids)
        if hit is None:
            names = sorted(ids)
            if not names:
                hit = (float(np.linalg.norm(self._home - self._start)), ())
            else:
                pts = np.array([self._targets[t].position_ne for t in names], float)
                solve = _held_karp if len(names) <= EXACT_MAX_TASKS else _insertion_2opt
                length, perm = solve(self._start, pts, self._home)
                hit = (length, tuple(names[i] for i in perm))
            self._cache[ids] = hit
        return hit


def _held_karp(start: FloatArray, pts: FloatArray, home: FloatArray) -> tuple[float, list[int]]:
    """Shortest open path start -> all pts (any order) -> home, exactly."""
    n = len(pts)
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    d_start = np.linalg.norm(pts - start, axis=-1)
    d_home = np.linalg.norm(pts - home, axis=-1)
    full = (1 << n) - 1
    cost = np.full((1 << n, n), np.inf)
    parent = np.full((1 << n, n), -1, dtype=np.int64)
    for j in range(n):
        cost[1 << j, j] = d_start[j]
    bits = np.array([1 << j for j in range(n)])
    for mask in range(1, full + 1):
        row = cost[mask]
        if not np.isfinite(row).any():
            continue
        outside = (mask & bits) == 0
        if not outside.any():
            continue
        # extend every end point j of `mask` to every k outside it
        cand = row[:, None] + d  # (j, k)
        best_j = np.argmin(cand, axis=0)
        best = cand[best_j, np.arange(n)]
        for k in np.flatnonzero(outside):
            nm = mask | (1 << k)
            if best[k] < cost[nm, k]:
                cost[nm, k] = best[k]
                parent[nm, k] = best_j[k]
    total = cost[full] + d_home
    end = int(np.argmin(total))
    order: list[int] = []
    mask, j = full, end
    while j >= 0:
        order.append(j)
        pj = int(parent[mask, j])
        mask &= ~(1 << j)
        j = pj
    return float(total[end]), order[::-1]


def _path_len(start: FloatArray, pts: FloatArray, home: FloatArray, order: list[int]) -> float:
    seq = np.vstack([start, pts[order], home])
    return float(np.linalg.norm(np.diff(seq, axis=0), axis=-1).sum())


def _insertion_2opt(
    start: FloatArray, pts: FloatArray, home: FloatArray
) -> tuple[float, list[int]]:
    """Cheapest insertion, then 2-opt until no improving reversal (large bundles)."""
    n = len(pts)
    nodes = np.vstack([start, pts, home])  # 0 = start, 1..n = pts, n+1 = home
    d = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=-1)
    tour = [0, n + 1]
    left = list(range(1, n + 1))
    while left:
        best: tuple[float, int, int] | None = None
        for k in left:
            ia = np.array(tour[:-1])
            ib = np.array(tour[1:])
            inc = d[ia, k] + d[k, ib] - d[ia, ib]
            i = int(np.argmin(inc))
            if best is None or inc[i] < best[0]:
                best = (float(inc[i]), k, i + 1)
        assert best is not None
        _, k, pos = best
        tour.insert(pos, k)
        left.remove(k)
    improved = True
    while improved:
        improved = False
        for i in range(1, len(tour) - 2):
            for j in range(i + 1, len(tour) - 1):
                a, b, c, e = tour[i - 1], tour[i], tour[j], tour[j + 1]
                if d[a, c] + d[b, e] < d[a, b] + d[c, e] - 1e-9:
                    tour[i : j + 1] = tour[i : j + 1][::-1]
                    improved = True
    order = [k - 1 for k in tour[1:-1]]
    return _path_len(start, pts, home, order), order
