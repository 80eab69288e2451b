"""Planning inside the daemon: runs a planner off the event loop with a CPU budget per tick.

The planner itself lives in `ecops` and is pure; this module only decides how much wall time
each planning tick may use and runs the work in a one-thread executor, so the 1/5/10 Hz timers
never stall behind it. The budget shrinks with the speed-up: a tick that is 200 ms of sim time
is 20 ms of wall time at speed-up 10, and the planner gets `cpu_fraction` of that, so a sped-up
run keeps the same planning per simulated second as far as the CPU allows.

`DirectRoutePlanner` is the stand-in used until (or when) the evolutionary planner is not
available: straight legs from the commit point through the assigned targets to home. It does
not avoid obstacles; it lets the whole daemon fly end to end.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ecops.mission import Mission, VehicleSpec
from ecops.waypoints import Trajectory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanStart:
    """Where a plan starts: the commit point (on-line) or the vehicle itself (off-line)."""

    t_s: float  # mission time (seconds since activation; negative before it)
    ne: tuple[float, float]
    heading_rad: float
    speed_mps: float


class Planner(Protocol):
    def improve(self, start: PlanStart, tasks: Sequence[str], now_s: float,
                budget_s: float) -> Trajectory | None:
        """Spend about `budget_s` of CPU improving the plan; return the best path so far."""
        ...

    def task_value(self, tasks: frozenset[str]) -> float:
        """J_v of doing exactly `tasks` (for the market's prices)."""
        ...


class DirectRoutePlanner:
    """Straight legs through the tasks in the given order, then home, at cruise speed."""

    def __init__(self, mission: Mission, vehicle: VehicleSpec, *, step_m: float = 20.0) -> None:
        self.mission = mission
        self.vehicle = vehicle
        self.step_m = step_m

    def improve(self, start: PlanStart, tasks: Sequence[str], now_s: float,
                budget_s: float) -> Trajectory:
        points = [start.ne]
        for tid in ordered_nearest_first(start.ne, tasks, self.mission):
            target = self.mission.target(tid)
            points.append(target.position_at(max(start.t_s, 0.0)))
        points.append(self.mission.home_ne)
        return route_through(points, start.t_s, self.vehicle.cruise_speed_mps, self.step_m)

    def task_value(self, tasks: frozenset[str]) -> float:
        return float(sum(self.mission.target(t).reward for t in tasks))


def route_through(points: Sequence[tuple[float, float]], t0_s: float, speed_mps: float,
                  step_m: float = 20.0) -> Trajectory:
    """A polyline flown at constant speed, sampled every `step_m`; inner vertices marked."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
    pts = pts[keep]
    if pts.shape[0] == 1:
        return Trajectory.of([t0_s, t0_s + 1.0], np.vstack([pts, pts]))
    legs = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(legs)])
    n = max(2, math.ceil(s[-1] / step_m) + 1)
    ss = np.unique(np.concatenate([np.linspace(0.0, s[-1], n), s]))
    ne = np.stack([np.interp(ss, s, pts[:, 0]), np.interp(ss, s, pts[:, 1])], axis=1)
    # The inner vertices are the targets: discretisation must keep them as waypoints.
    marks = tuple(float(t0_s + x / speed_mps) for x in s[1:-1])
    return Trajectory.of(t0_s + ss / speed_mps, ne, marks)


class PlanningRunner:
    """Runs one planner in a dedicated thread, one job at a time."""

    def __init__(self, planner: Planner, *, speedup: float, cpu_fraction: float) -> None:
        self.planner = planner
        self.speedup = speedup
        self.cpu_fraction = cpu_fraction
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._busy = False
        self.best: Trajectory | None = None
        self.cpu_s = 0.0
        self.steps = 0

    def budget_s(self, period_sim_s: float) -> float:
        return period_sim_s / self.speedup * self.cpu_fraction

    async def step(self, start: PlanStart, tasks: Sequence[str], now_s: float,
                   period_sim_s: float) -> Trajectory | None:
        """One planning tick; skipped (returns the last best) if the previous one still runs."""
        if self._busy:
            return self.best
        self._busy = True
        budget = self.budget_s(period_sim_s)
        loop = asyncio.get_running_loop()
        try:
            result, used = await loop.run_in_executor(
                self._executor, self._run, start, tuple(tasks), now_s, budget)
        finally:
            self._busy = False
        self.cpu_s += used
        self.steps += 1
        if result is not None:
            self.best = result
        return self.best

    def _run(self, start: PlanStart, tasks: tuple[str, ...], now_s: float,
             budget: float) -> tuple[Trajectory | None, float]:
        t0 = time.thread_time()
        result = self.planner.improve(start, tasks, now_s, budget)
        return result, time.thread_time() - t0

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


def ordered_nearest_first(start: tuple[float, float], ids: Sequence[str],
                          mission: Mission) -> tuple[str, ...]:
    """Greedy nearest-neighbour order from `start` (the stand-in planner's sequencing)."""
    left = list(ids)
    here = start
    out: list[str] = []
    while left:
        best = min(left, key=lambda i: _d2(here, mission.target(i).position_ne))
        out.append(best)
        left.remove(best)
        here = mission.target(best).position_ne
    return tuple(out)


def _d2(a: tuple[float, float], b: tuple[float, float]) -> float:
    return (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2
