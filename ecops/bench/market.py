"""Market benchmark: `python -m ecops.bench market [--instances N]`.

Figures of the trading protocol on the fleet harness (simulated clock and network; default
MarketConfig: 1 s phase limit, 0.5 s round gap; 2-20 ms one-way delay, no loss):

* `quality`: random obstacle-free instances (`ecops.market.instances`, TourValuer) for 2, 4,
  8 and 16 vehicles: final team J over the exhaustive optimum (2 vehicles, 8 targets) or over
  a sequential single-item greedy auction (larger teams); initial-allocation and trading
  rounds, messages, bytes on the wire per round (of either kind), simulated seconds to
  convergence.
* `paper`: the paper's Fig. 11 / Fig. 12 scenarios with each vehicle's real evolutionary planner
  (`ecops.preview.plan_mission`): rounds, messages, bytes and time to converge.
* `faults`: a non-coordinator vehicle crashes (trading rounds until its tasks have owners) and
  the coordinator goes silent (seconds until exactly one new coordinator).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ecops.fleet import Fleet
from ecops.market.config import MarketConfig
from ecops.market.instances import (
    Instance,
    exhaustive_optimum,
    random_instance,
    sequential_greedy,
)
from ecops.preview import plan_mission
from ecops.scenario import parse_scenario

SIZES = ((2, 8), (4, 20), (8, 30), (16, 48))


def _out(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _fleet(inst: Instance, seed: int, cfg: MarketConfig) -> Fleet:
    fleet = Fleet(inst.roster, inst.valuer, np.random.default_rng(seed), cfg)
    fleet.load(0.0, "bench", inst.tasks)
    return fleet


def bench_quality(instances: int) -> None:
    cfg = MarketConfig()
    _out("quality: random obstacle-free instances, TourValuer, mean over instances")
    _out(f"  {'vehicles':>8} {'targets':>7} {'J/ref':>7} {'worst':>7} {'ref':>10} {'alloc':>5} "
         f"{'trade':>5} {'msgs':>6} {'B/round':>8} {'sim s':>6} {'wall s':>6}")
    for nv, nt in SIZES:
        ratios, rounds, trades, msgs, bpr, sim, wall = [], [], [], [], [], [], []
        for k in range(instances):
            inst = random_instance(np.random.default_rng(10_000 * nv + k), nv, nt)
            t0 = time.process_time()
            fleet = _fleet(inst, k, cfg)
            ok = fleet.run_until_quiet(900.0)
            wall.append(time.process_time() - t0)
            c = fleet.coordinator()
            assert c is not None
            if nv == 2:
                ref, _ = exhaustive_optimum(inst)
            else:
                ref, _ = sequential_greedy(inst)
            ratios.append(fleet.team_value() / ref)
            r = c.coordinator.round
            rounds.append(r - c.coordinator.trading_rounds)
            trades.append(c.coordinator.trading_rounds)
            msgs.append(fleet.stats.messages)
            bpr.append(fleet.stats.bytes / max(r, 1))
            sim.append(fleet.now if ok else float("nan"))
        name = "optimum" if nv == 2 else "greedy"
        _out(f"  {nv:>8} {nt:>7} {np.mean(ratios):>7.4f} {min(ratios):>7.4f} {name:>10} "
             f"{np.mean(rounds):>5.1f} {np.mean(trades):>5.1f} {np.mean(msgs):>6.0f} "
             f"{np.mean(bpr):>8.0f} "
             f"{np.mean(sim):>6.1f} {np.mean(wall):>6.2f}")


def bench_paper() -> None:
    root = Path(__file__).resolve().parents[2] / "scenarios"
    _out("paper: real planners (plan_mission, seed 0), market until converged + polish")
    _out(f"  {'scenario':<12} {'J':>7} {'rounds':>6} {'msgs':>5} {'bytes':>6} {'sim s':>6} "
         f"{'wall s':>6}  assignments")
    for name in ("paper-fig11", "paper-fig12"):
        path = root / f"{name}.toml"
        if not path.exists():
            continue
        mission = parse_scenario(path.read_bytes(), str(path))
        t0 = time.process_time()
        p = plan_mission(mission, 0)
        wall = time.process_time() - t0
        m = p.market
        alloc = " ".join(f"{v}:{','.join(ts) or '-'}" for v, ts in p.assignments.items())
        _out(f"  {name:<12} {p.j:>7.1f} {m['rounds']:>6} {m['messages']:>5} {m['bytes']:>6} "
             f"{m['sim_time_s']:>6.1f} {wall:>6.1f}  {alloc}")


def bench_faults(instances: int) -> None:
    cfg = MarketConfig()
    _out("faults: 8 vehicles, 30 targets (timeouts: presence 3 s, phase 1 s)")
    reown, elect = [], []
    for k in range(instances):
        inst = random_instance(np.random.default_rng(500 + k), 8, 30)
        fleet = _fleet(inst, k, cfg)
        fleet.run_until_quiet(900.0)
        alloc = fleet.allocation()
        victim = max(inst.roster[1:], key=lambda v: len(alloc[v]))
        lost = alloc[victim]
        t0 = fleet.now
        fleet.crash(t0, victim)
        seen = len(fleet.events)

        def reowned(f: Fleet, lost: frozenset[str] = lost) -> bool:
            owners = f.owners()
            return all(len(owners.get(t, [])) == 1 for t in lost)

        fleet.run_until(t0 + 60.0, reowned)
        reown.append(sum(1 for _, e in fleet.events[seen:] if e.kind == "round"))
        c = fleet.coordinator()
        assert c is not None
        t1 = fleet.now
        fleet.partition(t1, [[c.id], [v for v in inst.roster if v not in (c.id, victim)]])

        def replaced(f: Fleet, old: str = c.id) -> bool:
            return len([n for n in f.coordinators() if n.id != old]) == 1

        fleet.run_until(t1 + 60.0, replaced)
        elect.append(fleet.now - t1)
    _out(f"  crashed vehicle's tasks re-owned after {np.mean(reown):.1f} trading rounds "
         f"(worst {max(reown)}), over {instances} instances")
    _out(f"  silent coordinator replaced after {np.mean(elect):.2f} s (worst {max(elect):.2f} s; "
         f"bound: presence timeout + phase limit = "
         f"{cfg.presence_timeout_s + cfg.phase_limit_s:.1f} s)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ecops.bench market", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", default="all", choices=["quality", "paper", "faults", "all"])
    ap.add_argument("--instances", type=int, default=5)
    args = ap.parse_args(argv)
    if args.what in ("quality", "all"):
        bench_quality(args.instances)
    if args.what in ("paper", "all"):
        bench_paper()
    if args.what in ("faults", "all"):
        bench_faults(args.instances)
    return 0
