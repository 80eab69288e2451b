"""The daemon's planning glue (companion.planning): departure, marks at the targets, take-back."""

from __future__ import annotations

import asyncio
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.planning import (
    DEPART_CALLS,
    PlanningRunner,
    Worker,
    make_planner,
    to_trajectory,
)
from ecops.planner import VehicleState
from ecops.scenario import parse_scenario
from tests.integration.companion_harness import SCENARIOS

_PATH = SCENARIOS / "paper-fig13.toml"
FIG13 = parse_scenario(_PATH.read_text(), str(_PATH))


@pytest.mark.parametrize(("heading_deg", "seed"), [(90.0, 1001), (90.0, 1003), (270.0, 1000),
                                                   (0.0, 1000)])
def test_departure_keeps_t1_in_its_window_from_any_point_of_the_hold(heading_deg: float,
                                                                     seed: int) -> None:
    """Fig. 13 from the holding pattern: heading east, every seed the planner had from that
    state crossed a no-fly area or reached t3 before its window opened (the deadline order is
    t1, t3, t2), and the departure plan settled on t3, t2, t1 with t1 too late. A full reseed
    with every order of the three targets, from the departure state, fixes that."""
    v = make_planner(FIG13, "uav1", seed)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.planner.step(2)  # a short off-line phase
    v.set_tasks(frozenset({"t1", "t2", "t3"}))
    j = v.depart(VehicleState(150.0, 30.0, math.radians(heading_deg), 3.0, 1.0), 20)
    plan = v.planner.best()
    assert plan.task_order == ("t1", "t2", "t3") and plan.feasible, plan.task_order
    assert j > 290.0


def test_a_late_departure_keeps_the_task_the_off_line_plan_reached_while_holding() -> None:
    """A vehicle given its first task well after activation departs late: the off-line plan,
    rooted at the hold at mission time 0, reached the task (350 m ahead) before the departure
    time, and a plain re-rooting took those 20 s of holding as flown and the task as done by
    them. The departure plan then flew home without it while the market still counted it
    this vehicle's (a fault-test run: one UAV sold every task and the other ran out of time)."""
    lost = Path(__file__).parents[1] / "integration" / "data" / "faults-lost.toml"
    mission = parse_scenario(lost.read_text(), str(lost))
    v = make_planner(mission, "uav2", 2000)
    v.set_tasks(frozenset({"t2"}))
    v.planner.step(40)  # off-line, from the start at mission time 0
    assert v.planner.best().visit_times_s["t2"] < 21.6
    j = v.depart(VehicleState(176.9, -73.4, math.radians(37.2), 21.6, 1.0), 20)
    plan = v.planner.best()
    assert plan.task_order == ("t2",) and plan.feasible
    assert plan.visit_times_s["t2"] > 21.6 and j > 80.0
    assert "t2" in v.planner.tasks and not v.committed


def test_marks_are_at_the_targets() -> None:
    v = make_planner(FIG13, "uav1", 3)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.set_tasks(frozenset({"t1", "t2", "t3"}))
    v.planner.step(10)
    traj = to_trajectory(v.planner.best(), v.planner.known_target, FIG13.visit_radius_m)
    assert len(traj.marks_s) == len(v.planner.best().task_order) > 0
    targets = {tuple(np.round(FIG13.target(t).position_ne, 6)) for t in ("t1", "t2", "t3")}
    for q in traj.mark_ne:
        assert q is not None and tuple(np.round(q, 6)) in targets


def test_a_committed_target_not_visited_is_planned_again() -> None:
    v = make_planner(FIG13, "uav1", 1)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.set_tasks(frozenset({"t1", "t2", "t3"}))
    v.planner.step(20)
    assert v.planner.best().task_order[0] == "t1"  # the case under test: t1 is flown first
    visit = v.planner.best().visit_times_s["t1"]
    state = v.planner.best().state_at(visit + 20.0)  # the commit point is past t1
    v.reroot(state)
    assert "t1" in v.committed and "t1" not in v.planner.tasks
    v.retime(state.t_s + 15.0)  # the vehicle was held up: the planned visit moves too
    assert v.committed_at["t1"] == pytest.approx(visit + 15.0)
    assert v.take_back_overdue(visit + 15.0 + 29.0, 30.0, frozenset()) == []
    assert v.take_back_overdue(visit + 15.0 + 31.0, 30.0, frozenset({"t1"})) == []  # visited
    assert v.take_back_overdue(visit + 15.0 + 31.0, 30.0, frozenset()) == ["t1"]
    assert "t1" in v.planner.tasks and "t1" not in v.committed


def _departing_runner(speedup: float) -> tuple[Any, Worker, PlanningRunner, list[str]]:
    """A Fig. 13 planner holding t1-t3 on a worker whose calls are logged by name (`order`)."""
    v = make_planner(FIG13, "uav1", 1000)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.planner.step(2)
    v.set_tasks(frozenset({"t1", "t2", "t3"}))
    worker = Worker("test-brain")
    runner = PlanningRunner(v, worker, speedup=speedup, cpu_fraction=0.5)
    order: list[str] = []
    run = worker.run

    async def logged(fn: Any, *args: Any) -> Any:
        order.append(getattr(fn, "__name__", "?"))
        return await run(fn, *args)

    worker.run = logged  # type: ignore[method-assign]
    return v, worker, runner, order


