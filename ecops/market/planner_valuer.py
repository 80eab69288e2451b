"""`PlannerValuer`: a vehicle's evolutionary planner as its market valuer, and its plan.

One class for every consumer: the companion daemon (which runs it on its worker thread and
flies it), the fleet harness and `groundstation plan` (which simulate the flight with
`advance_to`). `ecops.planner.VehiclePlanner` answers the market's questions; this adds the
committed trajectory (tasks the flown part visits stay this vehicle's at full value), sensor
reports, overdue commitments handed back to the planner, and the departure at activation.
Pure and single-threaded: the caller owns the thread.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable, Mapping

import numpy as np

from ecops.mission import Target
from ecops.planner import Plan, VehiclePlanner, VehicleState
from ecops.separation.plans import PeerPlan
from ecops.separation.tracks import TimedPath


class PlannerValuer:
    """`VehiclePlanner` as the market's `TaskValuer`, aware of the committed trajectory.

    When the planner is re-rooted at the end of the committed trajectory, tasks the committed
    part already flies through leave the planner (`committed_tasks`): the vehicle will visit
    them whatever the evolving path does. For the market they are still this vehicle's, worth
    their full reward, so they are never sold cheaply to a vehicle that would fly there too.
    A committed task the vehicle has not visited well after the plan had it there (the flight
    went otherwise: a gust, a dropout, a skipped waypoint) goes back to the planner
    (`take_back_overdue`), so it is planned again rather than forgotten.
    In the daemon it runs on the worker thread only.
    """

    def __init__(self, planner: VehiclePlanner) -> None:
        self.planner = planner
        self.committed: dict[str, float] = {}  # task -> reward, flown by the committed part
        self.committed_at: dict[str, float] = {}  # task -> planned visit (mission time)
        self.owned: frozenset[str] = frozenset()
        # target -> (t_s, position_ne, velocity_mps) of its latest sensor report
        self.reports: dict[str, tuple[float, tuple[float, float], tuple[float, float]]] = {}
        # The two copies a departure evolves (`depart_begin` .. `depart_end`): the market runs
        # between their batches and what it changes (tasks, targets) reaches them too.
        self._departing: tuple[VehiclePlanner, ...] = ()
        self._departures = 0  # planners swapped in by `depart_end`

    @property
    def revision(self) -> int:
        """Counts the changes to what the plan depends on (tasks, targets, root, timing, the
        peers' plans): a caller that sees it unchanged knows only more evolution can improve
        the plan. The planner's own world version (the one its value cache is voided by),
        plus the departures, each of which swaps in another planner."""
        return self.planner.world_version + self._departures

    def _planners(self) -> tuple[VehiclePlanner, ...]:
        """Every planner a change of tasks or targets must reach."""
        return (self.planner, *self._departing)

    # --- TaskValuer ----------------------------------------------------------------------
    def value_of(self, task_ids: frozenset[str]) -> float:
        ids = frozenset(task_ids)
        fixed = sum(r for t, r in self.committed.items() if t in ids)
        return float(self.planner.value_of(ids - self.committed.keys()) + fixed)

    def insertion_gains(self, candidates: Iterable[str]) -> dict[str, float]:
        """`VehiclePlanner.insertion_gains`: committed tasks are outside the planner and
        neither gain nor lose by an insertion, so the planner's estimate stands."""
        return self.planner.insertion_gains(candidates)

    def removal_losses(self, bundles: Iterable[frozenset[str]]) -> list[float]:
        """`VehiclePlanner.removal_losses`, a committed task counting its full reward."""
        bs = [frozenset(b) for b in bundles]
        est = self.planner.removal_losses([b - self.committed.keys() for b in bs])
        return [e + sum(r for t, r in self.committed.items() if t in b)
                for e, b in zip(est, bs, strict=True)]

    def update_target(self, target: Target) -> None:
        seen = self.reports.get(target.id)
        if seen is not None:  # the market's spec is the old prediction; the report is newer
            t_s, ne, vel = seen
            target = target.observed(t_s, ne, vel, self.planner.mission.frame)
        for p in self._planners():
            p.update_target(target)

    def report_target(self, target_id: str, t_s: float, position_ne: tuple[float, float],
                      velocity_mps: tuple[float, float]) -> str:
        """A sensor report: where `target_id` was at mission time `t_s`, how it moves.

        Returns "updated", or why it changed nothing: "unknown" (not a target this planner
        has heard of: a pop-up not revealed yet, a typo), "stale" (not newer than the last
        report). A committed task whose prediction moved by more than half the visit radius
        at its planned visit goes back to the planner: the committed path flies to where the
        target was thought to be."""
        last = self.reports.get(target_id)
        if last is not None and t_s <= last[0]:
            return "stale"
        try:
            old = self.planner.known_target(target_id)
        except KeyError:
            return "unknown"
        self.reports[target_id] = (t_s, position_ne, velocity_mps)
        new = old.observed(t_s, position_ne, velocity_mps, self.planner.mission.frame)
        for p in self._planners():
            p.update_target(new)
        tv = self.committed_at.get(target_id)
        if tv is not None:
            a, b = old.position_at(tv), new.position_at(tv)
            if math.hypot(a[0] - b[0], a[1] - b[1]) > 0.5 * self.planner.mission.visit_radius_m:
                self.committed.pop(target_id, None)
                self.committed_at.pop(target_id, None)
                for p in self._planners():
                    p.set_tasks(sorted(self.owned - self.committed.keys()))
        return "updated"

    def remove_target(self, target_id: str) -> None:
        self.committed.pop(target_id, None)
        self.committed_at.pop(target_id, None)
        self.owned = self.owned - {target_id}
        for p in self._planners():
            p.remove_target(target_id)

    def set_tasks(self, task_ids: frozenset[str]) -> None:
        self.owned = frozenset(task_ids)
        # a committed task sold anyway is no longer ours to count
        for t in [t for t in self.committed if t not in self.owned]:
            del self.committed[t]
            self.committed_at.pop(t, None)
        for p in self._planners():
            p.set_tasks(sorted(self.owned - self.committed.keys()))

    # --- separation ----------------------------------------------------------------------
    def set_peers(self, paths: Iterable[TimedPath], own_alt_m: float | None = None) -> None:
        """The peers' committed plans (mission time, at their heights) every planner keeps
        clear of from now on, flying at `own_alt_m` (default: the layer); see
        `VehiclePlanner.set_peers`."""
        peers = tuple(paths)
        for p in self._planners():
            p.set_peers(peers, own_alt_m)

    def published_plan(self, commit_s: float, alt_m: float | None = None) -> PeerPlan:
        """What this vehicle tells its peers it flies (the fleet harness's `plan/<vehicle>`):
        the best plan's samples from the root, committed for `commit_s` seconds, at `alt_m`
        (default: the layer). Mission time."""
        best = self.planner.best()
        times, ne = best.sample_every(self.planner.sample_step_m)
        keep = np.concatenate([[True], np.diff(times) > 1e-9])
        alt = (self.planner.mission.layer_height_m(self.planner.vehicle.id)
               if alt_m is None else alt_m)
        if int(keep.sum()) < 2:  # a plan of no length: where it is, for a second
            times = np.array([times[0], times[0] + 1.0])
            ne = np.vstack([ne[:1], ne[:1]])
            keep = np.ones(2, dtype=bool)
        return PeerPlan(self.planner.vehicle.id, best.start.t_s, times[keep], ne[keep],
                        float(alt), best.start.t_s + commit_s)

    # --- planning ------------------------------------------------------------------------
    def step(self, generations: int) -> Plan:
        return self.planner.step(generations)

    def plan(self) -> Plan:
        return self.planner.best()

    def advance_to(self, t_s: float) -> tuple[str, ...]:
        """A simulated vehicle (the fleet harness) flew its best plan up to `t_s`: re-root there;
        the tasks it visited meanwhile (it flies the plan exactly, so nothing stays committed)."""
        if t_s <= self.planner.root.t_s:
            return ()
        best = self.planner.best()
        visited = tuple(t for t, when in best.visit_times_s.items() if when <= t_s)
        self.planner.reroot(best.state_at(t_s))
        return tuple(sorted(set(visited) | set(self.planner.committed_tasks)))

    def reroot(self, state: VehicleState, visits: Mapping[str, float] | None = None) -> None:
        """Re-root at the commit point; `visits` are the visit times of the plan the committed
        trajectory was taken from (default: the planner's best now)."""
        if visits is None:
            visits = self.planner.best().visit_times_s
        self.planner.reroot(state, visits)
        for t in self.planner.committed_tasks:
            self.committed[t] = self.planner.known_target(t).reward
            self.committed_at[t] = visits.get(t, state.t_s)

    def retime(self, t_s: float) -> None:
        shift = t_s - self.planner.root.t_s
        self.planner.retime(t_s)
        self.committed_at = {t: v + shift for t, v in self.committed_at.items()}

    def take_back_overdue(self, now_s: float, grace_s: float,
                          visited: frozenset[str]) -> list[str]:
        """Committed tasks still not visited `grace_s` after their planned visit: plan them
        again. Returns their ids."""
        late = [t for t, v in self.committed_at.items()
                if now_s > v + grace_s and t not in visited and t in self.owned]
        if late:
            for t in late:
                self.committed.pop(t, None)
                self.committed_at.pop(t, None)
            for p in self._planners():
                p.set_tasks(sorted(self.owned - self.committed.keys()))
        return late

    def depart(self, state: VehicleState, generations: int) -> float:
        """The whole departure in one call (`depart_begin`, `depart_step`, `depart_end`)."""
        self.depart_begin(state)
        self.depart_step(generations)
        return self.depart_end()

    def depart_begin(self, state: VehicleState) -> None:
        """Activation: plan from where the holding vehicle really is. Re-laying the off-line
        population from another point of the holding circle (another heading) can strand it
        in a poor task order, so a re-seeded copy is evolved too and the better one kept.
        The holding vehicle flew none of the off-line plan, however long it held (a vehicle
        given its first task well after activation): the plans are re-timed to the departure
        before they are re-laid, or the re-rooting would trim the holding time off them as
        flown and drop every task they reached by then as done. The copies are evolved in
        batches (`depart_step`, one worker call each), so the market's step — and with it a
        coordinator's heartbeat — never waits for the whole departure."""
        kept = copy.deepcopy(self.planner)
        kept.retime(state.t_s)
        kept.reroot(state)
        fresh = copy.deepcopy(self.planner)
        fresh.retime(state.t_s)
        fresh.reroot(state)
        fresh.reseed(fresh.config.mu)  # every heuristic seed, detours included, from `state`
        self._departing = (kept, fresh)

    def depart_step(self, generations: int) -> None:
        for p in self._departing:
            p.step(generations)

    def depart_end(self) -> float:
        """Keep the better of the two copies; its J."""
        kept, fresh = self._departing
        self._departing = ()
        self._departures += 1
        self.planner = fresh if fresh.best().J > kept.best().J else kept
        return self.planner.best().J
