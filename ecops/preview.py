"""The operator's plan preview (SPEC 5.3): trading + planning to convergence, in memory.

`plan_mission(mission, seed)` runs the whole market protocol between one `MarketNode` per
vehicle in the fleet harness (real codec, simulated clock and network), each vehicle valuing
bids with its own evolutionary planner, until the market has converged; then polishes every
vehicle's plan and returns the allocation, the routes and the objective as the JSON object of
SPEC 5.3 (`PlanPreview.to_json`). Pop-up targets (`appears_at_s > 0`) are left out.

Deterministic for a seed. A wall-clock budget can be imposed by passing `clock` (a callable
returning seconds, e.g. `time.monotonic`) with `budget_s`: `ecops` itself reads no clock. The
budget is checked before every value query, planning step and market event: once it is spent
no more work is handed out, the market stops where it is (not converged) and each vehicle keeps
the best plan it has for the tasks it holds; targets nobody holds yet are listed `unassigned`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from ecops.fleet import Fleet, NetConfig
from ecops.market.config import MarketConfig
from ecops.market.planner_valuer import PlannerValuer
from ecops.market.tasks import spec_of
from ecops.mission import Mission, Target
from ecops.planner import Plan, PlannerConfig, VehiclePlanner

ROUTE_STEP_M = 15.0
"""Route points are at most this far apart (SPEC 5.3 asks <= 20 m; a 15 m chord of a 60 m
radius turn is 0.5 m from the arc)."""


@dataclass(frozen=True)
class PreviewConfig:
    market: MarketConfig = field(
        # Planner values carry search noise: a trade must gain a little more than that.
        # The initial auction awards every non-conflicting best bid of a round (one task per
        # vehicle per round, each at the price its winner valued it from what it held): n
        # targets take about n / vehicles rounds instead of n, and trading refines it.
        default_factory=lambda: MarketConfig(min_gain=0.5, quiet_rounds=2,
                                             alloc_awards_per_round=0)
    )
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    plan_every_s: float = 0.25  # simulated planning cycle between market messages
    generations_per_cycle: int = 3
    polish_generations: int = 60  # per vehicle, once the market has converged
    # Candidates each vehicle values exactly per phase, ranked by its planner's cheap
    # estimates (`MarketConfig.value_shortlist`); None: 1 unless a target has a time window
    # (the estimates model no loitering and rank badly then), else every candidate.
    value_shortlist: int | None = None
    max_market_s: float = 120.0  # simulated; the market normally converges in a few seconds


@dataclass(frozen=True)
class PlanPreview:
    scenario: str
    assignments: Mapping[str, tuple[str, ...]]  # visiting order
    routes: Mapping[str, list[list[float]]]  # lat/lon polylines, start -> targets -> home
    per_vehicle_j: Mapping[str, float]
    planning_time_s: float
    plans: Mapping[str, Plan]
    converged: bool
    market: Mapping[str, float | int]  # rounds, messages, bytes, sim seconds to converge
    skipped: Mapping[str, tuple[str, ...]]
    unassigned: tuple[str, ...] = ()  # known targets the market had not allocated (budget)

    @property
    def j(self) -> float:
        return float(sum(self.per_vehicle_j.values()))

    def to_json(self) -> dict[str, object]:
        """The SPEC 5.3 object (plus the additive keys `market`, `feasible`, `skipped`)."""
        return {
            "scenario": self.scenario,
            "assignments": {v: list(ts) for v, ts in self.assignments.items()},
            "routes": dict(self.routes),
            "objective": {
                "J": round(self.j, 3),
                "per_vehicle": {v: round(j, 3) for v, j in self.per_vehicle_j.items()},
            },
            "planning_time_s": round(self.planning_time_s, 3),
            "feasible": {v: p.feasible for v, p in self.plans.items()},
            "skipped": {v: list(ts) for v, ts in self.skipped.items()},
            "unassigned": list(self.unassigned),
            "market": dict(self.market),
        }


STALL_STEPS = 2
"""During the market, a vehicle's planner stops stepping after this many planning steps in a
row that did not improve its plan, until what it holds changes."""


class _BudgetSpent(Exception):
    """The planning budget ran out in the middle of a market event."""


class _Budgeted:
    """A vehicle's `PlannerValuer` that takes no new work once the budget is spent: a value
    query or a planning step then raises `_BudgetSpent`, which ends the market run (the fleet
    is not run again, so the event it interrupts is never resumed)."""

    def __init__(self, inner: PlannerValuer, spent: Callable[[], bool]) -> None:
        self.inner = inner
        self.spent = spent
        self.steps = 0  # planning steps run during the market (work count)
        self._held: frozenset[str] = frozenset()
        self._stalled = 0  # steps in a row that did not improve the plan for `_held`

    def value_of(self, task_ids: frozenset[str]) -> float:
        if self.spent():
            raise _BudgetSpent
        return self.inner.value_of(task_ids)

    def insertion_gains(self, candidates: Iterable[str]) -> dict[str, float]:
        if self.spent():
            raise _BudgetSpent
        return self.inner.insertion_gains(candidates)

    def removal_losses(self, bundles: Iterable[frozenset[str]]) -> list[float]:
        if self.spent():
            raise _BudgetSpent
        return self.inner.removal_losses(bundles)

    def update_target(self, target: Target) -> None:
        self.inner.update_target(target)

    def remove_target(self, target_id: str) -> None:
        self.inner.remove_target(target_id)

    def set_tasks(self, task_ids: frozenset[str]) -> None:
        self.inner.set_tasks(task_ids)

    def step(self, generations: int) -> Plan:
        if self.spent():
            raise _BudgetSpent
        owned = self.inner.owned
        if owned != self._held:
            self._held, self._stalled = owned, 0
        if not owned or self._stalled >= STALL_STEPS:
            # nothing to plan for yet (the flight home is polished once the market is done),
            # or the plan for this holding stopped improving: the planner backs off until
            # the holding changes, and the final polish takes it from there
            return self.inner.plan()
        before = self.inner.plan().J
        self.steps += 1
        stepped = self.inner.step(generations)
        improved = before < stepped.J
        self._stalled = 0 if improved else self._stalled + 1
        return stepped


def plan_mission(
    mission: Mission,
    seed: int = 0,
    *,
    config: PreviewConfig | None = None,
    budget_s: float | None = None,
    clock: Callable[[], float] | None = None,
) -> PlanPreview:
    cfg = config or PreviewConfig()
    t0 = clock() if clock is not None else 0.0

    def over_budget() -> bool:
        return budget_s is not None and clock is not None and clock() - t0 >= budget_s

    roster = tuple(v.id for v in mission.vehicles)
    shortlist = cfg.value_shortlist
    if shortlist is None:
        shortlist = 0 if any(t.window_s is not None for t in mission.targets) else 1
    market = replace(cfg.market, value_shortlist=shortlist)
    seeds = np.random.SeedSequence(seed).spawn(len(roster) + 1)
    rngs = {v: np.random.default_rng(s) for v, s in zip(roster, seeds, strict=False)}
    # Not a factory: one planner per vehicle, made once (a restarted node would get a fresh one).
    valuers = {
        v: PlannerValuer(VehiclePlanner(mission, v, rngs[v], cfg.planner)) for v in roster
    }
    budgeted = {v: _Budgeted(valuers[v], over_budget) for v in roster}
    fleet = Fleet(
        roster,
        lambda v: budgeted[v],
        np.random.default_rng(seeds[-1]),
        market,
        NetConfig(presence_timeout_s=market.presence_timeout_s),
    )
    fleet.enable_planning(cfg.plan_every_s, cfg.generations_per_cycle)
    known = mission.known_targets(0.0)
    fleet.load(0.0, mission.name, [spec_of(t) for t in known])
    converged = False
    t = 0.0
    try:
        while t < cfg.max_market_s and not over_budget():
            t = min(t + 1.0, cfg.max_market_s)
            if fleet.run_until_quiet(t, stop=over_budget):
                converged = True
                break
    except _BudgetSpent:
        pass
    coordinator = fleet.coordinator()
    market_s = fleet.now
    allocation = {v: fleet.nodes[v].owned(fleet.now) for v in roster}
    plans: dict[str, Plan] = {}
    for v in roster:
        val = valuers[v]
        val.set_tasks(allocation[v])
        done = 0
        while done < cfg.polish_generations and not over_budget():
            val.step(10)
            done += 10
        best = val.plan()
        if best.skipped and not over_budget():
            # The market gave it these tasks because visiting them pays; a population stuck
            # on skipping one gets it re-inserted (visited) everywhere and evolves once more.
            val.set_tasks(allocation[v] - frozenset(best.skipped))
            val.set_tasks(allocation[v])
            val.step(max(cfg.polish_generations, 10))
            if val.plan().J < best.J:
                val.step(max(cfg.polish_generations, 10))
        plans[v] = max((best, val.plan()), key=lambda p: (p.feasible, p.J))
    held = frozenset().union(*allocation.values())
    unassigned = tuple(sorted(t.id for t in known if t.id not in held))
    routes = {v: _latlon(mission, p) for v, p in plans.items()}
    elapsed = (clock() - t0) if clock is not None else 0.0
    return PlanPreview(
        scenario=mission.name,
        assignments={v: p.task_order for v, p in plans.items()},
        routes=routes,
        per_vehicle_j={v: float(p.J) for v, p in plans.items()},
        planning_time_s=elapsed,
        plans=plans,
        converged=converged,
        market={
            "converged": converged,
            "rounds": 0 if coordinator is None else coordinator.coordinator.round,
            "messages": fleet.stats.messages,
            "bytes": fleet.stats.bytes,
            "sim_time_s": round(market_s, 3),
        },
        skipped={v: p.skipped for v, p in plans.items()},
        unassigned=unassigned,
    )


def _latlon(mission: Mission, plan: Plan) -> list[list[float]]:
    step = ROUTE_STEP_M if plan.length_m > 0 else 1.0
    _, ne = plan.sample_every(step)
    ll = mission.frame.to_geo(ne)
    return [[round(float(a), 7), round(float(b), 7)] for a, b in ll if math.isfinite(a)]
