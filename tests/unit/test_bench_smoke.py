"""Smoke test of the benchmark harness (`python -m bench`): it runs on a tiny instance and
every solver's J is the one objective `bench.routing.evaluate` gives its routes. No timing."""

from __future__ import annotations

import importlib.util
import math

import pytest

from bench import alloc, anchors, auctions
from bench.alloc import Row
from bench.routing import RoutingInstance, evaluate, random_instance


def _have(mod: str) -> bool:
    return importlib.util.find_spec(mod) is not None


def test_evaluate_counts_rewards_once_and_loiters() -> None:
    import numpy as np

    inst = RoutingInstance("t", np.array([[0.0, 1800.0]]), np.array([[0.0, 900.0]]),
                           np.array([50.0]), np.array([[200.0, 260.0]]))
    j, ok = evaluate(inst, {0: [0]})
    # 900 m to the target (50 s), loiter to t = 200 s, 900 m home (50 s): 250 s of flight
    assert ok
    assert math.isclose(j, 50.0 - 300.0 * 250.0 / 900.0)
    late = RoutingInstance("t", inst.starts, inst.targets, inst.rewards, np.array([[10.0, 20.0]]))
    j2, _ = evaluate(late, {0: [0]})
    assert math.isclose(j2, -300.0 * 100.0 / 900.0)  # reached at 50 s: flown, not rewarded


def test_harness_row_scores_every_solver_with_the_one_objective() -> None:
    solvers = ["dp", "ours", "tour", "greedy", "cbba"]
    solvers += [s for s, m in (("milp", "highspy"), ("pyvrp", "pyvrp"), ("ortools", "ortools"))
                if _have(m)]
    row = Row("tiny", 2, 4, False, (3,), tuple(solvers), (0.1,))
    out = alloc.run_row(row, lambda _line: None)
    (inst_out,) = out["instances"]  # type: ignore[misc]
    inst = random_instance(3, 2, 4)
    results = inst_out["results"]
    assert len(results) >= 5
    for label, r in results.items():
        routes = {int(k): v for k, v in r["routes"].items()}
        j, ok = evaluate(inst, routes)
        assert math.isclose(r["J"], j, abs_tol=1e-9), label
        assert r["feasible"] == ok
        assert r["J"] <= inst_out["best"] + 1e-9
    # nobody beats the exact optimum
    assert math.isclose(results["exhaustive DP"]["J"], inst_out["best"], abs_tol=1e-6)


@pytest.mark.skipif(not _have("highspy"), reason="highspy (extra [bench]) not installed")
@pytest.mark.parametrize("windows", [False, True])
def test_milp_and_exhaustive_search_agree(windows: bool) -> None:
    inst = random_instance(7, 2, 5, windows)
    a = anchors.exact_dp(inst)
    b = anchors.milp(inst, time_limit_s=60.0)
    ja, _ = evaluate(inst, a.routes)
    jb, _ = evaluate(inst, b.routes)
    assert math.isclose(ja, jb, abs_tol=1e-4)


def test_cbba_and_greedy_give_conflict_free_positive_routes() -> None:
    inst = random_instance(5, 3, 9)
    for res in (auctions.greedy_auction(inst), auctions.cbba(inst)):
        seen = [t for r in res.routes.values() for t in r]
        assert len(seen) == len(set(seen)), res.solver
        j, ok = evaluate(inst, res.routes)
        assert ok
        assert j >= evaluate(inst, {})[0]  # never worse than everybody flying home
