"""Allocation + sequencing rows: every solver on the same instances, scored by one function.

A row is (vehicles, targets, windows, seeds, solvers). Each solver returns routes only; the
score is `bench.routing.evaluate`; J / best divides by the best J any solver (or the proven
MILP optimum) reached on that instance. A solver whose extra is not installed is skipped and
named in the row's `missing` list.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bench import anchors, auctions, ours
from bench.routing import Result, RoutingInstance, evaluate, random_instance, score

Solver = Callable[[RoutingInstance, int], Result]


@dataclass(frozen=True)
class Row:
    name: str
    vehicles: int
    targets: int
    windows: bool
    seeds: tuple[int, ...]
    solvers: tuple[str, ...]
    budgets_s: tuple[float, ...] = (1.0, 10.0)


NEEDS = {"milp": "highspy", "pyvrp": "pyvrp", "ortools": "ortools"}


def solvers_for(row: Row) -> list[tuple[str, Solver]]:
    out: list[tuple[str, Solver]] = []
    for s in row.solvers:
        if s == "ours":
            out.append(("market + planner", lambda i, seed: ours.market_planner(i, seed)))
        elif s == "ours_fast":
            out.append(("market + planner (all awards/round)",
                        lambda i, seed: ours.market_planner(i, seed, awards_per_round=0)))
        elif s == "tour":
            out.append(("market + tour valuer", lambda i, seed: ours.market_tour(i, seed)))
        elif s == "greedy":
            out.append(("greedy auction", lambda i, seed: auctions.greedy_auction(i)))
        elif s == "cbba":
            out.append(("CBBA", lambda i, seed: auctions.cbba(i)))
        elif s == "dp":
            out.append(("exhaustive DP", lambda i, seed: anchors.exact_dp(i)))
        elif s == "milp":
            out.append(("MILP (HiGHS)", lambda i, seed: anchors.milp(i)))
        elif s == "pyvrp":
            for b in row.budgets_s:
                out.append((f"PyVRP {b:g} s",
                            lambda i, seed, b=b: anchors.pyvrp_solve(i, b, seed)))  # type: ignore[misc]
        elif s == "ortools":
            for b in row.budgets_s:
                out.append((f"OR-Tools {b:g} s",
                            lambda i, seed, b=b: anchors.ortools_solve(i, b)))  # type: ignore[misc]
    return out


def available(row: Row) -> tuple[Row, list[str]]:
    """The row without the solvers whose extra is not installed, and their names."""
    missing = [s for s in row.solvers
               if s in NEEDS and importlib.util.find_spec(NEEDS[s]) is None]
    return (Row(row.name, row.vehicles, row.targets, row.windows, row.seeds,
                tuple(s for s in row.solvers if s not in missing), row.budgets_s), missing)


def run_instance(row: Row, seed: int) -> dict[str, object]:
    """Every solver of `row` on its instance `seed`, scored by the one objective."""
    row, _ = available(row)
    inst = random_instance(seed, row.vehicles, row.targets, row.windows)
    results: dict[str, dict[str, object]] = {}
    for label, fn in solvers_for(row):
        r = score(inst, fn(inst, seed))
        results[label] = {"J": r.J, "feasible": r.feasible, "cpu_s": r.cpu_s,
                          "wall_s": r.wall_s, "rounds": r.rounds, "messages": r.messages,
                          "visited": sum(len(v) for v in r.routes.values()),
                          "routes": {str(k): v for k, v in r.routes.items()}, **r.extra}
    best = max(float(v["J"]) for v in results.values() if v["feasible"])  # type: ignore[arg-type]
    home, _ = evaluate(inst, {})  # everybody straight home: the floor of any solution
    for v in results.values():
        j = float(v["J"])  # type: ignore[arg-type]
        # J / best is the bars' measure (NaN if best <= 0); the gain ratio is the share of
        # the improvement over flying straight home, defined on every instance
        v["ratio"] = j / best if v["feasible"] and best > 0 else (0.0 if best > 0 else np.nan)
        v["gain_ratio"] = ((j - home) / (best - home) if v["feasible"] and best > home
                           else (1.0 if best <= home else 0.0))
    return {"seed": seed, "name": inst.name, "best": best, "home_J": home, "results": results}


def instance_line(out: dict[str, object]) -> str:
    results: dict[str, dict[str, object]] = out["results"]  # type: ignore[assignment]
    return f"  {out['name']}: best J {float(out['best']):8.1f}  " + "  ".join(  # type: ignore[arg-type]
        f"{k.split(' (')[0][:14]}={float(v['ratio']):.3f}" for k, v in results.items())  # type: ignore[arg-type]


def row_result(row: Row, instances: list[dict[str, object]]) -> dict[str, object]:
    _, missing = available(row)
    return {"row": row.__dict__, "missing": missing, "instances": instances}


def run_row(row: Row, log: Callable[[str], None]) -> dict[str, object]:
    instances = []
    for seed in row.seeds:
        instances.append(run_instance(row, seed))
        log(instance_line(instances[-1]))
    return row_result(row, instances)
