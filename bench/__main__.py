"""`python -m bench [--quick] [--only SECTIONS] [--out DIR]`: the whole benchmark, one command.

Runs allocation + sequencing (ours vs MILP, PyVRP, OR-Tools, greedy auction, CBBA), paths
(ours vs OMPL RRT* / BIT* vs the visibility-graph bound), real time (planning cycle CPU,
daemon memory) and SITL speed; prints tables as it goes; writes `<out>/benchmarks.md`,
`<out>/benchmarks/*.png` and `<out>/benchmarks/results.json`. Full mode writes into `docs/`;
`--quick` (a smoke run of a few minutes: 2 instances per row, short budgets) writes into
`build/bench-quick/` unless `--out` says otherwise. Run it under `nice` on a shared machine.

The planner-only benchmark stays at `python -m ecops.bench speed|paths|tour|all`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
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
        seeds, b = (0, 1), (0.2,)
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
        Row("large", 8, 50, False, seeds, ("tour", "greedy", "cbba", "pyvrp", "ortools"),
            (1.0, 10.0)),
        Row("medium, windows", 4, 20, True, seeds, ("greedy", "cbba", "pyvrp", "ortools"),
            (1.0,)),
        Row("medium", 4, 20, False, seeds, big, (1.0, 10.0)),
    ]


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
        data = json.loads(saved.read_text())
        for extra in args.merge:
            other = json.loads(extra.read_text())
            for k in ("alloc", "paths", "cycles", "paper_cycle", "memory", "sitl"):
                if k in other and k not in data:
                    data[k] = other[k]
            data["elapsed_parts_s"] = [data.get("elapsed_s", 0.0), other.get("elapsed_s", 0.0)]
        _out(f"wrote {report.write(data, out_dir)}")
        return 0
    t0 = time.perf_counter()
    data: dict[str, Any] = {"machine": report.machine(), "quick": quick}
    img = out_dir / "benchmarks"
    img.mkdir(parents=True, exist_ok=True)

    def save() -> None:  # after every row and section, so a cut-short run keeps its results
        data["elapsed_s"] = time.perf_counter() - t0
        (img / "results.json").write_text(json.dumps(data, indent=1, default=float))

    if "alloc" in only:
        data["alloc"] = []
        for row in plan_rows(quick):
            _out(f"alloc: {row.name}: {row.vehicles} vehicles, {row.targets} targets"
                 f"{', windows' if row.windows else ''}, {len(row.seeds)} instances")
            data["alloc"].append(alloc.run_row(row, _out))
            _out(report.alloc_table(data["alloc"][-1]))
            save()
    if "paths" in only:
        n, budgets = (2, (0.1, 0.3)) if quick else (10, (0.1, 1.0, 5.0))
        _out(f"paths: {n} crossings, budgets {budgets} s CPU")
        if pathplan.have_ompl():
            data["paths"] = pathplan.run(n, budgets, log=_out)
        else:
            data["paths"] = pathplan.run(n, budgets, log=_out, with_ompl=False)
        _out(report.paths_table(data["paths"]))
        save()
    if "live" in only:
        _out("real time: planning cycle CPU per vehicle")
        teams, tasks = ((2,), (3, 6)) if quick else ((2, 4, 8, 16), (3, 10, 25, 50))
        data["cycles"] = live.planning_cycles(teams, tasks, 2 if quick else 10, 1)
        data["paper_cycle"] = live.paper_cycle(3 if quick else 10)
        data["memory"] = live.companion_memory(8.0 if quick else 15.0)
        _out(report.live_table(data))
        save()
    if "sitl" in only:
        _out("sitl: real-time factor")
        data["sitl"] = live.sitl_speed_all(quick)
        _out(report.sitl_table(data["sitl"]))
    save()
    md = report.write(data, out_dir)
    _out(f"wrote {md} ({data['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    _pin_hash_seed()
    raise SystemExit(main())
