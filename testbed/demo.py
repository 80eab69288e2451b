"""`make demo`: fly the paper's three scenarios in SITL and write run records and pictures.

Each scenario is one `ecops-sitl fly` process (its own SITLs, daemons and zenoh team), one after
the other so they do not share the machine's cores; its progress line shows while it flies. At
the end one table: targets visited, no-fly incursions, mission time, distance flown, and where
the pictures are. Options: `python -m testbed.demo [--speedup S] [--out DIR] [SCENARIO ...]`
(`make demo SPEEDUP=8` passes the speed-up through).

Exit status: 0 when every run record was written (the table says whether each mission met its
checks), 1 when one could not be written.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ("paper-fig11", "paper-fig12", "paper-fig13")
WHAT = {
    "paper-fig11": "two UAVs, three targets, three obstacle areas",
    "paper-fig12": "the same, target 3 pops up on the way",
    "paper-fig13": "one UAV, a command-link dropout, rejoin",
}


def verdict(summary: dict[str, object]) -> str:
    team = summary["team"]
    assert isinstance(team, dict)
    problems = []
    if team["targets_visited"] != team["targets_total"]:
        problems.append("targets missed")
    if team["incursions"]:
        problems.append("no-fly entered")
    if team["left_field"]:
        problems.append("left the field")
    if not team["all_home"]:
        problems.append("not home")
    if "separation_lost" in team:  # the run record's verdict, by the scenario's standard
        if team["separation_lost"]:
            problems.append("separation lost")
    else:  # a record written before the judge had one
        sep = team.get("min_separation_m")
        if isinstance(sep, int | float) and sep < 30.0:
            problems.append("separation < 30 m")
    return "ok" if not problems else ", ".join(problems)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="make demo", description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", type=Path,
                        help="scenario files (default: the paper's three)")
    parser.add_argument("--speedup", type=float,
                        default=float(os.environ.get("SPEEDUP") or 5.0))
    parser.add_argument("--out", type=Path, default=Path("runs"),
                        help="run records go to OUT/<scenario name>/ (default runs/)")
    ns = parser.parse_args(argv)
    scenarios = ns.scenarios or [ROOT / "scenarios" / f"{name}.toml" for name in PAPER]
    out = sys.stdout
    out.write(f"make demo: {len(scenarios)} scenarios in SITL at speed-up {ns.speedup:g}, "
              "each with one ecops-sitl and one ecops-companion process per UAV\n")
    results: list[tuple[Path, Path, int, float]] = []
    t_all = time.monotonic()
    for scen in scenarios:
        run_dir = ns.out / scen.stem
        out.write(f"\n=== {scen.stem}: {WHAT.get(scen.stem, str(scen))} -> {run_dir}\n")
        out.flush()
        t0 = time.monotonic()
        rc = subprocess.call([sys.executable, "-m", "testbed.cli", "fly", str(scen), "--speedup",
                              f"{ns.speedup:g}", "--out", str(run_dir), "--overwrite"])
        results.append((scen, run_dir, rc, time.monotonic() - t0))
    return summarise(results, time.monotonic() - t_all)


def summarise(results: list[tuple[Path, Path, int, float]], wall_s: float) -> int:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"make demo: {len(results)} runs in {wall_s:.0f} s wall",
                  title_justify="left")
    for col in ("scenario", "targets visited", "incursions", "time [s]", "distance [m]",
                "min sep [m]", "wall [s]", "checks", "pictures"):
        table.add_column(col, justify="left" if col in ("scenario", "checks", "pictures")
                         else "right")
    failed = 0
    for scen, run_dir, rc, wall in results:
        path = run_dir / "summary.json"
        try:
            s = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            failed += 1
            table.add_row(scen.stem, "-", "-", "-", "-", "-", f"{wall:.0f}",
                          f"no run record (exit {rc})", "-")
            continue
        t = s["team"]
        sep = t.get("min_separation_m")
        names = [Path(p).name for p in s.get("pictures", [])]
        pics = f"{run_dir}/{{{','.join(names)}}}" if names else "-"
        checks = verdict(s)
        failed += checks != "ok"
        table.add_row(scen.stem, f"{t['targets_visited']}/{t['targets_total']}",
                      str(t["incursions"]), f"{t['mission_time_s']:.0f}",
                      f"{t['distance_flown_m']:.0f}",
                      "-" if sep is None else f"{sep:.0f}", f"{wall:.0f}", checks, pics)
    Console(width=None if sys.stdout.isatty() else 200).print(table)
    # Non-zero when a paper scenario missed a bar: the demo is the product's own acceptance run.
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
