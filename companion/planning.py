"""Planning inside the daemon: the evolutionary planner, off the event loop, on a CPU budget.

`ecops.planner.VehiclePlanner` (pure) does the thinking. It is also the market's valuer, and it
is not thread-safe, so it lives on one worker thread (`Worker`) together with the market node
(`companion.coordination`): every call into either runs there, one at a time, and the asyncio
loop only awaits the results, so the 1/5/10 Hz timers never stall behind planning.

The budget per planning tick shrinks with the speed-up: a 1 s (sim) tick at speed-up 10 is
0.1 s of wall time, and the planner gets `cpu_fraction` of that (at least one generation), so a
sped-up run keeps the same planning per simulated second as far as the CPU allows. Generations
are run in small batches, each its own worker job, so market work queued meanwhile (value
queries for bids) waits for one batch at most.

Times: the planner works in *mission time* (seconds since activation, what target windows are
relative to); the daemon converts to its own clock at the edge (`to_trajectory`). The peers'
committed plans handed to `tick` (`peers`) are in mission time too: the activation is one
event for the team, the daemons' clocks are not shared.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ecops.market.planner_valuer import PlannerValuer
from ecops.mission import Mission, Target
from ecops.planner import Plan, PlannerConfig, VehiclePlanner, VehicleState
from ecops.separation.tracks import TimedPath
from ecops.waypoints import Trajectory

log = logging.getLogger(__name__)

T = TypeVar("T")


DEPART_CALLS = 4  # worker calls a departure's evolution is cut into (see PlanningRunner.tick)
# Mission seconds a departure may spend evolving before the vehicle is sent on its way: the
# off-line population has evolved all through the hold already, and every second spent here
# the vehicle circles (at a SITL speed-up of 10, a 1.5 s wall departure was 15 s of loiter).
DEPART_BUDGET_SIM_S = 5.0
# A plan that has not improved for IDLE_AFTER_TICKS ticks with nothing it depends on changed
# has converged: ticks then evolve only every 2nd, 4th, ... up to every IDLE_MAX_BACKOFF-th
# (a holding daemon spent its whole planning budget every tick, 56 % of a core). A change
# (tasks, targets, a re-rooting or re-timing, the departure) brings the full rate back at once.
IDLE_AFTER_TICKS = 20
IDLE_MAX_BACKOFF = 16
# "Not improved" is judged on the gain since the count began, not tick by tick: an elitist
# evolution keeps finding gains of 1e-5 of J every few generations for minutes, and a count
# reset by each of those never reaches IDLE_AFTER_TICKS.
IDLE_GAIN_REL = 1e-3


class Worker:
    """The one thread that owns the planner and the market node (neither is thread-safe)."""

    def __init__(self, name: str = "brain") -> None:
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self._closed = False

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._executor.shutdown(wait=False, cancel_futures=True)


@dataclass(frozen=True)
class PlanResult:
    """What one planning tick hands back to the event loop (plain data, safe to share)."""

    trajectory: Trajectory  # mission time
    task_order: tuple[str, ...]
    committed: tuple[str, ...]
    J: float
    feasible: bool
    generations: int
    cpu_s: float
    visit_times_s: Mapping[str, float] = field(default_factory=dict)  # mission time


def to_trajectory(plan: Plan, targets: Callable[[str], Target],
                  visit_radius_m: float) -> Trajectory:
    """The plan's sampled path as a timed trajectory; each visit becomes a mark.

    The mark is the moment of closest approach, not the plan's visit time (when the path first
    comes within the visit radius), and its waypoint is the target itself (`mark_ne`): the
    planner is content with a path that grazes the visit circle, the aircraft is not, as it
    turns in early and would pass outside it.
    """
    times = np.asarray(plan.times_s, dtype=float)
    ne = np.asarray(plan.path_ne, dtype=float).reshape(-1, 2)
    keep = np.concatenate([[True], np.diff(times) > 1e-9]) if times.size else np.zeros(0, bool)
    times, ne = times[keep], ne[keep]
    if times.size == 1:
        times = np.array([times[0], times[0] + 1.0])
        ne = np.vstack([ne, ne])
    marks: list[float] = []
    spots: list[tuple[float, float] | None] = []
    span = 2.0 * visit_radius_m / plan.speed_mps
    for tid, tv in plan.visit_times_s.items():
        target = targets(tid)
        near = (times >= tv - 1e-6) & (times <= tv + span)
        t_mark = float(tv)
        if near.any():
            idx = np.flatnonzero(near)
            where = np.array([target.position_at(float(t)) for t in times[idx]], dtype=float)
            d = np.hypot(*(ne[idx] - where).T)
            t_mark = float(times[idx[int(np.argmin(d))]])
        p = target.position_at(t_mark)
        marks.append(t_mark)
        spots.append((float(p[0]), float(p[1])))
    return Trajectory.of(times, ne, tuple(marks), tuple(spots))


class PlanningRunner:
    """Drives one `PlannerValuer` on the worker: re-root, re-time, evolve for a CPU budget."""

    def __init__(self, valuer: PlannerValuer, worker: Worker, *, speedup: float,
                 cpu_fraction: float, batch_generations: int = 2) -> None:
        self.valuer = valuer
        self.worker = worker
        self.speedup = speedup
        self.cpu_fraction = cpu_fraction
        self.batch_generations = batch_generations
        self.best: PlanResult | None = None
        self.cpu_s = 0.0  # planner CPU so far (thread time)
        self.generations = 0
        self.ticks = 0
        self.last_tick_ms = 0.0
        self.idle_ticks = 0  # ticks skipped because the plan had converged
        self._busy = False
        self._revision_seen = -1
        self._stale = 0  # ticks in a row without improvement or change
        self._j_ref = -math.inf  # J when the count of stale ticks began
        self._backoff = 1  # evolve every this many ticks while stale
        self._skipped = 0
        self._peers_seen: tuple[tuple[TimedPath, ...], float | None] | None = None

    def budget_s(self, period_sim_s: float) -> float:
        """Wall (CPU) seconds one tick of `period_sim_s` may spend planning."""
        return period_sim_s / self.speedup * self.cpu_fraction

    @property
    def busy(self) -> bool:
        return self._busy

    async def tick(self, period_sim_s: float, *, reroot: VehicleState | None = None,
                   retime_s: float | None = None, depart: VehicleState | None = None,
                   depart_generations: int = 20,
                   depart_budget_sim_s: float = DEPART_BUDGET_SIM_S,
                   visits: Mapping[str, float] | None = None,
                   peers: tuple[TimedPath, ...] | None = None,
                   own_alt_m: float | None = None) -> PlanResult | None:
        """One planning tick; skipped (returns the last result) if the previous one still runs.
        `peers`: the peers' committed plans (mission time) to keep clear of, flying at
        `own_alt_m` (None: the layer); handed to the planner when they changed (None: left
        as they were)."""
        if self._busy:
            return self.best
        if peers is not None and (peers, own_alt_m) != self._peers_seen:
            # (a change of the peers' plans is a change of the world: no idle skip below)
            self._busy = True
            try:
                await self.worker.run(self.valuer.set_peers, peers, own_alt_m)
            finally:
                self._busy = False
            self._peers_seen = (peers, own_alt_m)
        if depart is None and reroot is None and retime_s is None and self._converged():
            self.idle_ticks += 1
            return self.best
        self._busy = True
        try:
            if depart is not None:
                t0 = time.monotonic()
                await self.worker.run(self.valuer.depart_begin, depart)
                # In DEPART_CALLS calls: the market's step runs between two (it is queued at
                # nearly every boundary), so more calls make the departure itself late.
                # At least one call; then while the budget (wall, for that much mission
                # time) lasts, up to `depart_generations`.
                step = max(1, -(-depart_generations // DEPART_CALLS))
                t_end = t0 + depart_budget_sim_s / self.speedup
                done = 0
                while done < depart_generations and (done == 0 or time.monotonic() < t_end):
                    n = min(step, depart_generations - done)
                    await self.worker.run(self.valuer.depart_step, n)
                    done += n
                j = await self.worker.run(self.valuer.depart_end)
                log.info("departure plan: J %.1f after %d generations from two starts "
                         "(%.0f ms wall)", j, 2 * done, 1000 * (time.monotonic() - t0))
            if retime_s is not None:
                await self.worker.run(self.valuer.retime, retime_s)
            if reroot is not None:
                await self.worker.run(self.valuer.reroot, reroot, visits)
            budget = self.budget_s(period_sim_s)
            used = 0.0
            gens = 0
            # At least one batch per tick, then batches while the budget lasts. The budget is
            # wall time: on a busy CPU the planner gets less, never the timers' share.
            t_end = time.monotonic() + budget
            while True:
                used += await self.worker.run(self._evolve, self.batch_generations)
                gens += self.batch_generations
                if time.monotonic() >= t_end:
                    break
            result = await self.worker.run(self._result, gens, used)
        finally:
            self._busy = False
        self.cpu_s += used
        self.generations += gens
        self.ticks += 1
        self.last_tick_ms = used * 1000.0
        self.best = result
        moved = abs(result.J - self._j_ref) > IDLE_GAIN_REL * max(1.0, abs(result.J))
        if moved or self.valuer.revision != self._revision_seen:
            self._stale, self._backoff, self._j_ref = 0, 1, result.J
        else:
            self._stale += 1
        self._revision_seen = self.valuer.revision
        return result

    def _converged(self) -> bool:
        """Whether this tick may be skipped: the plan has gone `IDLE_AFTER_TICKS` ticks without
        improving while nothing it depends on changed, and the back-off says not yet."""
        if self.valuer.revision != self._revision_seen:
            self._skipped = 0  # (the tick that follows resets the back-off)
            return False
        if self._stale < IDLE_AFTER_TICKS:
            return False
        self._skipped += 1
        if self._skipped < self._backoff:
            return True
        self._skipped = 0
        self._backoff = min(2 * self._backoff, IDLE_MAX_BACKOFF)
        return False

    def _evolve(self, generations: int) -> float:
        t0 = time.thread_time()
        self.valuer.planner.step(generations)
        return time.thread_time() - t0

    def _result(self, generations: int, cpu_s: float) -> PlanResult:
        t0 = time.thread_time()
        planner = self.valuer.planner
        plan = planner.best()
        traj = to_trajectory(plan, planner.known_target, planner.mission.visit_radius_m)
        return PlanResult(traj, plan.task_order, tuple(self.valuer.committed), plan.J,
                          plan.feasible, generations, cpu_s + time.thread_time() - t0,
                          dict(plan.visit_times_s))

    def state_of_root(self) -> VehicleState:
        return self.valuer.planner.root


def make_planner(mission: Mission, vehicle_id: str, seed: int,
                 config: PlannerConfig | None = None,
                 start: VehicleState | None = None) -> PlannerValuer:
    rng = np.random.default_rng(seed)
    planner = VehiclePlanner(mission, vehicle_id, rng, config or PlannerConfig(), start)
    return PlannerValuer(planner)


def heading_rad(deg: float) -> float:
    return math.radians(deg) % (2 * math.pi) if math.isfinite(deg) else 0.0


def fuel_left(t_s: float, endurance_s: float) -> float:
    """Fuel fraction for the planner: burnt at the cruise rate since activation."""
    return max(1.0 - max(t_s, 0.0) / endurance_s, 0.0)
