"""Evolutionary path planner of one vehicle (SPEC 2.5), with marginal-value queries for the market.

`VehiclePlanner` keeps a population of candidate plans (task order + segment chains, see
`ecops.genome`) for the tasks the vehicle owns, evolves it with the paper's operators and a
q-fold binary tournament over mu + lambda, and keeps it across planning cycles: `reroot` moves
the start to the end of the committed trajectory, `set_tasks` / `update_target` /
`remove_target` bring in new information, all without starting over. Every candidate is built by
laying its free segments and go-to-goal completions end to end (`ecops.paths`), sampled at a
fixed arc-length step and scored by `ecops.objective` in one vectorised batch.

Budgets are in generations (no wall clock here); `bench.planner` measures how many fit in a second.
"""

from __future__ import annotations

import itertools
import math
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace

import numpy as np

from ecops.genome import (
    Genome,
    SegmentLimits,
    crossover,
    mutate_expand,
    mutate_one_point,
    mutate_sequence,
    mutate_shrink,
    mutate_two_point,
)
from ecops.mission import NE, Mission, Target
from ecops.objective import Evaluation, Objective, PeerObstacles, TaskTable
from ecops.paths import (
    BoolArray,
    FloatArray,
    IntArray,
    SegmentArrays,
    advance,
    turn_then_straight,
)
from ecops.separation.tracks import TimedPath
from ecops.visgraph import VisibilityGraph


@dataclass(frozen=True)
class VehicleState:
    """Where a plan starts: position, compass heading, mission time and fuel left (0..1)."""

    north_m: float
    east_m: float
    heading_rad: float
    t_s: float = 0.0
    fuel_fraction: float = 1.0

    @property
    def ne(self) -> NE:
        return (self.north_m, self.east_m)


@dataclass(frozen=True)
class PlannerConfig:
    """Evolution parameters. Operator probabilities are relative weights (normalised)."""

    mu: int = 24  # parents kept each generation
    lam: int = 24  # children made each generation
    q: int = 4  # opponents per candidate in the binary tournament
    max_segments_per_leg: int = 6  # free segments before each go-to-goal completion
    p_crossover: float = 0.15
    p_one_point: float = 0.35
    p_two_point: float = 0.1
    p_expand: float = 0.15
    p_shrink: float = 0.1
    p_sequence: float = 0.15
    p_skip_toggle: float = 0.15  # share of sequence mutations that toggle visiting a task
    sample_step_m: float | None = None  # default: min(15, visit_radius / 3, r_min / 3)
    value_query_width: int = 4  # population members tried per marginal-value query
    value_query_generations: int = 3  # short evolution polishing each queried set
    value_query_repair_generations: int = 20  # more, while no feasible plan is found

    def operator_weights(self) -> FloatArray:
        w = np.array([self.p_crossover, self.p_one_point, self.p_two_point,
                      self.p_expand, self.p_shrink, self.p_sequence], dtype=float)
        return np.asarray(w / w.sum(), dtype=np.float64)


@dataclass(frozen=True)
class Segment:
    """One flown piece of a plan: a straight (curvature 0) or a constant-radius arc."""

    start_ne: NE
    heading_rad: float
    curvature_per_m: float  # > 0 turns right, < 0 left; radius = 1 / |curvature|
    length_m: float

    @property
    def kind(self) -> str:
        return "straight" if self.curvature_per_m == 0.0 else "arc"

    @property
    def radius_m(self) -> float:
        return math.inf if self.curvature_per_m == 0.0 else 1.0 / abs(self.curvature_per_m)


