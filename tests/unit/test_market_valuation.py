"""TourValuer: exact shortest tours for small bundles, a sane heuristic for large ones."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ecops.geo import GeoPoint
from ecops.market.valuation import TaskValuer, TourValuer
from ecops.mission import Target


def _valuer(rng: np.random.Generator, n: int) -> tuple[TourValuer, list[Target]]:
    v = TourValuer(
        (500.0, -300.0), (0.0, 0.0), speed_mps=20.0, endurance_s=1000.0, fuel_value=100.0
    )
    ts = [
        Target(
            f"t{i}",
            GeoPoint(0, 0),
            (float(rng.uniform(-3000, 3000)), float(rng.uniform(-3000, 3000))),
            reward=float(rng.uniform(10, 50)),
        )
        for i in range(n)
    ]
    for t in ts:
        v.update_target(t)
    return v, ts


def _brute(v: TourValuer, ts: list[Target]) -> float:
    start, home = np.array([500.0, -300.0]), np.zeros(2)
    best = float("inf")
    for perm in itertools.permutations(ts):
        pts = np.array([start, *(t.position_ne for t in perm), home])
        best = min(best, float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()))
    return sum(t.reward for t in ts) - 100.0 * best / 20_000.0


@pytest.mark.parametrize("seed", range(6))
def test_exact_dp_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    v, ts = _valuer(rng, 6)
    for k in (0, 1, 2, 4, 6):
        sub = ts[:k]
        assert v.value_of(frozenset(t.id for t in sub)) == pytest.approx(_brute(v, sub), abs=1e-9)


def test_route_visits_each_task_once_from_start_to_home() -> None:
    v, ts = _valuer(np.random.default_rng(1), 12)  # above the exact limit: heuristic
    ids = frozenset(t.id for t in ts)
    order, path = v.route(ids)
    assert sorted(order) == sorted(ids)
    assert path.shape == (14, 2)
    assert tuple(path[0]) == (500.0, -300.0) and tuple(path[-1]) == (0.0, 0.0)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    assert v.value_of(ids) == pytest.approx(sum(t.reward for t in ts) - 100.0 * length / 20_000.0)


def test_heuristic_is_close_to_exact_on_small_sets() -> None:
    from ecops.market import valuation

    rng = np.random.default_rng(5)
    for _ in range(10):
        pts = rng.uniform(-2000, 2000, size=(8, 2))
        exact, _ = valuation._held_karp(np.zeros(2), pts, np.zeros(2))
        heur, order = valuation._insertion_2opt(np.zeros(2), pts, np.zeros(2))
        assert sorted(order) == list(range(8))
        assert exact <= heur + 1e-9 <= exact * 1.10


def test_unknown_and_removed_tasks_are_ignored_and_it_is_a_task_valuer() -> None:
    v, _ts = _valuer(np.random.default_rng(2), 3)
    assert isinstance(v, TaskValuer)
    with_unknown = v.value_of(frozenset({"t0", "nope"}))
    assert with_unknown == v.value_of(frozenset({"t0"}))
    v.remove_target("t0")
    assert v.value_of(frozenset({"t0"})) == v.value_of(frozenset())


def test_out_of_fuel_costs_the_vehicle() -> None:
    v = TourValuer((0.0, 0.0), (0.0, 0.0), 10.0, 100.0, fuel_value=50.0, vehicle_value=500.0)
    v.update_target(Target("far", GeoPoint(0, 0), (3000.0, 0.0), reward=100.0))
    assert v.value_of(frozenset({"far"})) == pytest.approx(100.0 - 50.0 * 6.0 - 500.0)
