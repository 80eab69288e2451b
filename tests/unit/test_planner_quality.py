"""Quality bars of issue 3 with fixed seeds and generation budgets (about 30 s on one core).

`python -m bench.planner speed` measures ~150 generations per CPU second on this machine for
the paper's case, so the budgets here (40 generations for crossings, 10 for tours) are well
under the "1 s of planning" the bars are stated for; the bench reports the timed figures.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.planner.instances import (
    RADIUS_M,
    crossing,
    optimal_flown_tour_length,
    optimal_tour_length,
    tour,
    tour_lengths,
)
from bench.planner.visgraph import shortest_path
from ecops.planner import VehiclePlanner
from tests.unit.planner_checks import assert_flyable

CROSSING_GENERATIONS = 40
TOUR_GENERATIONS = 10


@pytest.mark.heavy
def test_crossings_are_flyable_and_near_the_visibility_graph_bound() -> None:
    ratios = []
    for inst in range(20):
        m, st = crossing(inst)
        bound, _ = shortest_path(st.ne, m.home_ne, [z.polygon_ne for z in m.no_fly], m.field_ne)
        for seed in (0, 1):
            p = VehiclePlanner(m, "uav1", np.random.default_rng(seed), start=st)
            plan = p.step(CROSSING_GENERATIONS)
            assert_flyable(plan, m)
            assert plan.length_m >= bound - 1e-6  # it is a lower bound
            ratios.append(plan.length_m / bound)
    assert np.median(ratios) <= 1.10, sorted(ratios)
    assert np.quantile(ratios, 0.9) <= 1.25, sorted(ratios)


@pytest.mark.heavy
def test_eight_target_tours_are_within_two_percent_of_exhaustive_search() -> None:
    flown_ok = euclid_ok = 0
    for inst in range(50):
        m, st = tour(inst)
        pts = np.array([t.position_ne for t in m.targets])
        p = VehiclePlanner(m, "uav1", np.random.default_rng(inst), start=st)
        p.set_tasks([t.id for t in m.targets])
        plan = p.step(TOUR_GENERATIONS)
        assert len(plan.task_order) == 8, plan.task_order
        # the flown path against the best flyable direct tour over all 8! orders
        flown_ok += plan.length_m <= 1.02 * optimal_flown_tour_length(pts, st, m.home_ne, RADIUS_M)
        # the visiting order against the straight-line optimum over all 8! orders
        order = np.array([[int(t[1:]) - 1 for t in plan.task_order]])
        length = float(tour_lengths(order, pts, st.ne, m.home_ne)[0])
        euclid_ok += length <= 1.02 * optimal_tour_length(pts, st.ne, m.home_ne)
    assert flown_ok >= 45, flown_ok
    assert euclid_ok >= 45, euclid_ok