@dataclass(frozen=True, eq=False)
class Plan:
    """The best plan of a vehicle: task order, flown segments, objective and a sampled path."""

    vehicle_id: str
    task_order: tuple[str, ...]  # tasks the path visits, in the order it reaches them
    skipped: tuple[str, ...]  # owned tasks the path does not visit (not worth it / too late)
    segments: tuple[Segment, ...]
    J: float  # J_v, eq. (12)
    loss: float  # L_v, eq. (11)/(15)
    feasible: bool
    survival: float  # probability of surviving the whole plan
    fuel_used: float  # F_v, eq. (17)
    visit_times_s: Mapping[str, float]  # task -> when the plan counts it visited
    start: VehicleState
    speed_mps: float
    path_ne: FloatArray  # (N, 2) sampled every `sample_step_m`, ending exactly at home
    times_s: FloatArray  # (N,)

    @property
    def fitness(self) -> float:
        return math.inf if self.loss <= 0 else 1.0 / self.loss

    @property
    def length_m(self) -> float:
        return float(sum(s.length_m for s in self.segments))

    @property
    def end_time_s(self) -> float:
        return self.start.t_s + self.length_m / self.speed_mps

    def _arrays(self) -> SegmentArrays:
        segs = self.segments or (Segment(self.start.ne, self.start.heading_rad, 0.0, 0.0),)
        return SegmentArrays(
            np.array([[s.start_ne for s in segs]], dtype=float),
            np.array([[s.heading_rad for s in segs]], dtype=float),
            np.array([[s.curvature_per_m for s in segs]], dtype=float),
            np.array([[s.length_m for s in segs]], dtype=float),
        )

    def at_arc_lengths(self, arc_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Exact positions (Q, 2) and headings (Q,) at arc lengths (clipped to the plan)."""
        arc = np.clip(np.asarray(arc_s, dtype=float).reshape(-1), 0.0, self.length_m)
        pos, head, _ = self._arrays().sample(arc)
        return pos[0], np.mod(head[0], 2.0 * np.pi)

    def position_at(self, t_s: float) -> NE:
        """Planned position at mission time `t_s` (start before, home after the plan)."""
        pos, _ = self.at_arc_lengths(np.array([(t_s - self.start.t_s) * self.speed_mps]))
        return (float(pos[0, 0]), float(pos[0, 1]))

    def state_at(self, t_s: float) -> VehicleState:
        """Planned state at `t_s`: what to `reroot` at when the plan up to `t_s` is committed."""
        s = min(max((t_s - self.start.t_s) * self.speed_mps, 0.0), self.length_m)
        pos, head = self.at_arc_lengths(np.array([s]))
        fuel = self.start.fuel_fraction - (s / self.speed_mps) / self.endurance_s
        return VehicleState(float(pos[0, 0]), float(pos[0, 1]), float(head[0]),
                            self.start.t_s + s / self.speed_mps, fuel)

    endurance_s: float = math.inf  # of the vehicle, for the fuel left along the plan

    def sample_evenly_in_time(self, n: int) -> tuple[FloatArray, FloatArray]:
        """`n` (>= 2) points evenly spaced in time from start to home: (times (n,), ne (n, 2))."""
        times = np.linspace(self.start.t_s, self.end_time_s, max(n, 2))
        pos, _ = self.at_arc_lengths((times - self.start.t_s) * self.speed_mps)
        return times, pos

    def sample_every(self, step_m: float) -> tuple[FloatArray, FloatArray]:
        """Points at most `step_m` apart along the path, ending exactly at its end."""
        n = max(math.ceil(self.length_m / step_m), 1) + 1
        return self.sample_evenly_in_time(n)


LEG_CACHE_SIZE = 1 << 16
"""Most point-to-point visibility-graph distances a planner remembers (16 bytes of key and
8 of value each, a few MB in all)."""

VALUE_CACHE_SIZE = 4096
"""Most task sets whose value a planner remembers (each entry: one candidate plan)."""

_Valued = tuple[float, Genome, tuple[str, ...]]
"""A value query's answer: J_v, the best genome found and the task ids it is indexed by."""


class VehiclePlanner:
    """Evolves one vehicle's plan; answers the market's marginal-value queries.

    `rng` is the only source of randomness: the same mission, calls and seed give the same plans.
    """

    def __init__(
        self,
        mission: Mission,
        vehicle_id: str,
        rng: np.random.Generator,
        config: PlannerConfig = PlannerConfig(),
        start: VehicleState | None = None,
    ) -> None:
        self.mission = mission
        self.vehicle = mission.vehicle(vehicle_id)
        self.config = config
        self._rng = rng
        self.speed_mps = self.vehicle.cruise_speed_mps
        self.radius_m = self.vehicle.min_turn_radius_m
        ds = config.sample_step_m or min(15.0, mission.visit_radius_m / 3.0, self.radius_m / 3.0)
        self.sample_step_m = max(ds, 1.0)
        self.objective = Objective(mission, self.vehicle, self.sample_step_m)
        field_pts = np.asarray(mission.field_ne, dtype=float).reshape(-1, 2)
        diag = float(np.linalg.norm(field_pts.max(axis=0) - field_pts.min(axis=0))) or 1000.0
        self.limits = SegmentLimits(self.radius_m, max(0.3 * diag, 2.0 * self.radius_m))
        self._visgraph = self._make_visgraph()
        self._leg_cache: dict[tuple[float, float, float, float], float] = {}
        self._known: dict[str, Target] = {t.id: t for t in mission.targets if not t.is_popup}
        self._root = start or VehicleState(
            self.vehicle.start_ne[0], self.vehicle.start_ne[1], 0.0, 0.0, 1.0
        )
        self._tasks: tuple[str, ...] = ()
        self._table = TaskTable.of([])
        self._version = 0  # the population's: bumped by every change (plans, tasks, world)
        # What the plan depends on besides evolution: the tasks held, the root and its timing,
        # the targets' specs, the peers' plans. Cached values are void when it moves.
        self._world = 0
        self._value_cache: OrderedDict[frozenset[str], _Valued] = OrderedDict()
        self._plan_cache: tuple[int, Plan] | None = None
        self.generations = 0
        self.evaluations = 0
        self.value_queries = 0  # value queries answered by a fresh search (work count)
        self.value_cache_hits = 0
        self.committed_tasks: tuple[str, ...] = ()
        self._pop = self._seed(self._tasks, config.mu)
        self._ev = self._evaluate(self._pop, self._table)

    # ------------------------------------------------------------------ queries
    @property
    def tasks(self) -> tuple[str, ...]:
        return self._tasks

    @property
    def root(self) -> VehicleState:
        return self._root

    @property
    def world_version(self) -> int:
        """Bumped by every change of what the plan depends on besides evolution (tasks,
        root, timing, targets, peers' plans): unchanged, only more evolution can improve
        the plan."""
        return self._world

    def known_target(self, target_id: str) -> Target:
        if target_id in self._known:
            return self._known[target_id]
        return self.mission.target(target_id)

    def best(self) -> Plan:
        """The best plan found so far (feasible whenever any candidate is)."""
        if self._plan_cache is not None and self._plan_cache[0] == self._version:
            return self._plan_cache[1]
        i = int(np.argmax(self._ev.rank_key))
        plan = self._make_plan(self._pop.take(np.array([i])), self._table)
        self._plan_cache = (self._version, plan)
        return plan

    def value_of(self, task_ids: frozenset[str]) -> float:
        """Best known J_v if the vehicle owned exactly `task_ids` (may skip unprofitable ones).

        Reuses the best members of the population: tasks not in the set are removed from their
        orders, new ones are inserted at every position (one vectorised batch per new task, best
        `value_query_width` kept), and the best J_v found is returned. Cached (at most
        `VALUE_CACHE_SIZE` sets) until the world (root, a target) or the holding changes,
        not when the plan evolves: the plan found stays flyable, and `set_tasks` adopts it.
        The owned set is always the population's best.
        A set with no feasible plan is worth its best J_v minus alpha_V.
        """
        return self._value(frozenset(task_ids))[0]

    def insertion_gains(self, candidates: Iterable[str]) -> dict[str, float]:
        """A cheap estimate of `value_with(t) - value_of(tasks)` for each candidate `t`: the
        best plan's stops (root, the tasks it visits where and when it visits them, home)
        with `t` inserted into the leg where it pays most. A leg's gain is `t`'s weight at
        its visit, minus the fuel of the detour, minus what the tasks after it lose by being
        reached later, minus alpha_V when the detour leaves no fuel to get home. A visit
        before `t`'s window opens is priced both as it is and after waiting (loitering, at
        cruise fuel burn) for the window. Legs are straight lines, or visibility-graph
        distances around the no-fly areas (cached per pair of points: the obstacles never
        change). No evolution and no random numbers: for ranking candidates before the
        planner values the few that could win."""
        ids = [t for t in dict.fromkeys(candidates) if t not in self._tasks]
        if not ids:
            return {}
        best = self.best()
        order = list(best.task_order)
        stops = [self._root.ne,
                 *(self.known_target(t).position_at(best.visit_times_s[t]) for t in order),
                 self.mission.home_ne]
        times = np.array([self._root.t_s, *(best.visit_times_s[t] for t in order)])
        new = TaskTable.of([self.known_target(t) for t in ids])
        pts = new.positions_at(np.full(len(ids), self._root.t_s))
        a = np.array(stops[:-1], dtype=float)
        b = np.array(stops[1:], dtype=float)
        n_legs, n_new, v = len(a), len(ids), self.speed_mps
        d_ab = self._leg_lengths(a, b)  # (L,)
        d_at = self._leg_lengths(np.repeat(a, n_new, axis=0),
                                 np.tile(pts, (n_legs, 1))).reshape(n_legs, n_new)
        d_tb = self._leg_lengths(np.tile(pts, (n_legs, 1)),
                                 np.repeat(b, n_new, axis=0)).reshape(n_legs, n_new)
        detour = d_at + d_tb - d_ab[:, None]  # (L, C)
        arrive = times[:, None] + d_at / v
        frac = self.objective.out_fraction
        per_m = self.objective.fuel_value / (self.vehicle.endurance_s * v)
        range_m = max(self._root.fuel_fraction, 0.0) * self.vehicle.endurance_s * v
        old = TaskTable.of([self.known_target(t) for t in order])
        w_old = old.weight(times[1:], frac) if order else np.zeros(0)
        after = np.arange(len(order))[None, :] >= np.arange(n_legs)[:, None]  # (L, n)
        gains = []
        for wait in (np.zeros_like(arrive), np.maximum(new.window_lo - arrive, 0.0)):
            weight = new.weight(arrive + wait, frac)
            extra_m = detour + wait * v  # flown, loitering included
            delay = extra_m / v
            later = times[None, None, 1:] + delay[:, :, None]  # (L, C, n)
            w_new = old.weight(later, frac) if order else np.zeros((n_legs, n_new, 0))
            lost = np.where(after[:, None, :], w_old[None, None, :] - w_new, 0.0).sum(axis=2)
            over = best.length_m + extra_m > range_m
            g = (weight - per_m * extra_m - lost
                 - np.where(over, self.objective.vehicle_value, 0.0))
            gains.append(np.where(np.isfinite(g), g, -np.inf))
        gain = np.maximum(gains[0], gains[1]).max(axis=0)
        return {t: float(g) for t, g in zip(ids, gain, strict=True)}

    def removal_losses(self, bundles: Iterable[frozenset[str]]) -> list[float]:
        """A cheap estimate of `value_of(tasks) - value_of(tasks - c)` for each bundle `c` of
        owned tasks: the weight the best plan collects for the ones it visits, minus the fuel
        of the legs saved by flying past them (the other stops kept in order). No evolution,
        no random numbers: for ranking sell candidates before the planner prices one."""
        best = self.best()
        order = list(best.task_order)
        stops = np.array([self._root.ne,
                          *(self.known_target(t).position_at(best.visit_times_s[t])
                            for t in order), self.mission.home_ne], dtype=float)
        table = TaskTable.of([self.known_target(t) for t in order])
        times = np.array([best.visit_times_s[t] for t in order])
        weight = table.weight(times, self.objective.out_fraction) if order else np.zeros(0)
        per_m = self.objective.fuel_value / (self.vehicle.endurance_s * self.speed_mps)
        full = float(self._leg_lengths(stops[:-1], stops[1:]).sum())
        out: list[float] = []
        for c in bundles:
            keep = [0, *(i + 1 for i, t in enumerate(order) if t not in c), len(stops) - 1]
            kept = stops[keep]
            saved = full - float(self._leg_lengths(kept[:-1], kept[1:]).sum())
            lost = float(sum(weight[i] for i, t in enumerate(order) if t in c))
            out.append(lost - per_m * saved)
        return out

    def _leg_lengths(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Flight distance between point pairs (K, 2): straight, or around the no-fly areas."""
        straight = np.asarray(np.linalg.norm(b - a, axis=1), dtype=float)
        if self._visgraph is None:
            return straight
        out = straight.copy()
        for k in range(len(a)):
            key = (float(a[k, 0]), float(a[k, 1]), float(b[k, 0]), float(b[k, 1]))
            hit = self._leg_cache.get(key)
            if hit is None:
                hit = self._visgraph.shortest_path(a[k], b[k])[0]
                if len(self._leg_cache) >= LEG_CACHE_SIZE:
                    self._leg_cache.clear()
                self._leg_cache[key] = hit
            out[k] = hit
        return out

    def value_with(self, task_id: str) -> float:
        return self.value_of(frozenset(self._tasks) | {task_id})

    def value_without(self, task_id: str) -> float:
        return self.value_of(frozenset(self._tasks) - {task_id})

    def values_with(self, task_ids: Iterable[str]) -> dict[str, float]:
        return {t: self.value_with(t) for t in task_ids}

    # ------------------------------------------------------------------ new information
    def set_tasks(self, task_ids: Iterable[str]) -> None:
        """Own exactly `task_ids` from now on (tasks won or sold), keeping the population."""
        new = tuple(dict.fromkeys(task_ids))
        if set(new) == set(self._tasks):
            return
        cached = self._value_cache.get(frozenset(new))
        for tid in [t for t in self._tasks if t not in new]:
            self._drop_task(tid)
        for tid in [t for t in new if t not in self._tasks]:
            self._add_task(tid)
        if cached is not None:
            # the value query already built a good plan for this set: adopt it
            g = _reindex(cached[1], cached[2], self._tasks)
            self._inject(g)
        self._inject(self._seed(self._tasks, max(2, self.config.mu // 6)))
        # Queries are seeded from the plans for the holding: a new holding asks again (the
        # market then prices its next bids from the plan it now flies, as before caching).
        self._changed(world=True)

    def update_target(self, target: Target) -> None:
        """A pop-up, or a moved/changed target: replace what is known about it."""
        self._known[target.id] = target
        if target.id in self._tasks:
            self._table = self._table_for(self._tasks)
            self._ev = self._evaluate(self._pop, self._table)
        self._changed(world=True)

    def remove_target(self, target_id: str) -> None:
        """A visited or cancelled target: forget it and stop planning for it."""
        if target_id in self._tasks:
            self._drop_task(target_id)
        self._known.pop(target_id, None)
        self._changed(world=True)

    def reroot(self, state: VehicleState, visits: Mapping[str, float] | None = None) -> None:
        """Start planning from `state` (the end of the committed trajectory).

        Each candidate loses the first `speed * (state.t_s - root.t_s)` metres (the part being
        flown) and keeps the rest, now laid from `state`. Tasks the best plan reaches within the
        dropped part are treated as done by the committed trajectory: they are removed and listed
        in `committed_tasks` (call `set_tasks` to take one back if the flight went otherwise).
        `visits` (task -> visit time), when given, are those of the plan the committed
        trajectory was really taken from: the best may have changed since (a task bought in
        between), and a task the committed path never goes to must not count as done.
        """
        flown = (state.t_s - self._root.t_s) * self.speed_mps
        done: list[str] = []
        if flown > 0:
            segs, _ = self._build(self._pop, self._table)
            n, k = self._pop.n_tasks, self._pop.max_segments
            lens = segs.length.reshape(self._pop.size, n + 1, k + 2)
            starts = segs.cum_start.reshape(self._pop.size, n + 1, k + 2)
            s0, ln = starts[:, :, :k], lens[:, :, :k]
            trimmed = np.where(s0 + ln <= flown, 0.0, np.where(s0 < flown, s0 + ln - flown, ln))
            # legs not flown (skipped tasks) keep their genes unless they lie in the flown part
            genes = np.where(s0 >= flown, self._pop.seg_len, 0.0)
            self._pop.seg_len = np.where(ln > 0, trimmed, genes)
            self._pop.pack()
            if visits is None:
                best = int(np.argmax(self._ev.rank_key))
                visit = self._ev.visit_time_s[best]
                done = [t for i, t in enumerate(self._tasks) if visit[i] <= state.t_s]
            else:
                done = [t for t in self._tasks if visits.get(t, math.inf) <= state.t_s]
        self._root = state
        for tid in done:
            self._drop_task(tid)
        self.committed_tasks = tuple(done)
        self._table = self._table_for(self._tasks)
        self._ev = self._evaluate(self._pop, self._table)
        self._changed(world=True)

    def reseed(self, count: int) -> None:
        """Replace the worst members by up to `count` fresh heuristic candidates from the root:
        the deadline order, the shortest tours, their visibility-graph detours, random orders.
        For a start from a new state (departure from the holding pattern), where the evolved
        population may have been laid from another heading and a handful of direct seeds can
        all be blocked by a no-fly area."""
        self._inject(self._seed(self._tasks, max(1, min(count, self.config.mu))))
        self._changed()

    def set_peers(self, paths: Iterable[TimedPath], own_alt_m: float | None = None) -> None:
        """Keep clear of these peers' committed plans (mission time, at their heights) from
        now on, flying at `own_alt_m` (default: this vehicle's layer); the mission's separation
        standard applies. Replaces the peers given before; none: no separation term (the
        objective is then exactly what it was without). A change re-scores the population and
        voids cached values, as a change of the world does."""
        alt = self.mission.layer_height_m(self.vehicle.id) if own_alt_m is None else own_alt_m
        v = self.mission.safety.min_vertical_m
        # A peer wholly above or below the vertical minimum can never conflict: left out, so a
        # team on distinct layers plans exactly as without peers (same calls, same plans).
        peers = tuple(p for p in paths
                      if not (p.alt_m.min() >= alt + v or p.alt_m.max() <= alt - v))
        new = None
        if peers:
            # the candidates' arcs lie within ds^2 / (8 r) of the chords the check solves
            new = PeerObstacles(peers, float(alt), self.mission.safety,
                                self.sample_step_m ** 2 / (8.0 * self.radius_m))
        old = self.objective.peers
        if old is None and new is None:
            return
        if (old is not None and new is not None and old.own_alt_m == new.own_alt_m
                and len(old.paths) == len(new.paths)
                and all(a is b for a, b in zip(old.paths, new.paths, strict=True))):
            return
        self.objective.set_peers(new)
        self._ev = self._evaluate(self._pop, self._table)
        self._changed(world=True)

    @property
    def peers(self) -> PeerObstacles | None:
        return self.objective.peers

    def retime(self, t_s: float) -> None:
        """The root is where it was, but the vehicle gets there at `t_s` (it was held up, e.g.
        by a link dropout): same paths, later (or earlier) times. Nothing is trimmed."""
        self._root = replace(self._root, t_s=t_s)
        self._ev = self._evaluate(self._pop, self._table)
        self._changed(world=True)

    # ------------------------------------------------------------------ evolution
    def step(self, generations: int = 1) -> Plan:
        """Run `generations` generations of mu + lambda evolution; return the best plan."""
        if generations > 0:
            self._pop, self._ev = self._evolve(self._pop, self._ev, self._table, generations)
            self.generations += generations
            self._changed()
        return self.best()

    def _evolve(self, pop: Genome, ev: Evaluation, table: TaskTable, generations: int,
                mu: int | None = None) -> tuple[Genome, Evaluation]:
        mu = mu or self.config.mu
        for _ in range(generations):
            children, src = self._variation(pop)
            # a child the operators left as its parent was scores as its parent: reuse that
            same = _rows_equal(children, pop, src)
            if same.any():
                fresh = np.flatnonzero(~same)
                ev_new = self._evaluate(children.take(fresh), table)
                where = np.empty(children.size, dtype=np.intp)
                where[fresh] = np.arange(fresh.size)
                where[same] = fresh.size + np.arange(int(same.sum()))
                ev_c = Evaluation.concat([ev_new, ev.take(src[same])]).take(where)
            else:
                ev_c = self._evaluate(children, table)
            merged = Genome.concat([pop, children])
            ev_all = Evaluation.concat([ev, ev_c])
            keep = self._select(ev_all.rank_key, mu)
            pop, ev = merged.take(keep), ev_all.take(keep)
        return pop, ev

    def _variation(self, pop: Genome) -> tuple[Genome, IntArray]:
        """Children and, per child, the parent it was copied from before variation."""
        cfg, rng = self.config, self._rng
        mu = pop.size
        src = rng.integers(0, mu, cfg.lam)
        child = pop.take(src)
        op = rng.choice(6, size=cfg.lam, p=cfg.operator_weights())
        rows = [np.flatnonzero(op == i) for i in range(6)]
        if rows[0].size:
            partners = pop.take(rng.integers(0, mu, rows[0].size))
            cx = crossover(rng, child.take(rows[0]), partners)
            child.order[rows[0]], child.skip[rows[0]] = cx.order, cx.skip
            child.seg_len[rows[0]], child.seg_k[rows[0]] = cx.seg_len, cx.seg_k
        mutate_one_point(rng, child, rows[1], self.limits)
        mutate_two_point(rng, child, rows[2], self.limits)
        mutate_expand(rng, child, rows[3], self.limits)
        mutate_shrink(rng, child, rows[4], self.limits)
        mutate_sequence(rng, child, rows[5], cfg.p_skip_toggle)
        child.pack()
        return child, np.asarray(src, dtype=np.intp)

    def _select(self, key: FloatArray, mu: int) -> IntArray:
        """q-fold binary tournament over all mu + lambda; exact duplicates count as losers."""
        n = key.size
        q = min(self.config.q, n - 1)
        opp = self._rng.integers(0, n - 1, (n, q))
        opp += opp >= np.arange(n)[:, None]
        score = (key[:, None] >= key[opp]).sum(axis=1)
        _, first = np.unique(key, return_index=True)
        dup = np.ones(n, dtype=bool)
        dup[first] = False
        score = np.where(dup, -1, score)
        ranked = np.lexsort((-key, -score))
        return np.asarray(ranked[:mu], dtype=np.intp)

    # ------------------------------------------------------------------ building and scoring
    def _build(self, g: Genome, table: TaskTable) -> tuple[SegmentArrays, FloatArray]:
        """Lay each candidate's segments from the root; returns segments and arc length at the
        end of each leg (P, L)."""
        p, n, k = g.size, g.n_tasks, g.max_segments
        legs = n + 1
        n_seg = legs * (k + 2)
        starts = np.empty((p, n_seg, 2))
        heads = np.empty((p, n_seg))
        curv = np.empty((p, n_seg))
        lens = np.empty((p, n_seg))
        leg_end = np.empty((p, legs))
        pos = np.tile(np.array(self._root.ne, dtype=float), (p, 1))
        head = np.full(p, self._root.heading_rad)
        s = np.zeros(p)
        active = g.leg_active()
        home = np.array(self.mission.home_ne, dtype=float)
        t0, v = self._root.t_s, self.speed_mps
        col = 0
        seg_len = np.where(active[:, :, None], g.seg_len, 0.0)
        used = np.flatnonzero((seg_len > 0.0).any(axis=(0, 1)))
        k_used = int(used[-1]) + 1 if used.size else 0  # slots are packed: the rest are empty
        for leg in range(legs):
            on = active[:, leg]
            if k_used:
                # the leg's free segments laid end to end in one go (running sums in flight
                # order: the same additions as advancing one segment at a time)
                ln, kk = seg_len[:, leg, :k_used], g.seg_k[:, leg, :k_used]
                hs, ps, s_end = _lay(pos, head, s, kk, ln)
                sl = slice(col, col + k_used)
                starts[:, sl], heads[:, sl] = ps[:, :-1], hs[:, :-1]
                curv[:, sl], lens[:, sl] = kk, ln
                pos, head, s = ps[:, -1], hs[:, -1], s_end
            rest = slice(col + k_used, col + k)
            starts[:, rest], heads[:, rest] = pos[:, None, :], head[:, None]
            curv[:, rest], lens[:, rest] = 0.0, 0.0
            col += k
            if leg < n:
                ti = g.order[:, leg]
                p0, vel = table.pos0_ne[ti], table.vel_ne[ti]
                t_now = t0 + s / v
                goal = p0 + vel * t_now[:, None]
                moving = bool(np.any(vel))
                for _ in range(3 if moving else 1):
                    kk, arc, straight = turn_then_straight(pos, head, goal, self.radius_m)
                    if moving:
                        goal = p0 + vel * (t_now + (arc + straight) / v)[:, None]
            else:
                goal = np.broadcast_to(home, (p, 2))
                kk, arc, straight = turn_then_straight(pos, head, goal, self.radius_m)
            arc = np.where(on, arc, 0.0)
            straight = np.where(on, straight, 0.0)
            for kk_j, ln in ((kk, arc), (np.zeros(p), straight)):
                starts[:, col], heads[:, col], curv[:, col], lens[:, col] = pos, head, kk_j, ln
                pos, head = advance(pos, head, kk_j, ln)
                s = s + ln
                col += 1
            if leg == n:
                # land exactly on the goal: removes rounding drift of the chained segments
                pos = np.where(on[:, None], goal, pos)
            leg_end[:, leg] = s
        return SegmentArrays(starts, np.mod(heads, 2.0 * np.pi), curv, lens), leg_end

    def _evaluate(self, g: Genome, table: TaskTable) -> Evaluation:
        """Objective of every candidate of `g`; identical candidates are scored once (the
        score of one candidate does not depend on the others in the batch)."""
        if g.size > 1:
            first, inverse = _unique_rows(g)
            if first.size < g.size:
                return self._evaluate_all(g.take(first), table).take(inverse)
        return self._evaluate_all(g, table)

    def _evaluate_all(self, g: Genome, table: TaskTable) -> Evaluation:
        segs, _ = self._build(g, table)
        self.evaluations += g.size
        return self._score(segs, table)

    def _score(self, segs: SegmentArrays, table: TaskTable) -> Evaluation:
        """Sample and score built candidates. Every candidate is sampled as far as the longest
        one of its batch, so when a few long ones would make most samples padding, the batch
        is scored in two parts: the shorter candidates, then the longer ones."""
        total = segs.total_length
        ds = self.sample_step_m
        fuel_range = max(self._root.fuel_fraction, 0.0) * self.vehicle.endurance_s * self.speed_mps
        q_cap = int(fuel_range / ds) + 2
        q_each = np.minimum(np.ceil(total / ds) + 1, q_cap)
        p = total.size
        if p >= 4:
            by_len = np.argsort(total, kind="stable")
            q_sorted = q_each[by_len]
            cut = np.arange(1, p)
            cost = cut * q_sorted[:-1] + (p - cut) * q_sorted[-1]
            i = int(np.argmin(cost))
            if cost[i] < _SPLIT_GAIN * p * q_sorted[-1]:
                parts = (by_len[: i + 1], by_len[i + 1:])
                ev = Evaluation.concat([self._score_rows(_rows(segs, r), table, q_cap)
                                        for r in parts])
                back = np.empty(p, dtype=np.intp)
                back[np.concatenate(parts)] = np.arange(p)
                return ev.take(back)
        return self._score_rows(segs, table, q_cap)

    def _score_rows(self, segs: SegmentArrays, table: TaskTable, q_cap: int) -> Evaluation:
        """Score candidates sampled `q` times each, `rows_per_chunk(q, n)` candidates at a
        time: the objective's (P, Q, n) arrays stay within `SCORE_CHUNK_CELLS` cells however
        many candidates a batch has (candidates are scored independently)."""
        total = segs.total_length
        ds = self.sample_step_m
        q = min(math.ceil(float(total.max(initial=0.0)) / ds) + 1, q_cap)
        arc_s = np.arange(q, dtype=np.float64) * ds
        times = np.asarray(self._root.t_s + arc_s / self.speed_mps, dtype=np.float64)
        step = rows_per_chunk(q, len(table))
        parts: list[Evaluation] = []
        for lo in range(0, max(total.size, 1), step):
            rows = np.arange(lo, min(lo + step, total.size))
            pos, _, _ = _rows(segs, rows).sample(arc_s)
            valid = arc_s[None, :] <= total[rows, None]
            parts.append(self.objective.evaluate(pos, valid, times, total[rows],
                                                 self._root.fuel_fraction, table))
        return parts[0] if len(parts) == 1 else Evaluation.concat(parts)

    def _make_plan(self, g: Genome, table: TaskTable) -> Plan:
        segs, _ = self._build(g, table)
        ev = self._score(segs, table)
        self.evaluations += g.size
        keep = segs.length[0] > 0
        segments = tuple(
            Segment((float(p[0]), float(p[1])), float(h), float(kk), float(ln))
            for p, h, kk, ln in zip(segs.start_ne[0][keep], segs.start_heading[0][keep],
                                    segs.curvature[0][keep], segs.length[0][keep], strict=True)
        )
        visits = {table.ids[i]: float(ev.visit_time_s[0, i]) for i in range(len(table))
                  if not np.isnan(ev.visit_time_s[0, i])}
        # what the path actually does: a task marked skipped may still be passed on the way
        genome_rank = {table.ids[int(i)]: r for r, i in enumerate(g.order[0])}
        order = sorted(visits, key=lambda t: (visits[t], genome_rank[t]))
        plan = Plan(
            vehicle_id=self.vehicle.id,
            task_order=tuple(order),
            skipped=tuple(t for t in table.ids if t not in visits),
            segments=segments,
            J=float(ev.J[0]),
            loss=float(ev.loss[0]),
            feasible=bool(ev.feasible[0]),
            survival=float(ev.survival[0]),
            fuel_used=float(ev.fuel_used[0]),
            visit_times_s=visits,
            start=self._root,
            speed_mps=self.speed_mps,
            path_ne=np.zeros((0, 2)),
            times_s=np.zeros(0),
            endurance_s=self.vehicle.endurance_s,
        )
        times, path = plan.sample_every(self.sample_step_m)
        return replace(plan, path_ne=path, times_s=times)

    # ------------------------------------------------------------------ task bookkeeping
    def _table_for(self, ids: tuple[str, ...]) -> TaskTable:
        return TaskTable.of([self.known_target(t) for t in ids])

    def _changed(self, world: bool = False) -> None:
        """The population changed; with `world`, also what values depend on (the tasks held,
        the root, a target, the peers' plans): only then are cached values void. A value found
        for a set stays a plan the vehicle can fly while the world is the same, whatever the
        population does since."""
        self._version += 1
        if world:
            self._world += 1
            self._value_cache.clear()

    def _inject(self, g: Genome) -> None:
        """Replace the worst members by `g` (evaluated)."""
        ev = self._evaluate(g, self._table)
        pop = Genome.concat([self._pop, g])
        evs = Evaluation.concat([self._ev, ev])
        # keep the newcomers even if worse: they bring diversity after a change
        newcomers = np.arange(self._pop.size, pop.size)
        old = np.argsort(-self._ev.rank_key, kind="stable")[: max(self.config.mu - g.size, 0)]
        keep = np.concatenate([old, newcomers])
        self._pop, self._ev = pop.take(keep), evs.take(keep)

    def _drop_task(self, tid: str) -> None:
        i = self._tasks.index(tid)
        self._pop = self._pop.remove_task(i)
        self._tasks = self._tasks[:i] + self._tasks[i + 1:]
        self._table = self._table_for(self._tasks)
        self._ev = self._evaluate(self._pop, self._table)

    def _add_task(self, tid: str) -> None:
        """Insert a new task into every member at its cheapest (straight-line) position."""
        tasks = (*self._tasks, tid)
        table = self._table_for(tasks)
        pos = _cheapest_insertion(self._pop.order, table, self._root.ne, self.mission.home_ne)
        rand = self._rng.integers(0, self._pop.n_tasks + 1, self._pop.size)
        use_rand = self._rng.random(self._pop.size) < 0.25
        use_rand[int(np.argmax(self._ev.rank_key))] = False
        self._pop = self._pop.insert_task(np.where(use_rand, rand, pos))
        self._tasks, self._table = tasks, table
        self._ev = self._evaluate(self._pop, self._table)

    def _seed(self, tasks: tuple[str, ...], count: int) -> Genome:
        """Heuristic starting candidates: nearest-neighbour and cheapest-insertion orders
        improved by 2-opt, as direct go-to-goal paths and as visibility-graph detours around the
        no-fly zones; then random orders and copies with random extra segments."""
        n = len(tasks)
        table = self._table_for(tasks)
        pts = table.pos0_ne
        heuristic = _heuristic_orders(pts, self._root.ne, self.mission.home_ne)
        # Time windows: the shortest tour may reach a task after its window closed, and with a
        # no-fly area in the way the other orders never get a detour to evolve from.
        edf = _deadline_order(table.window_lo, table.window_hi, pts, self._root.ne)
        if edf not in heuristic:
            heuristic.insert(0, edf)
        if n <= 3 and count >= 4 * math.factorial(n):  # room for each order and its detour
            # Few tasks: every order is a seed. A deadline order alone can get a window's
            # opening wrong (Fig. 13: t1, t3, t2 reaches t3 before it opens), and t1, t2, t3
            # would then only come from evolution, which a no-fly area in the way can block.
            # (Only for a full reseed: a few seeds after a task change stay as they were.)
            heuristic.extend(list(o) for o in itertools.permutations(range(n))
                             if list(o) not in heuristic)
        orders = [list(o) for o in heuristic]
        while len(orders) < count:
            orders.append(list(self._rng.permutation(n)) if n > 1 else list(range(n)))
        orders = orders[:count]
        k = self.config.max_segments_per_leg
        g = Genome.direct(np.array(orders, dtype=np.intp).reshape(count, n), k)
        n_fixed = min(count, len(heuristic))
        if self._visgraph is not None:
            for row in range(min(n_fixed, count - n_fixed)):
                seg_len, seg_k = self._detour(orders[row], table)
                g.seg_len[n_fixed + row], g.seg_k[n_fixed + row] = seg_len, seg_k
                g.order[n_fixed + row] = orders[row]
            n_fixed = min(count, 2 * n_fixed)
        mutate_expand(self._rng, g, np.arange(n_fixed, count), self.limits)
        g.pack()
        return g

    def _make_visgraph(self) -> VisibilityGraph | None:
        if not self.mission.no_fly:
            return None
        import shapely
        from shapely.geometry import Polygon

        grow = self.objective.margin_m + 0.5 * self.radius_m
        polys: list[FloatArray] = []
        for zone in self.mission.no_fly:
            geom = Polygon(zone.polygon_ne).buffer(grow, join_style="mitre")
            polys.extend(np.asarray(g.exterior.coords[:-1], dtype=float)
                         for g in getattr(geom, "geoms", [geom]))
        field = Polygon(self.mission.field_ne).buffer(-grow)
        ring = None
        if isinstance(field, Polygon) and not field.is_empty:
            ring = np.asarray(shapely.get_exterior_ring(field).coords[:-1], dtype=float)
        return VisibilityGraph(polys, ring)

    def _detour(self, order: list[int], table: TaskTable) -> tuple[FloatArray, FloatArray]:
        """Free segments (L, K) following the visibility-graph path of each leg: for every
        corner, turn at minimum radius toward it and fly straight to it."""
        assert self._visgraph is not None
        k = self.config.max_segments_per_leg
        seg_len = np.zeros((len(order) + 1, k))
        seg_k = np.zeros((len(order) + 1, k))
        pos = np.array([self._root.ne], dtype=float)
        head = np.array([self._root.heading_rad])
        t = self._root.t_s
        goals: list[FloatArray] = []
        for ti in order:
            goals.append(table.pos0_ne[ti] + table.vel_ne[ti] * t)
        goals.append(np.array(self.mission.home_ne, dtype=float))
        for leg, goal in enumerate(goals):
            _, poly = self._visgraph.shortest_path(pos[0], goal)
            for j, via in enumerate(poly[1:-1][: k // 2]):
                kk, arc, straight = turn_then_straight(pos, head, via[None], self.radius_m)
                seg_len[leg, 2 * j], seg_k[leg, 2 * j] = arc[0], kk[0]
                seg_len[leg, 2 * j + 1] = straight[0]
                pos, head = advance(pos, head, kk, arc)
                pos, head = advance(pos, head, np.zeros(1), straight)
            kk, arc, straight = turn_then_straight(pos, head, goal[None], self.radius_m)
            pos, head = advance(pos, head, kk, arc)
            pos, head = advance(pos, head, np.zeros(1), straight)
        return seg_len, seg_k

    def _value(self, task_ids: frozenset[str]) -> tuple[float, Genome, tuple[str, ...]]:
        if task_ids == frozenset(self._tasks):
            # the population's best: it only improves as the plan evolves
            i = int(np.argmax(self._ev.rank_key))
            return (self._plan_value(self._ev, i), self._pop.take(np.array([i])), self._tasks)
        hit = self._value_cache.get(task_ids)
        if hit is None:
            hit = self._query(task_ids)
            self._value_cache[task_ids] = hit
            while len(self._value_cache) > VALUE_CACHE_SIZE:
                self._value_cache.popitem(last=False)
        else:
            self._value_cache.move_to_end(task_ids)
            self.value_cache_hits += 1
        # A value cached before the plan for the owned set improved stays as it was: every
        # value answered is backed by a plan `set_tasks` adopts (a gain priced against the
        # better plan now is at worst too low, never a promise no plan keeps).
        return hit

    def _query(self, task_ids: frozenset[str]) -> tuple[float, Genome, tuple[str, ...]]:
        """A fresh value query: the population's best members adapted to `task_ids`."""
        self.value_queries += 1
        cfg = self.config
        width = min(cfg.value_query_width, self._pop.size)
        top = np.argsort(-self._ev.rank_key, kind="stable")[:width]
        g = self._pop.take(top)
        ids = self._tasks
        g, ids = _removal_variants(g, ids, [t for t in ids if t not in task_ids])
        for tid in sorted(task_ids - set(ids)):
            n = g.n_tasks
            rows = np.repeat(np.arange(g.size), n + 2)
            positions = np.tile(np.arange(n + 2), g.size)
            base = g.take(rows)
            ins = base.insert_task(np.minimum(positions, n))
            ins.skip[:, n] = positions == n + 1  # one variant per member that owns but skips it
            ins = Genome.concat([ins, _cleared(ins, np.minimum(positions, n) + 1)])
            ids = (*ids, tid)
            ev = self._evaluate(ins, self._table_for(ids))
            best = np.argsort(-ev.rank_key, kind="stable")[: 2 * width]
            g = ins.take(best)
        table = self._table_for(ids)
        g = Genome.concat([g, self._seed(ids, 8)])  # heuristic orders, with detours
        ev = self._evaluate(g, table)
        g, ev = self._evolve(g, ev, table, cfg.value_query_generations, mu=g.size)
        extra = 0
        while not ev.feasible.any() and extra < cfg.value_query_repair_generations:
            g, ev = self._evolve(g, ev, table, 2, mu=g.size)
            extra += 2
        i = int(np.argmax(ev.rank_key))
        return (self._plan_value(ev, i), g.take(np.array([i])), ids)

    def _plan_value(self, ev: Evaluation, i: int) -> float:
        j = float(ev.J[i])
        return j if ev.feasible[i] else j - self.objective.vehicle_value


def _lay(pos: FloatArray, head: FloatArray, s: FloatArray, curvature: FloatArray,
         length: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Chain J segments (P, J) from (pos (P, 2), head (P,), arc length s (P,)): headings
    (P, J + 1) and positions (P, J + 1, 2) at each segment's start and the chain's end, and the
    arc length at the end. `advance`'s chord form, summed left to right."""
    half = 0.5 * curvature * length
    small = np.abs(half) < 1e-6
    safe = np.where(small, 1.0, half)
    ratio = np.where(small, 1.0 - half * half / 6.0, np.sin(safe) / safe)
    chord = length * ratio
    heads = np.cumsum(np.concatenate([head[:, None], 2.0 * half], axis=1), axis=1)
    mid = heads[:, :-1] + half
    north = np.cumsum(np.concatenate([pos[:, :1], chord * np.cos(mid)], axis=1), axis=1)
    east = np.cumsum(np.concatenate([pos[:, 1:], chord * np.sin(mid)], axis=1), axis=1)
    s_end = np.cumsum(np.concatenate([s[:, None], length], axis=1), axis=1)[:, -1]
    return heads, np.stack([north, east], axis=-1), s_end


_SPLIT_GAIN = 0.9
"""Score a batch in two parts when that leaves at most this share of its samples."""

SCORE_CHUNK_CELLS = 1 << 21
"""Most candidate x sample x task cells the objective scores at once (its largest temporary,
the (P, Q, n, 2) offsets to the targets, is then 32 MiB)."""


def rows_per_chunk(q: int, n_tasks: int) -> int:
    """Candidates scored together when each has `q` samples and there are `n_tasks` tasks."""
    return max(1, SCORE_CHUNK_CELLS // (max(q, 1) * max(n_tasks, 1)))


def _rows(segs: SegmentArrays, rows: IntArray) -> SegmentArrays:
    return SegmentArrays(segs.start_ne[rows], segs.start_heading[rows], segs.curvature[rows],
                         segs.length[rows])


def _flat(g: Genome) -> FloatArray:
    """Each candidate as one row of numbers (equal rows: the same candidate)."""
    p = g.size
    return np.concatenate([g.order.reshape(p, -1).astype(np.float64),
                           g.skip.reshape(p, -1).astype(np.float64),
                           g.seg_len.reshape(p, -1), g.seg_k.reshape(p, -1)], axis=1)


def _unique_rows(g: Genome) -> tuple[IntArray, IntArray]:
    """(first row of each distinct candidate, in order of appearance; for every row, the
    index of its candidate among them). Equality is bitwise."""
    flat = np.ascontiguousarray(_flat(g))
    keys = flat.view(np.dtype((np.void, flat.dtype.itemsize * flat.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # keep the batch's own order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return (np.asarray(first[order], dtype=np.intp),
            np.asarray(rank[inverse.reshape(-1)], dtype=np.intp))


def _rows_equal(a: Genome, b: Genome, rows_b: IntArray) -> BoolArray:
    """Per row i: candidate a[i] is bitwise the same as b[rows_b[i]]."""
    p = a.size
    same = np.all(a.order == b.order[rows_b], axis=1) & np.all(a.skip == b.skip[rows_b], axis=1)
    same &= np.all((a.seg_len == b.seg_len[rows_b]).reshape(p, -1), axis=1)
    same &= np.all((a.seg_k == b.seg_k[rows_b]).reshape(p, -1), axis=1)
    return np.asarray(same, dtype=np.bool_)


def _removal_variants(
    g: Genome, ids: tuple[str, ...], remove: list[str]
) -> tuple[Genome, tuple[str, ...]]:
    """The members of `g` without the tasks `remove`, each as it was and with fresh legs
    past the gaps: one variant per gap with only that leg cleared, and (for two gaps or more)
    one with every such leg cleared, so at most `g.size * (len(remove) + 2)` rows. (Every
    subset of gaps cleared would be 2^k rows: a query for the empty set of a vehicle owning
    20 tasks would lay out millions of candidates.) Returns the genome and its task ids."""
    keep, every = g, g
    singles: list[Genome] = []
    for tid in remove:
        i = ids.index(tid)
        pos = np.argmax(keep.order == i, axis=1)  # variants share the members' orders
        keep, every = keep.remove_task(i), every.remove_task(i)
        singles = [s.remove_task(i) for s in singles]
        singles.append(_cleared(keep, pos))
        every = _cleared(every, pos)
        ids = ids[:i] + ids[i + 1:]
    parts = [keep, *singles, *([every] if len(remove) > 1 else [])]
    return Genome.concat(parts), ids


def _cleared(g: Genome, legs: IntArray) -> Genome:
    """Copy of `g` with the free segments of leg `legs[row]` removed (pure go-to-goal)."""
    out = g.take(np.arange(g.size))
    rows = np.arange(g.size)
    legs = np.minimum(legs, g.n_tasks)
    out.seg_len[rows, legs] = 0.0
    out.seg_k[rows, legs] = 0.0
    return out


def _reindex(g: Genome, ids: tuple[str, ...], target_ids: tuple[str, ...]) -> Genome:
    """The same candidates with task indices renumbered from `ids` to `target_ids` order."""
    perm = np.array([target_ids.index(t) for t in ids], dtype=np.intp)  # old -> new index
    inv = np.argsort(perm)
    return Genome(perm[g.order], g.skip[:, inv], g.seg_len.copy(), g.seg_k.copy())


def _tour_lengths(orders: IntArray, pts: FloatArray, start: NE, home: NE) -> FloatArray:
    """Straight-line length start -> tasks in order -> home, for each order (P, n)."""
    seq = pts[orders]
    p = orders.shape[0]
    full = np.concatenate([np.tile(np.array(start, float), (p, 1, 1)), seq,
                           np.tile(np.array(home, float), (p, 1, 1))], axis=1)
    return np.asarray(np.linalg.norm(np.diff(full, axis=1), axis=-1).sum(axis=1), dtype=float)


def _cheapest_insertion(orders: IntArray, table: TaskTable, start: NE, home: NE) -> IntArray:
    """Position (P,) at which inserting the last task of `table` lengthens each tour least."""
    p, n = orders.shape
    pts = table.pos0_ne
    new = pts[-1]
    seq = pts[orders] if n else np.zeros((p, 0, 2))
    full = np.concatenate([np.tile(np.array(start, float), (p, 1, 1)), seq,
                           np.tile(np.array(home, float), (p, 1, 1))], axis=1)
    a, b = full[:, :-1], full[:, 1:]
    delta = (np.linalg.norm(a - new, axis=-1) + np.linalg.norm(b - new, axis=-1)
             - np.linalg.norm(b - a, axis=-1))
    return np.asarray(np.argmin(delta, axis=1), dtype=np.intp)


def _two_opt(order: list[int], pts: FloatArray, start: NE, home: NE) -> list[int]:
    """2-opt and or-opt (move one task) on the open tour until no move shortens it."""
    best = list(order)
    n = len(best)
    if n < 2:
        return best

    def length(o: list[int]) -> float:
        return float(_tour_lengths(np.array([o], dtype=np.intp), pts, start, home)[0])

    best_len = length(best)
    improved = True
    while improved:
        improved = False
        cands: list[list[int]] = []
        for i in range(n - 1):
            for j in range(i + 1, n):
                cands.append(best[:i] + best[i:j + 1][::-1] + best[j + 1:])
        for i in range(n):
            rest = best[:i] + best[i + 1:]
            for j in range(n):
                if j != i:
                    cands.append([*rest[:j], best[i], *rest[j:]])
        lens = _tour_lengths(np.array(cands, dtype=np.intp), pts, start, home)
        k = int(np.argmin(lens))
        if lens[k] < best_len - 1e-9:
            best, best_len = cands[k], float(lens[k])
            improved = True
    return best


def _deadline_order(lo: FloatArray, hi: FloatArray, pts: FloatArray, start: NE) -> list[int]:
    """Earliest window end first (then earliest window start, then nearest the start)."""
    d = np.linalg.norm(pts - np.asarray(start, dtype=float), axis=1) if len(pts) else pts
    return sorted(range(len(pts)), key=lambda i: (float(hi[i]), float(lo[i]), float(d[i]), i))


def _heuristic_orders(pts: FloatArray, start: NE, home: NE) -> list[list[int]]:
    """Nearest-neighbour and cheapest-insertion tours, each improved by 2-opt/or-opt."""
    n = len(pts)
    if n == 0:
        return [[]]
    nn: list[int] = []
    here = np.array(start, dtype=float)
    left = set(range(n))
    while left:
        nxt = min(left, key=lambda i: (float(np.linalg.norm(pts[i] - here)), i))
        nn.append(nxt)
        left.discard(nxt)
        here = pts[nxt]
    ins: list[int] = []
    for i in sorted(range(n), key=lambda i: -float(np.linalg.norm(pts[i]))):
        cand = [[*ins[:j], i, *ins[j:]] for j in range(len(ins) + 1)]
        lens = _tour_lengths(np.array(cand, dtype=np.intp), pts[: n], start, home) \
            if ins else np.zeros(1)
        ins = cand[int(np.argmin(lens))]
    out: list[list[int]] = []
    for o in (nn, ins, _two_opt(nn, pts, start, home), _two_opt(ins, pts, start, home)):
        if o not in out:
            out.append(o)
    return out
