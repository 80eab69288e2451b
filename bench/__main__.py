"""`python -m bench [--quick] [--only SECTIONS] [--out DIR]`: the whole benchmark, one command.

Runs allocation + sequencing (ours vs MILP, PyVRP, OR-Tools, greedy auction, CBBA), paths
(ours vs OMPL RRT* / BIT* vs the visibility-graph bound), real time (planning cycle CPU,
daemon memory) and SITL speed; prints tables as it goes; writes `<out>/benchmarks.md`,
`<out>/benchmarks/*.png` and `<out>/benchmarks/results.json`. Full mode writes into `docs/`;
`--quick` (a smoke run of a few minutes: 2 instances per row, short budgets) writes into
`build/bench-quick/` unless `--out` says otherwise. Run it under `nice` on a shared machine.

The planner-only benchmark stays at `python -m bench.planner speed|paths|tour|all`.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from bench import alloc, live, pathplan, report
from bench.alloc import Row

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = ("alloc", "paths", "live", "sitl")


def _out(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def plan_rows(quick: bool) -> list[Row]:
    if quick:
        seeds: tuple[int, ...] = (0, 1)
        b = (0.2,)
        return [
            Row("small, exact", 3, 8, False, seeds,
                ("dp", "milp", "ours", "tour", "greedy", "cbba", "pyvrp", "ortools"), b),
            Row("small, windows, exact", 3, 8, True, seeds,
                ("dp", "ours", "greedy", "cbba", "pyvrp", "ortools"), b),
        ]
    seeds = tuple(range(10))
    big = ("ours", "tour", "greedy", "cbba", "pyvrp", "ortools")
    return [
        Row("small, exact", 3, 10, False, seeds,
            ("dp", "milp", "ours", "tour", "greedy", "cbba", "pyvrp", "ortools"), (1.0,)),
        Row("small, windows, exact", 2, 8, True, seeds,
            ("dp", "ours", "tour", "greedy", "cbba", "pyvrp", "ortools"), (1.0,)),
        Row("medium", 4, 20, False, seeds, big, MEDIUM_BUDGETS_S),
        Row("medium, windows", 4, 20, True, seeds, big, (1.0,)),
        Row("large", 8, 50, False, seeds, LARGE_SOLVERS, (1.0, 10.0)),
    ]


MEDIUM_BUDGETS_S = (1.0, 10.0)
"""Both budgets where ours is compared at scale (the bar is equal budget; ours takes more)."""
LARGE_SOLVERS = ("tour", "greedy", "cbba", "pyvrp", "ortools")
"""market + planner does not fit the large row: see ALLOC_DISCUSSION in bench/report.py."""

def _estimate(row: Row) -> float:
    """Rough CPU seconds of one instance of `row`: the pool starts the longest first, so its
    workers stay busy until close to the end."""
    size = row.vehicles * row.targets
    est = sum(row.budgets_s) * 2 + 0.05 * size
    if "ours" in row.solvers:
        est += 0.3 * size * (2.0 if row.windows else 1.0)
    return est


# ------------------------------------------------------------------------- the job pool
def _job(kind: str, args: tuple[Any, ...]) -> tuple[str, tuple[Any, ...], Any, str]:
    """One unit of work, run in a pool worker: (kind, args, result, log line)."""
    if kind == "alloc":
        row, seed = args
        out = alloc.run_instance(row, seed)
        return kind, args, out, alloc.instance_line(out)
    if kind == "paths":
        inst, budgets, with_ompl = args
        prow = pathplan.run_instance(inst, budgets, with_ompl)
        return kind, args, prow, pathplan.instance_line(prow)
    if kind == "cycle":
        nv, nt, seed = args
        got = live.cycle_sample(nv, nt, seed, 1)
        return kind, args, got, f"  cycle {nv} vehicles {nt} targets seed {seed}: " \
            f"{got[0]:.1f} + {got[1]:.1f} ms"
    raise ValueError(kind)


def _run_pool(jobs: list[tuple[float, str, tuple[Any, ...]]], workers: int
              ) -> list[tuple[str, tuple[Any, ...], Any]]:
    """Longest (estimated) job first over `workers` forked processes; results in job order."""
    order = sorted(range(len(jobs)), key=lambda i: -jobs[i][0])
    results: list[Any] = [None] * len(jobs)
    if workers <= 1:
        for i in order:
            kind, args, out, line = _job(jobs[i][1], jobs[i][2])
            _out(line)
            results[i] = (kind, args, out)
        return results
    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futs = {pool.submit(_job, jobs[i][1], jobs[i][2]): i for i in order}
        for fut in as_completed(futs):
            kind, args, out, line = fut.result()
            _out(line)
            results[futs[fut]] = (kind, args, out)
    return results


def _pin_hash_seed() -> None:
    """Re-run under PYTHONHASHSEED=0: the vehicle agent hands the planner a frozenset of task
    ids, whose iteration order (hence the planner's gene order and RNG use) follows the
    string hash; pinning it makes market + planner rows repeat exactly."""
    if os.environ.get("PYTHONHASHSEED") != "0":
        env = {**os.environ, "PYTHONHASHSEED": "0"}
        os.execve(sys.executable, [sys.executable, "-m", "bench", *sys.argv[1:]], env)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run (a few minutes)")
    ap.add_argument("--only", default=",".join(SECTIONS),
                    help=f"comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--out", type=Path, default=None, help="directory for benchmarks.md")
    ap.add_argument("--jobs", type=int, default=2,
                    help="worker processes for the CPU-timed work (default 2)")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite benchmarks.md and the plots from <out>/benchmarks/results.json")
    ap.add_argument("--merge", type=Path, action="append", default=[],
                    help="with --report-only: take the sections of this results.json too")
    args = ap.parse_args(argv)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    bad = [s for s in only if s not in SECTIONS]
    if bad:
        sys.stderr.write(f"python -m bench: --only: unknown section {bad[0]!r}\n")
        return 2
    out_dir: Path = args.out or (ROOT / ("build/bench-quick" if args.quick else "docs"))
    quick = bool(args.quick)
    if args.report_only:
        saved = out_dir / "benchmarks" / "results.json"
        if not saved.exists():
            sys.stderr.write(f"python -m bench: --report-only: {saved} does not exist\n")
            return 2
        kept: dict[str, Any] = json.loads(saved.read_text())
        for extra in args.merge:
            other = json.loads(extra.read_text())
            for k in ("alloc", "paths", "cycles", "paper_cycle", "memory", "sitl"):
                if k in other and k not in kept:
                    kept[k] = other[k]
            kept["elapsed_parts_s"] = [kept.get("elapsed_s", 0.0), other.get("elapsed_s", 0.0)]
        _out(f"wrote {report.write(kept, out_dir)}")
        return 0
    t0 = time.perf_counter()
    data: dict[str, Any] = {"machine": report.machine(), "quick": quick, "jobs": args.jobs}
    img = out_dir / "benchmarks"
    img.mkdir(parents=True, exist_ok=True)

    def save() -> None:  # after every section, so a cut-short run keeps its results
        data["elapsed_s"] = time.perf_counter() - t0
        (img / "results.json").write_text(json.dumps(data, indent=1, default=float))

    # The paper's planning cycle, before our pool loads the machine (and again after it)
    paper_runs: list[dict[str, Any]] = []
    if "live" in only:
        paper_runs.append({"when": "before the pool", "load": os.getloadavg()[0],
                           **live.paper_cycle(3 if quick else 10)})
    # The daemon's memory is a real process waiting for activation: measured on a thread
    # while the pool works (it reads RSS, not speed).
    memory: dict[str, Any] = {}
    mem_thread = None
    if "live" in only:
        mem_thread = threading.Thread(
            target=lambda: memory.update(
                live.companion_memory(8.0 if quick else 15.0, 5.0 if quick else 60.0)),
            name="companion-memory")
        mem_thread.start()
    # Everything measured in CPU time runs in one pool of worker processes, a job per
    # instance (all solvers of an allocation instance in one job).
    rows = plan_rows(quick) if "alloc" in only else []
    jobs: list[tuple[float, str, tuple[Any, ...]]] = []
    for row in rows:
        jobs += [(_estimate(row), "alloc", (row, seed)) for seed in row.seeds]
    n_paths, budgets = (2, (0.1, 0.3)) if quick else (10, (0.1, 1.0, 5.0))
    with_ompl = pathplan.have_ompl()
    if "paths" in only:
        jobs += [(sum(budgets) * (3 if with_ompl else 1), "paths", (i, budgets, with_ompl))
                 for i in range(n_paths)]
    teams, tasks = ((2,), (3, 6)) if quick else ((2, 4, 8, 16), (3, 10, 25, 50))
    n_cycle_seeds = 2 if quick else 10
    if "live" in only:
        jobs += [(0.2 * nt * nt / nv / 50, "cycle", (nv, nt, seed))
                 for nv in teams for nt in tasks for seed in range(n_cycle_seeds)]
    _out(f"{len(jobs)} jobs on {args.jobs} worker(s)")
    done = _run_pool(jobs, args.jobs)
    data["pool_s"] = time.perf_counter() - t0
    if rows:
        data["alloc"] = []
        for row in rows:
            got = [out for kind, a, out in done if kind == "alloc" and a[0].name == row.name]
            data["alloc"].append(alloc.row_result(row, got))
            _out(f"alloc: {row.name}: {row.vehicles} vehicles, {row.targets} targets"
                 f"{', windows' if row.windows else ''}, {len(row.seeds)} instances")
            _out(report.alloc_table(data["alloc"][-1]))
    if "paths" in only:
        data["paths"] = pathplan.result([out for kind, _, out in done if kind == "paths"],
                                        budgets, with_ompl)
        _out(report.paths_table(data["paths"]))
    save()
    if "live" in only:
        samples: dict[tuple[int, int], list[tuple[float, float]]] = {}
        for kind, a, out in done:
            if kind == "cycle":
                samples.setdefault((a[0], a[1]), []).append(out)
        data["cycles"] = live.cycle_rows(samples)
        if mem_thread is not None:
            mem_thread.join()
        data["memory"] = memory
        # the paper's case after the pool has drained: the other core is not ours to idle,
        # but at least our own workers do not share it
        paper_runs.append({"when": "after the pool", "load": os.getloadavg()[0],
                           **live.paper_cycle(3 if quick else 10)})
        # CPU time only grows with interference (a busy hyperthread sibling, caches): the
        # quieter of the two measurements is the headline, both are in the table
        data["paper_cycle_runs"] = paper_runs
        best = min(paper_runs, key=lambda r: r["plan_median_ms"])
        data["paper_cycle"] = best
        data["paper_cycle_load"] = best["load"]
        # the plan preview of issue 14 (8 UAVs x 48 targets): alone, a wall-clock budget
        data["preview"] = [live.plan_preview(8, 24 if quick else 48, 5.0 if quick else 20.0)]
        _out(report.live_table(data))
        save()
    if "sitl" in only:
        # alone, after everything else of ours: real-time factors are wall-clock figures
        _out("sitl: real-time factor")
        data["sitl_load"] = os.getloadavg()[0]
        data["sitl"] = live.sitl_speed_all(quick)
        _out(report.sitl_table(data["sitl"]))
    save()
    md = report.write(data, out_dir)
    _out(f"wrote {md} ({data['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    _pin_hash_seed()
    raise SystemExit(main())