def test_the_departure_leaves_the_worker_to_the_market_between_its_batches() -> None:
    """The departure evolves two copies of the population for 20 generations each. Done in one
    worker call, it held the worker — and with it the market's step, so a coordinator's
    heartbeat — for 1-2.4 s wall on a loaded machine, longer than the team's presence timeout:
    the coordinator's term went silent and another vehicle claimed one. In batches, a market
    step asked for meanwhile runs before the departure is over, and a task it sells or buys
    reaches the plan the departure keeps."""
    v, worker, runner, order = _departing_runner(speedup=5.0)

    def market_step() -> None:  # what the market may do mid-departure: sell t3
        v.set_tasks(frozenset({"t1", "t2"}))

    async def both() -> None:
        departing = asyncio.ensure_future(runner.tick(
            1.0, depart=VehicleState(150.0, 30.0, math.radians(90.0), 3.0, 1.0),
            depart_generations=20, depart_budget_sim_s=math.inf))
        while not order:  # the departure has begun
            await asyncio.sleep(0)
        await worker.run(market_step)
        await departing

    try:
        asyncio.run(both())
    finally:
        worker.close()
    departing = [i for i, name in enumerate(order) if name.startswith("depart")]
    assert order.index("market_step") < departing[-1]  # not after the whole departure
    assert order.count("depart_step") == DEPART_CALLS  # a quarter of the generations each
    assert v.planner.tasks == ("t1", "t2")  # the market's sale reached the plan kept
    assert set(v.planner.best().task_order) <= {"t1", "t2"}


def test_a_departure_out_of_budget_sends_the_vehicle_after_one_batch() -> None:
    """The vehicle circles while its departure evolves: past its budget (mission seconds, as
    wall time at the speed-up) it leaves with what one batch gave, never with none."""
    _, worker, runner, order = _departing_runner(speedup=10.0)
    try:
        result = asyncio.run(runner.tick(
            1.0, depart=VehicleState(150.0, 30.0, math.radians(90.0), 3.0, 1.0),
            depart_generations=20, depart_budget_sim_s=0.0))
    finally:
        worker.close()
    assert order.count("depart_step") == 1
    assert result is not None and set(result.task_order) == {"t1", "t2", "t3"}


def test_a_plan_still_gaining_crumbs_counts_as_converged() -> None:
    """An elitist evolution keeps finding gains of about 1e-5 of J every few generations long
    after the plan has settled; those must not hold the planner at its full budget (a holding
    daemon with three tasks did not back off in minutes: 300+ ticks)."""
    from companion.planning import IDLE_AFTER_TICKS

    v = make_planner(FIG13, "uav1", 1000)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.set_tasks(frozenset({"t1", "t2", "t3"}))
    worker = Worker("test-brain")
    # one batch of 10 generations per tick, about what a daemon's 5 Hz tick evolves
    runner = PlanningRunner(v, worker, speedup=1e6, cpu_fraction=0.5, batch_generations=10)
    seen: list[float] = []

    async def run() -> None:
        for _ in range(5 * IDLE_AFTER_TICKS):
            r = await runner.tick(1.0)
            assert r is not None
            seen.append(r.J)
            if runner.idle_ticks:
                return

    try:
        asyncio.run(run())
    finally:
        worker.close()
    assert runner.idle_ticks == 1, f"not converged after {len(seen)} ticks"
    # it gave up a thousandth of J at most in the ticks the count ran over...
    tail = seen[-IDLE_AFTER_TICKS - 1:]
    assert 0.0 <= tail[-1] - tail[0] <= 1e-3 * abs(tail[-1])
    # ...while it was still improving: a count reset by every gain would not have ended
    assert sum(later > earlier for earlier, later in itertools.pairwise(tail)) >= 2


def test_a_converged_plan_backs_off_and_any_change_brings_the_full_rate_back() -> None:
    """Holding with nothing changing, the planner stops spending its budget every tick once
    the plan no longer improves (a holding daemon used 56 % of a core); a change of tasks, or
    a re-rooting, makes the very next tick evolve again."""
    from companion.planning import IDLE_AFTER_TICKS, IDLE_MAX_BACKOFF

    v = make_planner(FIG13, "uav1", 1000)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.set_tasks(frozenset({"t2"}))
    worker = Worker("test-brain")
    runner = PlanningRunner(v, worker, speedup=1e6, cpu_fraction=0.5)  # one batch per tick

    async def ticks(n: int, **kw: Any) -> None:
        for _ in range(n):
            await runner.tick(1.0, **kw)

    async def until_idle() -> None:
        idle = runner.idle_ticks
        for _ in range(600):
            await runner.tick(1.0)
            if runner.idle_ticks > idle:
                return
        raise AssertionError("never converged")

    try:
        asyncio.run(until_idle())
        before_ticks, before_idle = runner.ticks, runner.idle_ticks
        asyncio.run(ticks(10 * IDLE_MAX_BACKOFF))
        evolved = runner.ticks - before_ticks  # every 2nd, 4th, 8th, then every 16th
        assert evolved <= 10 + 4 and runner.idle_ticks - before_idle == 160 - evolved
        # a re-rooting is never skipped, and starts the count again
        n = runner.ticks
        asyncio.run(ticks(IDLE_AFTER_TICKS, reroot=VehicleState(160.0, 0.0, 0.0, 5.0, 1.0)))
        assert runner.ticks == n + IDLE_AFTER_TICKS
        # the same tasks again are no change; other tasks are, from the very next tick
        asyncio.run(until_idle())
        v.set_tasks(frozenset({"t2"}))
        n, idle = runner.ticks, runner.idle_ticks
        asyncio.run(ticks(2))
        assert runner.ticks <= n + 1 and runner.idle_ticks >= idle + 1
        v.set_tasks(frozenset({"t3"}))
        n = runner.ticks
        asyncio.run(ticks(IDLE_AFTER_TICKS))
        assert runner.ticks == n + IDLE_AFTER_TICKS
    finally:
        worker.close()
