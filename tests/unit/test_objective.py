"""The objective of SPEC 2.4 on hand-made sampled paths."""

from __future__ import annotations

import math

import numpy as np

from bench.planner.missions import box, make_mission, target, threat
from ecops.mission import ObjectiveWeights
from ecops.objective import Objective, TaskTable, inside_disc_probability

DS = 5.0


def _line(n0: float, e0: float, n1: float, e1: float) -> tuple[np.ndarray, np.ndarray, float]:
    length = math.hypot(n1 - n0, e1 - e0)
    s = np.arange(0.0, length + 1e-9, DS)
    f = s / length
    pos = np.stack([n0 + f * (n1 - n0), e0 + f * (e1 - e0)], axis=1)
    return pos, s, length


def _evaluate(mission, paths, t0: float = 0.0, fuel0: float = 1.0, tasks=None):  # type: ignore[no-untyped-def]
    vehicle = mission.vehicles[0]
    obj = Objective(mission, vehicle, DS)
    q = max(len(p[0]) for p in paths)
    pos = np.zeros((len(paths), q, 2))
    valid = np.zeros((len(paths), q), dtype=bool)
    for i, (pp, _, _) in enumerate(paths):
        pos[i, : len(pp)] = pp
        pos[i, len(pp):] = pp[-1]
        valid[i, : len(pp)] = True
    times = t0 + np.arange(q) * DS / vehicle.cruise_speed_mps
    total = np.array([p[2] for p in paths])
    table = TaskTable.of(mission.targets if tasks is None else tasks)
    return obj.evaluate(pos, valid, times, total, fuel0, table)


def test_inside_disc_probability_matches_monte_carlo() -> None:
    th = threat("x", (0.0, 0.0), 100.0, 40.0, 0.5)
    rng = np.random.default_rng(0)
    centres = rng.normal(0.0, 40.0, (200_000, 2))
    for d in (0.0, 60.0, 100.0, 150.0, 250.0):
        mc = float(np.mean(np.hypot(centres[:, 0] - d, centres[:, 1]) <= 100.0))
        assert abs(float(inside_disc_probability(th, np.array([d]))[0]) - mc) < 0.005, d


def test_crossing_a_certain_threat_kills_with_its_lethality() -> None:
    m = make_mission(threats=[threat("x", (500.0, 0.0), 100.0, 0.0, 0.5)])
    ev = _evaluate(m, [_line(0, 0, 1000, 0), _line(0, 300, 1000, 300)])
    assert abs(ev.survival[0] - 0.5) < 0.02
    assert ev.survival[1] == 1.0
    # loss of the vehicle is costed at alpha_V = 500
    assert ev.J[0] < ev.J[1] - 0.45 * 500


def test_uncertain_threat_is_felt_beyond_its_radius() -> None:
    m = make_mission(threats=[threat("x", (500.0, 0.0), 100.0, 80.0, 0.5)])
    ev = _evaluate(m, [_line(0, 150, 1000, 150), _line(0, 400, 1000, 400)])
    assert 0.8 < ev.survival[0] < 0.99
    assert ev.survival[1] > ev.survival[0]


def test_fuel_cost_and_loss_formulas() -> None:
    w = ObjectiveWeights(vehicle_value=500.0, fuel_value=50.0, loss_scale=2.0)
    m = make_mission(weights=w, targets=[target("t1", (1000.0, 0.0), reward=100.0)])
    path = _line(0, 0, 1000, 0)
    ev = _evaluate(m, [path], fuel0=0.8)
    used = 1000.0 / 18.0 / 3600.0
    assert math.isclose(ev.fuel_used[0], 1.0 - (0.8 - used), rel_tol=1e-9)
    assert math.isclose(ev.J[0], 100.0 - 50.0 * ev.fuel_used[0], rel_tol=1e-9)
    assert math.isclose(ev.loss[0], 2.0 * (1.0 - ev.J[0] / 100.0), rel_tol=1e-9)  # eq. (11)
    ev0 = _evaluate(m, [path], fuel0=0.8, tasks=[])
    assert math.isclose(ev0.loss[0], 2.0 * (1.0 - ev0.J[0] / 500.0), rel_tol=1e-9)  # eq. (15)


