"""Planner behaviour: flyable best plans, determinism, persistence across cycles, new
information, marginal-value queries, and the objective's effect on the plan (windows, threats,
unprofitable targets). About 20 s on one core."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.planner.missions import box, make_mission, paper_like, target, threat
from ecops.mission import ObjectiveWeights
from ecops.planner import PlannerConfig, VehiclePlanner, VehicleState
from tests.unit.planner_checks import assert_flyable


def _planner(mission, seed: int = 0, start: VehicleState | None = None,  # type: ignore[no-untyped-def]
             config: PlannerConfig = PlannerConfig()) -> VehiclePlanner:  # noqa: B008
    return VehiclePlanner(mission, mission.vehicles[0].id, np.random.default_rng(seed), config,
                          start)


def test_paper_case_plan_is_flyable_and_visits_all_targets() -> None:
    m = paper_like()
    p = _planner(m, start=VehicleState(60.0, 100.0, 1.0))
    p.set_tasks(["t1", "t2", "t3"])
    for _ in range(10):  # ten planning cycles
        plan = p.step(10)
    assert_flyable(plan, m)
    assert sorted(plan.task_order) == ["t1", "t2", "t3"] and not plan.skipped
    assert set(plan.visit_times_s) == {"t1", "t2", "t3"}
    times = [plan.visit_times_s[t] for t in plan.task_order]
    assert times == sorted(times)
    assert plan.J > 250.0  # 3 x 100 reward, minus a few units of fuel
    assert plan.path_ne.shape == (plan.times_s.size, 2)
    assert np.allclose(plan.path_ne[-1], m.home_ne, atol=1e-6)
    assert np.all(np.diff(plan.times_s) > 0)


def test_same_seed_same_plan_other_seed_may_differ() -> None:
    m = paper_like()
    plans = []
    for seed in (7, 7):
        p = _planner(m, seed)
        p.set_tasks(["t1", "t2", "t3"])
        plans.append(p.step(15))
    a, b = plans
    assert a.task_order == b.task_order and a.J == b.J
    assert np.array_equal(a.path_ne, b.path_ne)


def test_plan_sampling_api() -> None:
    m = paper_like()
    p = _planner(m)
    p.set_tasks(["t2"])
    plan = p.step(5)
    times, ne = plan.sample_evenly_in_time(11)
    assert times[0] == plan.start.t_s and math.isclose(times[-1], plan.end_time_s)
    assert np.allclose(np.diff(times), np.diff(times)[0])
    assert np.allclose(ne[0], plan.start.ne) and np.allclose(ne[-1], m.home_ne, atol=1e-6)
    mid = plan.position_at(float(times[5]))
    assert np.allclose(mid, ne[5])
    _, dense = plan.sample_every(20.0)
    assert np.all(np.linalg.norm(np.diff(dense, axis=0), axis=1) <= 20.0 + 1e-9)
    geo = m.frame.to_geo(dense)
    assert geo.shape == dense.shape


def test_reroot_keeps_the_rest_of_the_plan() -> None:
    m = paper_like()
    p = _planner(m, seed=3)
    p.set_tasks(["t1", "t2", "t3"])
    before = p.step(30)
    t_commit = before.start.t_s + 40.0
    state = before.state_at(t_commit)
    p.reroot(state)
    after = p.best()
    assert after.start == state
    assert after.feasible
    # the remainder of the old plan is still in the population: no worse than before
    rest = before.length_m - 40.0 * before.speed_mps
    assert after.length_m <= rest + 1.0
    assert after.task_order == before.task_order
    for t in after.task_order:
        assert after.visit_times_s[t] == pytest.approx(before.visit_times_s[t], abs=2.0)
    assert_flyable(p.step(5), m)


def test_reroot_past_a_target_hands_it_to_the_committed_trajectory() -> None:
    m = paper_like()
    p = _planner(m, seed=4)
    p.set_tasks(["t1", "t2", "t3"])
    plan = p.step(20)
    first = plan.task_order[0]
    t_after = plan.visit_times_s[first] + 20.0
    p.reroot(plan.state_at(t_after))
    assert p.committed_tasks == (first,)
    assert first not in p.tasks
    assert sorted(p.best().task_order) == sorted(plan.task_order[1:])


def test_reroot_counts_the_visits_of_the_plan_that_was_committed() -> None:
    """The committed trajectory came from an earlier best; a task bought since may be on the
    new best's path before the commit point, but the aircraft flies the committed one: it was
    counted done and never flown (a fault run ended at the time limit that way)."""
    m = paper_like()
    p = _planner(m, seed=4)
    p.set_tasks(["t1", "t2", "t3"])
    plan = p.step(20)
    first, second = plan.task_order[0], plan.task_order[1]
    t_after = plan.visit_times_s[second] + 5.0
    committed = {first: plan.visit_times_s[first]}  # what the committed path was laid from
    p.reroot(plan.state_at(t_after), committed)
    assert p.committed_tasks == (first,)
    assert second in p.tasks  # still to plan: the committed path does not go there


def test_pop_up_target_is_valued_won_and_planned_without_restart() -> None:
    m = paper_like()
    p = _planner(m, seed=5)
    p.set_tasks(["t1", "t2"])
    base = p.step(20)
    popup = target("t9", (-300.0, -500.0), reward=80.0, appears_at_s=60.0)
    p.update_target(popup)
    gain = p.value_with("t9") - p.value_of(frozenset(p.tasks))
    assert 40.0 < gain < 80.0  # its reward minus the extra fuel
    p.set_tasks(["t1", "t2", "t9"])
    plan = p.step(20)
    assert "t9" in plan.task_order
    assert plan.J > base.J + 40.0
    assert_flyable(plan, m)
    p.remove_target("t9")
    assert "t9" not in p.tasks and "t9" not in p.best().task_order


def test_value_queries_are_consistent_and_cached() -> None:
    m = paper_like()
    p = _planner(m, seed=6)
    p.set_tasks(["t1", "t2"])
    best = p.step(20)
    assert p.value_of(frozenset({"t1", "t2"})) == best.J
    without = p.value_without("t2")
    assert 0.0 < best.J - without < 100.0
    values = p.values_with(["t3"])
    assert values["t3"] > best.J
    evals = p.evaluations
    assert p.value_with("t3") == values["t3"]
    assert p.evaluations == evals  # answered from the cache
    assert p.value_of(frozenset()) < 0.0  # only fuel to fly home
    p.step(5)
    evals = p.evaluations
    # the plan evolved but the world did not: the value found is still a flyable plan
    assert p.value_with("t3") >= values["t3"]
    assert p.value_without("t2") == without
    assert p.evaluations == evals
    queries = p.value_queries
    p.set_tasks(["t1"])  # a new holding: asked again, from its plans
    p.value_of(frozenset({"t1", "t2", "t3"}))
    assert p.value_queries == queries + 1
    moved = p.known_target("t3")
    p.update_target(target("t3", (moved.position_ne[0] + 400.0, moved.position_ne[1]),
                           reward=moved.reward))
    evals = p.evaluations
    p.value_of(frozenset({"t1", "t2", "t3"}))
    assert p.evaluations > evals  # a target moved: asked again


def test_insertion_and_removal_estimates_rank_like_the_planner() -> None:
    m = paper_like()
    p = _planner(m, seed=7)
    p.set_tasks(["t1"])
    p.step(20)
    evals = p.evaluations
    est = p.insertion_gains(["t2", "t3", "t1"])
    assert sorted(est) == ["t2", "t3"]  # an owned task is no candidate
    loss = p.removal_losses([frozenset({"t1"}), frozenset()])
    assert p.evaluations == evals  # no search, no scoring
    base = p.value_of(frozenset(p.tasks))
    exact = {t: p.value_with(t) - base for t in est}
    assert max(est, key=est.__getitem__) == max(exact, key=exact.__getitem__)
    for t in est:  # straight legs against the flown plan: within a few % of the reward
        assert abs(est[t] - exact[t]) < 0.1 * m.target(t).reward, (t, est[t], exact[t])
    assert loss[1] == 0.0
    assert abs(loss[0] - (base - p.value_of(frozenset()))) < 0.1 * m.target("t1").reward


def test_early_closing_window_is_visited_first() -> None:
    m = make_mission(targets=[
        target("near", (600.0, 0.0), reward=100.0),
        target("far", (-1200.0, 1200.0), reward=100.0, window_s=(0.0, 150.0)),
    ])
    p = _planner(m, seed=1, start=VehicleState(0.0, 0.0, 0.0))
    p.set_tasks(["near", "far"])
    plan = p.step(30)
    assert plan.task_order == ("far", "near")
    assert plan.visit_times_s["far"] <= 150.0
    # without the window the near one is first
    m2 = make_mission(targets=[target("near", (600.0, 0.0)), target("far", (-1200.0, 1200.0))])
    p2 = _planner(m2, seed=1, start=VehicleState(0.0, 0.0, 0.0))
    p2.set_tasks(["near", "far"])
    assert p2.step(30).task_order == ("near", "far")


def test_cheap_detour_beats_crossing_a_lethal_threat() -> None:
    m = make_mission(threats=[threat("x", (-750.0, 0.0), 200.0, 30.0, 0.9)])
    p = _planner(m, seed=2, start=VehicleState(-1500.0, 0.0, 0.0))
    plan = p.step(40)
    assert plan.survival > 0.97
    assert plan.length_m < 1500.0 * 1.4
    # crossing it is what the direct path does
    direct = _planner(m, seed=2, start=VehicleState(-1500.0, 0.0, 0.0))
    assert direct.best().survival < plan.survival


def test_target_worth_less_than_its_fuel_is_skipped() -> None:
    w = ObjectiveWeights(fuel_value=500.0)
    m = make_mission(weights=w, targets=[target("cheap", (1800.0, 1800.0), reward=2.0),
                                         target("good", (500.0, 0.0), reward=100.0)])
    p = _planner(m, seed=3)
    p.set_tasks(["cheap", "good"])
    plan = p.step(30)
    assert plan.task_order == ("good",)
    assert plan.skipped == ("cheap",)
    assert p.value_without("cheap") == pytest.approx(plan.J, abs=1.0)


def test_moving_target_is_intercepted() -> None:
    m = make_mission(targets=[target("m", (1200.0, -1200.0), velocity_mps=(0.0, 6.0))])
    p = _planner(m, seed=4)
    p.set_tasks(["m"])
    plan = p.step(20)
    assert "m" in plan.visit_times_s
    assert_flyable(plan, m)


def test_obstacle_field_plan_is_flyable() -> None:
    m = make_mission(
        targets=[target("a", (1500.0, 0.0)), target("b", (0.0, 1500.0))],
        no_fly_zones=[box("o1", 600, -300, 900, 300), box("o2", 400, 600, 800, 1100),
                      box("o3", -200, 700, 200, 900)],
    )
    p = _planner(m, seed=8, start=VehicleState(0.0, 0.0, math.pi))
    p.set_tasks(["a", "b"])
    plan = p.step(60)
    assert_flyable(plan, m)
    assert set(plan.task_order) == {"a", "b"}


def test_insertion_estimate_counts_the_window_it_makes_a_later_task_miss() -> None:
    # t1 (owned) is due by 80 s, 1.2 km out: just in time flying straight. t2 is due by
    # 60 s, off to the side: visited first it makes t1 late (worth nothing), visited after
    # t1 it is late itself. So it is worth about nothing to this vehicle, not its reward.
    m = make_mission(targets=(target("t1", (1200.0, 0.0), window_s=(0.0, 80.0)),
                              target("t2", (600.0, 700.0), window_s=(0.0, 60.0))),
                     start_ne=(0.0, 0.0))
    p = _planner(m, seed=3)
    p.set_tasks(["t1"])
    plan = p.step(20)
    assert "t1" in plan.task_order
    est = p.insertion_gains(["t2"])["t2"]
    exact = p.value_with("t2") - p.value_of(frozenset(p.tasks))
    assert est < 10.0  # not t2's 100 minus the fuel of the detour
    assert abs(est - exact) < 10.0, (est, exact)
