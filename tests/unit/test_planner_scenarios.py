"""The planner on the paper's scenario files (SPEC 2.6), one vehicle at a time (~10 s)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ecops.mission import Mission
from ecops.planner import VehiclePlanner, VehicleState
from ecops.scenario import parse_scenario
from tests.unit.planner_checks import assert_flyable

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _load(name: str) -> Mission:
    path = SCENARIOS / f"{name}.toml"
    return parse_scenario(path.read_text(), str(path))


@pytest.mark.parametrize("name", ["paper-fig11", "paper-fig12", "paper-fig13"])
def test_each_vehicle_can_fly_all_known_targets(name: str) -> None:
    m = _load(name)
    known = [t.id for t in m.known_targets(0.0)]
    for i, v in enumerate(m.vehicles):
        p = VehiclePlanner(m, v.id, np.random.default_rng(i))
        p.set_tasks(known)
        plan = p.step(60)
        assert_flyable(plan, m)
        assert plan.survival > 0.9
        assert set(plan.task_order) | set(plan.skipped) == set(known)
        assert plan.task_order, "visits nothing"


def test_fig12_pop_up_is_added_mid_flight() -> None:
    m = _load("paper-fig12")
    popup = next(t for t in m.targets if t.is_popup)
    v = m.vehicles[1]  # uav2 flies to t2, the target nearest the pop-up (the market's choice)
    p = VehiclePlanner(m, v.id, np.random.default_rng(0))
    p.set_tasks(["t2"])
    plan = p.step(30)
    # commit the plan up to the pop-up time, then learn about it
    state = plan.state_at(popup.appears_at_s)
    p.reroot(state)
    p.update_target(popup)
    assert p.value_with(popup.id) > p.value_of(frozenset(p.tasks)) + 0.5 * popup.reward
    p.set_tasks([*p.tasks, popup.id])
    after = p.step(30)
    assert popup.id in after.task_order
    assert after.start == state
    assert_flyable(after, m)


def test_state_at_is_on_the_plan() -> None:
    m = _load("paper-fig11")
    p = VehiclePlanner(m, m.vehicles[0].id, np.random.default_rng(2),
                       start=VehicleState(*m.vehicles[0].start_ne, heading_rad=1.0))
    p.set_tasks([m.targets[0].id])
    plan = p.step(20)
    s = plan.state_at(30.0)
    assert np.allclose((s.north_m, s.east_m), plan.position_at(30.0))
    assert s.fuel_fraction < 1.0 and s.t_s == 30.0