def test_time_window_weights_the_visit() -> None:
    w = ObjectiveWeights(out_of_window_fraction=0.2)
    inside = target("a", (1000.0, 0.0), reward=100.0, window_s=(0.0, 100.0))
    late = target("b", (1000.0, 0.0), reward=100.0, window_s=(0.0, 30.0))
    m = make_mission(weights=w, targets=[inside, late])
    ev = _evaluate(m, [_line(0, 0, 1000, 0)])  # arrives at ~53 s
    assert np.allclose(ev.task_score[0], [100.0, 20.0], atol=1e-9)
    assert abs(ev.visit_time_s[0, 0] - (1000.0 - 50.0) / 18.0) < 1.0  # within 50 m of it


def test_moving_target_is_met_where_it_will_be() -> None:
    # target moving east at 5 m/s from (1000, -500): reaches (1000, 0) at t = 100 s
    mover = target("m", (1000.0, -500.0), velocity_mps=(0.0, 5.0))
    m = make_mission(targets=[mover])
    # flying 1800 m at 18 m/s, passing (1000, 0) at ~55 s: the target is then 225 m west
    early = _evaluate(m, [_line(0, 0, 1800, 0)])
    assert np.isnan(early.visit_time_s[0, 0])
    # loiter-free path that arrives at (1000, 0) at ~98 s: goes out east first
    pos1, _, l1 = _line(0, 0, 0, 600)
    pos2, _, l2 = _line(0, 600, 1000, 0)
    pos = np.concatenate([pos1, pos2])
    ev = _evaluate(m, [(pos, None, l1 + l2)])
    assert not np.isnan(ev.visit_time_s[0, 0])
    assert ev.task_score[0, 0] == 100.0


def test_hard_constraints_rank_below_any_feasible_plan() -> None:
    m = make_mission(no_fly_zones=[box("o", 400, -100, 600, 100)],
                     threats=[threat("x", (500.0, 300.0), 100.0, 10.0, 0.99)])
    through_zone = _line(0, 0, 1000, 0)
    through_threat = _line(0, 300, 1000, 300)
    outside_field = _line(0, 0, 2500, 0)
    ev = _evaluate(m, [through_zone, through_threat, outside_field])
    assert list(ev.feasible) == [False, True, False]
    assert ev.survival[1] < 0.05
    assert ev.rank_key[1] > ev.rank_key[0] and ev.rank_key[1] > ev.rank_key[2]
    # too little fuel for the path is infeasible too
    ev = _evaluate(m, [through_threat], fuel0=0.01)
    assert not ev.feasible[0]


def test_sample_margin_makes_grazing_a_corner_infeasible() -> None:
    # samples every 5 m; a path passing 1 m from a corner is inside the dilated zone
    m = make_mission(no_fly_zones=[box("o", 400, 1.0, 600, 200)], no_fly_margin_m=0.0)
    ev = _evaluate(m, [_line(0, 0, 1000, 0), _line(0, -10, 1000, -10)])
    assert list(ev.feasible) == [False, True]


def test_no_fly_margin_keeps_paths_clear_of_areas_and_the_field_edge() -> None:
    # 30 m from the zone is fine without a margin, infeasible with 40 m; 60 m is fine with it
    zone = [box("o", 400, 30.0, 600, 200)]
    paths = [_line(0, 0, 1000, 0), _line(0, -30, 1000, -30)]
    assert list(_evaluate(make_mission(no_fly_zones=zone, no_fly_margin_m=0.0),
                          paths).feasible) == [True, True]
    assert list(_evaluate(make_mission(no_fly_zones=zone, no_fly_margin_m=40.0),
                          paths).feasible) == [False, True]
    # the field edge (north at 2000 m) the same way
    edge = [_line(1900, -500, 1900, 500), _line(1975, -500, 1975, 500)]
    assert list(_evaluate(make_mission(no_fly_margin_m=40.0), edge).feasible) == [True, False]
