"""Market benchmark: `python -m bench.planner market [--instances N]`.

Figures of the trading protocol on the fleet harness (simulated clock and network; default
MarketConfig: 1 s phase limit, 0.5 s round gap; 2-20 ms one-way delay, no loss):

* `quality`: random obstacle-free instances (`ecops.market.instances`, TourValuer) for 2, 4,
  8 and 16 vehicles: final team J over the exhaustive optimum (2 vehicles, 8 targets) or over
  a sequential single-item greedy auction (larger teams); initial-allocation and trading
  rounds, messages (deliveries: a broadcast to k peers counts k), bytes on the wire per round
  (of either kind), simulated seconds to convergence.
* `paper`: the paper's Fig. 11 / Fig. 12 scenarios with each vehicle's real evolutionary planner
  (`ecops.preview.plan_mission`): rounds, messages, bytes and time to converge.
* `faults`: a non-coordinator vehicle crashes or falls silent (trading rounds and seconds until
  its tasks have owners again), then the coordinator falls silent (seconds until exactly one
  new coordinator).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ecops.fleet import Fleet, NetConfig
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
    net = NetConfig()
    _out(f"faults: 8 vehicles, 30 targets (presence timeout {net.presence_timeout_s} s, crash "
         f"detection {net.crash_detect_s} s, phase limit {cfg.phase_limit_s} s)")
    rounds: list[int] = []
    crashed_s: list[float] = []
    silent_s: list[float] = []
    elect: list[float] = []
    for k in range(instances):
        inst = random_instance(np.random.default_rng(500 + k), 8, 30)
        fleet = _fleet(inst, k, cfg)
        fleet.run_until_quiet(900.0)
        alloc = fleet.allocation()
        victim = max(inst.roster[1:], key=lambda v: len(alloc[v]))
        lost = alloc[victim]
        t0 = fleet.now
        silent = k % 2 == 1  # odd instances: the vehicle falls silent instead of crashing
        rest = [v for v in inst.roster if v != victim]
        if silent:
            fleet.partition(t0, [[victim], rest])
        else:
            fleet.crash(t0, victim)
        seen = len(fleet.events)

        def reowned(f: Fleet, lost: frozenset[str] = lost, victim: str = victim) -> bool:
            owners = {t: [v for v in vs if v != victim] for t, vs in f.owners().items()}
            return all(len(owners.get(t, [])) == 1 for t in lost)

        fleet.run_until(t0 + 60.0, reowned)
        rounds.append(sum(1 for _, e in fleet.events[seen:] if e.kind == "round"))
        (silent_s if silent else crashed_s).append(fleet.now - t0)
        (c,) = [n for n in fleet.coordinators() if n.id != victim]  # (alone, it coordinates)
        t1 = fleet.now
        others = [v for v in rest if v != c.id]
        fleet.partition(t1, [[c.id], [victim], others] if silent else [[c.id], others])

        def replaced(f: Fleet, old: str = c.id, victim: str = victim) -> bool:
            return len([n for n in f.coordinators() if n.id not in (old, victim)]) == 1

        fleet.run_until(t1 + 60.0, replaced)
        elect.append(fleet.now - t1)

    def stat(xs: list[float]) -> str:
        return f"{np.mean(xs):.2f} s (worst {max(xs):.2f} s)" if xs else "-"

    _out(f"  lost vehicle's tasks re-owned after {np.mean(rounds):.1f} trading rounds "
         f"(worst {max(rounds)}) over {instances} instances")
    _out(f"    crashed: {stat(crashed_s)}; silent: {stat(silent_s)}")
    _out(f"  silent coordinator replaced by exactly one after {stat(elect)}; bound: presence "
         f"timeout + phase limit = {net.presence_timeout_s + cfg.phase_limit_s:.1f} s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.planner market", description=__doc__,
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
