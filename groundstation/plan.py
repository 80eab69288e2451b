"""`groundstation plan SCENARIO [--seed N] [--json] [--out PLAN.json] [--png FILE] [--budget-s S]`.

The plan preview of SPEC 5.3: the market protocol and every vehicle's planner run in memory
(`ecops.preview.plan_mission`, on the fleet harness: no vehicle, no SITL, no network) to
convergence; prints the allocation and routes (`--json`: the SPEC 5.3 object), optionally
writes the JSON to a file and a picture like the paper's Fig. 11(a).

Exit codes: 0 done; 2 bad command line or input (the scenario, an output path), with one line
on stderr naming the file, key and value.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from shared.argparsing import EXIT_USAGE, OneLineParser, write_error

EXIT_OK = 0


def _seed(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 0 <= n < 2**63:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2^63), got {text!r}")
    return n


def _budget(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"budget must be a positive number, got {text!r}")
    return x


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="groundstation plan",
        description="Preview the team's allocation and planned routes in memory (SPEC 5.3).",
    )
    p.add_argument("scenario", help="scenario TOML file (SPEC 5.2)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0): same seed, "
                   "same plan")
    p.add_argument("--json", action="store_true", help="print the SPEC 5.3 JSON object")
    p.add_argument("--out", metavar="PLAN.json", help="also write the JSON object to this file")
    p.add_argument("--png", metavar="FILE", help="draw field, obstacles, targets and routes")
    p.add_argument("--budget-s", type=_budget, default=None, metavar="S",
                   help="bound the planning time (wall-clock seconds): then the market stops "
                   "unconverged and targets not yet allocated are listed; repeatable only "
                   "when the budget is not reached")
    return p


def _fail(message: str) -> int:
    write_error("groundstation plan", message)
    return EXIT_USAGE


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def process_age_s() -> float:
    """Wall seconds since this process started (Linux: /proc/self/stat); 0.0 if unknown."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        start_s = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: since boot
        return max(0.0, time.clock_gettime(time.CLOCK_BOOTTIME) - start_s)
    except (OSError, ValueError, IndexError, AttributeError):
        return 0.0


def main(argv: Sequence[str] | None = None, *, started_s: float | None = None) -> int:
    """`groundstation plan`. The budget counts from `started_s` (`time.monotonic()`), else
    from the process's start when run as a command (`argv` None: the interpreter's start-up
    and imports count), else from this call (a call inside a longer-lived process)."""
    if started_s is None:
        started_s = time.monotonic() - (process_age_s() if argv is None else 0.0)
    started = started_s  # the budget counts reading the scenario too
    ns = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    from ecops.preview import plan_mission
    from ecops.scenario import ScenarioError
    from shared.files import read_scenario

    try:
        mission, _ = read_scenario(ns.scenario)
    except ScenarioError as exc:
        return _fail(str(exc))
    for opt, target in (("--out", ns.out), ("--png", ns.png)):
        if target is not None and not Path(target).resolve().parent.is_dir():
            return _fail(f"{opt} {target}: no such directory")
    from ecops.scenario import layer_notes, scenario_warnings

    for line in (*layer_notes(mission), *scenario_warnings(mission)):
        sys.stderr.write(f"groundstation plan: note: {line}\n")
    budget_s = None if ns.budget_s is None else ns.budget_s - (time.monotonic() - started)
    preview = plan_mission(mission, ns.seed, budget_s=budget_s, clock=time.monotonic)
    obj = preview.to_json()
    # Where each vehicle holds, flies and returns (heights above home; `[safety]` layers).
    obj["layers_m"] = {v.id: mission.layer_height_m(v.id) for v in mission.vehicles}
    text = json.dumps(obj, separators=(",", ":"))
    if ns.out is not None:
        try:
            _write_atomic(Path(ns.out), text + "\n")
        except OSError as exc:
            return _fail(f"--out {ns.out}: {exc.strerror or exc}")
    if ns.png is not None:
        from groundstation.plot import plot_mission

        try:
            plot_mission(
                mission,
                ns.png,
                routes=preview.routes,
                title=f"{mission.name}: plan preview, J = {preview.j:.1f} (seed {ns.seed})",
            )
        except (OSError, ValueError) as exc:
            return _fail(f"--png {ns.png}: {exc}")
    if ns.json:
        sys.stdout.write(text + "\n")
    else:
        sys.stdout.write(_summary(obj))
    return EXIT_OK


def _summary(obj: dict[str, object]) -> str:
    assignments = obj["assignments"]
    objective = obj["objective"]
    market = obj["market"]
    assert isinstance(assignments, dict) and isinstance(objective, dict)
    assert isinstance(market, dict)
    per = objective["per_vehicle"]
    lines = [f"{obj['scenario']}: J = {objective['J']:.1f}"]
    for v, tasks in assignments.items():
        order = " -> ".join(["start", *tasks, "home"])
        lines.append(f"  {v}: {order}  (J_v = {per[v]:.1f})")
    unassigned = obj.get("unassigned") or []
    assert isinstance(unassigned, list)
    if unassigned:
        lines.append(f"  not allocated when the budget ran out: {', '.join(unassigned)}")
    lines.append(
        f"market: {'converged' if market['converged'] else 'NOT converged'} after "
        f"{market['rounds']} rounds, {market['messages']} messages, {market['bytes']} bytes; "
        f"planning {obj['planning_time_s']:.1f} s"
    )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
