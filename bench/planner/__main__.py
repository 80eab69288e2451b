"""Planner benchmark: `python -m bench.planner {speed,paths,tour,all}` (CPU time, one core).

(`python -m bench.planner market ...` runs the market benchmark, `bench.planner.market`.)

* `speed`: the paper's case (3 targets, 3 no-fly areas): generations per second, ms per
  generation, generations that fit a 100 ms planning cycle, ms per marginal-value query.
* `paths`: start -> home crossings of random obstacle fields (`bench.planner.instances`): best
  path length over the visibility-graph lower bound after 0.1 s / 1 s / 5 s of planning
  (median, 90th percentile, worst), with the generations each budget took.
* `speed` also prices the separation term (docs/separation.md section 2): ms per generation
  with 0, 1 and 3 peers' committed plans crossing the field at the vehicle's own height (the
  term is computed), and with 3 a vertical minimum away (left out: the cost of distinct
  layers).
* `tour`: 8 targets, no obstacles: share of instances whose visiting order is within 2 % of the
  exhaustive optimum (all 8! orders), and after how many generations.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from bench.planner.instances import (
    RADIUS_M,
    crossing,
    optimal_flown_tour_length,
    optimal_tour_length,
    tour,
    tour_lengths,
)
from bench.planner.missions import paper_like
from bench.planner.visgraph import shortest_path
from ecops.mission import Mission
from ecops.planner import PlannerConfig, VehiclePlanner, VehicleState
from ecops.scenario import parse_scenario
from ecops.separation.tracks import TimedPath


def _out(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _scenario(name: str) -> Mission | None:
    path = Path(__file__).resolve().parents[2] / "scenarios" / f"{name}.toml"
    return parse_scenario(path.read_text(), str(path)) if path.exists() else None


def bench_speed(seconds: float = 3.0) -> None:
    fig11 = _scenario("paper-fig11")
    if fig11 is not None:
        _speed(fig11, "paper-fig11 (3 targets, 2 no-fly + 1 threat)", seconds)
    _speed(paper_like(), "paper-like (3 targets, 3 no-fly)", seconds)
    if fig11 is not None:
        _separation_speed(fig11, seconds)


def _crossing_peers(m: Mission, n: int, alt_m: float) -> list[TimedPath]:
    """`n` peers' committed plans: straight through the field's centre at 18 m/s, each at
    another bearing, for the first 300 s of mission time, at `alt_m`."""
    pts = np.asarray(m.field_ne, dtype=float)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    half = 0.5 * float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    out = []
    for k in range(n):
        b = math.pi * (k + 0.5) / max(n, 1)
        d = np.array([math.cos(b), math.sin(b)])
        t = np.linspace(0.0, 300.0, 31)
        ne = centre - half * d + np.outer(t * 18.0, d)
        out.append(TimedPath.straight(t, ne, alt_m, label=f"peer{k}"))
    return out


def _separation_speed(m: Mission, seconds: float) -> None:
    v = m.vehicles[0]
    layer = m.layer_height_m(v.id)
    _out("speed: separation term, paper-fig11 (ms/generation, the same seed)")
    for label, n, alt in (("no peers", 0, layer), ("1 peer, same height", 1, layer),
                          ("3 peers, same height", 3, layer),
                          ("3 peers, a vertical minimum away", 3,
                           layer + m.safety.min_vertical_m)):
        p = VehiclePlanner(m, v.id, np.random.default_rng(0),
                           start=VehicleState(v.start_ne[0], v.start_ne[1], 1.0))
        p.set_tasks([t.id for t in m.known_targets(0.0)][:3])
        p.set_peers(_crossing_peers(m, n, alt))
        p.step(5)
        t0 = time.process_time()
        g0 = p.generations
        while time.process_time() - t0 < seconds:
            p.step(5)
        dt = time.process_time() - t0
        plan = p.best()
        _out(f"  {label}: {1000.0 * dt / (p.generations - g0):.2f} ms/generation; "
             f"J={plan.J:.1f} feasible={plan.feasible}")


def _speed(m: Mission, label: str, seconds: float) -> None:
    v = m.vehicles[0]
    p = VehiclePlanner(m, v.id, np.random.default_rng(0),
                       start=VehicleState(v.start_ne[0], v.start_ne[1], 1.0))
    p.set_tasks([t.id for t in m.known_targets(0.0)][:3])
    p.step(5)
    t0 = time.process_time()
    g0 = p.generations
    while time.process_time() - t0 < seconds:
        p.step(5)
    dt = time.process_time() - t0
    gens = p.generations - g0
    per_gen_ms = 1000.0 * dt / gens
    _out(f"speed: {label}, mu={p.config.mu} lambda={p.config.lam}")
    _out(f"  {gens / dt:.0f} generations/s, {per_gen_ms:.2f} ms/generation "
         f"({p.config.lam} evaluations each, {1000 * dt / (gens * p.config.lam):.3f} ms/eval)")
    _out(f"  a 100 ms cycle holds {int(100.0 / per_gen_ms)} generations")
    for cycle_gens in (10, 20):
        t0 = time.process_time()
        for _ in range(10):
            p.step(cycle_gens)
            plan = p.best()
        ms = 100.0 * (time.process_time() - t0)
        _out(f"  cycle of {cycle_gens} generations + best(): {ms:.1f} ms CPU; "
             f"J={plan.J:.1f} feasible={plan.feasible}")
    # one reroot per cycle, as the daemon does
    t0 = time.process_time()
    for _ in range(10):
        plan = p.best()
        p.reroot(plan.state_at(plan.start.t_s + 2.0))
        p.step(10)
    _out(f"  cycle of reroot + 10 generations: {100.0 * (time.process_time() - t0):.1f} ms CPU")
    first, last = p.tasks[0], p.tasks[-1]
    p.set_tasks(p.tasks[:-1])
    p.step(10)
    t0 = time.process_time()
    n = 0
    for _ in range(5):
        p.step(1)
        p.value_with(last)
        p.value_without(first)
        n += 2
    ms = 1000.0 * (time.process_time() - t0) / n
    _out(f"  marginal-value query: {ms:.1f} ms CPU each (one step between queries)")


def bench_paths(instances: int, seeds: int, budgets_s: tuple[float, ...]) -> None:
    _out(f"paths: {instances} crossings x {seeds} seeds, budgets {budgets_s} s CPU")
    ratios = np.full((instances * seeds, len(budgets_s)), np.nan)
    gens = np.zeros((instances * seeds, len(budgets_s)))
    row = 0
    for inst in range(instances):
        m, st = crossing(inst)
        lb, _ = shortest_path(st.ne, m.home_ne, [z.polygon_ne for z in m.no_fly], m.field_ne)
        for seed in range(seeds):
            t0 = time.process_time()
            p = VehiclePlanner(m, "uav1", np.random.default_rng(seed), start=st)
            for j, budget in enumerate(budgets_s):
                while time.process_time() - t0 < budget:
                    p.step(1)
                plan = p.best()
                ratios[row, j] = plan.length_m / lb if plan.feasible else np.inf
                gens[row, j] = p.generations
            row += 1
        worst = " ".join(f"{r:.3f}" for r in ratios[row - seeds:row].max(axis=0))
        _out(f"  instance {inst:2d}: {len(m.no_fly)} zones, bound {lb:6.0f} m, "
             f"ratio {worst} (worst seed)")
    for j, budget in enumerate(budgets_s):
        r = ratios[:, j]
        _out(f"  after {budget:>4} s ({np.median(gens[:, j]):.0f} generations): "
             f"median {np.median(r):.3f}, p90 {np.quantile(r, 0.9):.3f}, worst {r.max():.3f}, "
             f"feasible {np.isfinite(r).mean():.0%}")


def bench_tour(instances: int, generations: tuple[int, ...]) -> None:
    _out(f"tour: {instances} instances of 8 targets, no obstacles, r_min {RADIUS_M:.0f} m")
    flown = np.zeros((instances, len(generations)), dtype=bool)
    euclid = np.zeros((instances, len(generations)), dtype=bool)
    t0 = time.process_time()
    for inst in range(instances):
        m, st = tour(inst)
        pts = np.array([t.position_ne for t in m.targets])
        best_euclid = optimal_tour_length(pts, st.ne, m.home_ne)
        best_flown = optimal_flown_tour_length(pts, st, m.home_ne, RADIUS_M)
        p = VehiclePlanner(m, "uav1", np.random.default_rng(inst), PlannerConfig(), st)
        p.set_tasks([t.id for t in m.targets])
        for j, g in enumerate(generations):
            plan = p.step(g - p.generations) if g > p.generations else p.best()
            order = np.array([[int(t[1:]) - 1 for t in plan.task_order]])
            found = float(tour_lengths(order, pts, st.ne, m.home_ne)[0])
            complete = len(plan.task_order) == 8
            euclid[inst, j] = complete and found <= 1.02 * best_euclid
            flown[inst, j] = complete and plan.length_m <= 1.02 * best_flown
    for j, g in enumerate(generations):
        _out(f"  after {g:3d} generations: flown path within 2% of the best flyable tour "
             f"(8! orders) on {flown[:, j].mean():.0%}; order within 2% of the straight-line "
             f"optimum on {euclid[:, j].mean():.0%}")
    _out(f"  {time.process_time() - t0:.1f} s CPU in all")


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    if args_in[:1] == ["market"]:  # the market's own bench (bench/planner/market.py)
        from bench.planner.market import main as market_main

        return market_main(args_in[1:])
    ap = argparse.ArgumentParser(prog="python -m bench.planner", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["speed", "paths", "tour", "all"])
    ap.add_argument("--instances", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budgets", default="0.1,1,5", help="CPU seconds, comma separated")
    args = ap.parse_args(argv)
    budgets = tuple(float(b) for b in args.budgets.split(","))
    if args.what in ("speed", "all"):
        bench_speed()
    if args.what in ("paths", "all"):
        bench_paths(args.instances, args.seeds, budgets)
    if args.what in ("tour", "all"):
        bench_tour(50, (0, 10, 30))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
