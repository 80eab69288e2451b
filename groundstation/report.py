"""`groundstation report RUN_DIR`: pictures and a summary from a run record (SPEC 5.4).

Everything is recomputed from the record itself (the scenario copy, the tlogs, the plans the
team published, the run metadata in summary.json), so a record copied to another machine gives
the same answer. See docs/run-record.md.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rich.table import Table

from ecops.mission import Mission
from ecops.scenario import ScenarioError
from groundstation.record import (
    EVENTS_FILE,
    PLANS_FILE,
    SCENARIO_FILE,
    SUMMARY_FILE,
    RecordError,
    analyse,
    finite_number,
    read_json,
    read_jsonl,
    read_plans,
    write_pictures,
)

# run metadata the report computes with; each is a number or null when present
_RUN_NUMBERS = ("mission_time_s", "wall_s", "speedup", "time_limit_s")


def load_run(run_dir: Path) -> tuple[Mission, dict[str, Any]]:
    """The scenario and the run metadata (`summary.json` `run`, may be empty). Every file is
    checked before it is used: RecordError names the file and the key."""
    from shared.files import read_scenario

    if not run_dir.is_dir():
        raise RecordError(f"{run_dir}: no such run directory")
    scen = run_dir / SCENARIO_FILE
    if not os.path.lexists(scen):
        raise RecordError(f"{scen}: missing (not a run record of `ecops-sitl fly`?)")
    try:
        mission, _ = read_scenario(scen)
    except ScenarioError as exc:
        raise RecordError(str(exc)) from None
    run: dict[str, Any] = {}
    summ = run_dir / SUMMARY_FILE
    if os.path.lexists(summ):
        doc = read_json(summ)
        if not isinstance(doc, dict):
            raise RecordError(f"{summ}: expected a JSON object")
        run = _checked_run(summ, doc.get("run", {}))
    if not any((run_dir / f"{v.id}.tlog").exists() for v in mission.vehicles):
        raise RecordError(f"{run_dir}: no tlog of any vehicle ("
                          + ", ".join(f"{v.id}.tlog" for v in mission.vehicles) + ")")
    return mission, run


def _checked_run(path: Path, run: Any) -> dict[str, Any]:
    """summary.json's `run`, with the shape of every entry the report uses checked."""
    def bad(key: str, value: Any, want: str) -> RecordError:
        # keys come from the file: a newline in one must not split the one-line error
        key = "".join(c if c.isprintable() else repr(c)[1:-1] for c in key)
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        return RecordError(f"{path}: {key} = {shown}: expected {want}")

    if not isinstance(run, dict):
        raise bad("run", run, "an object")
    # `run` is copied into the judged summary, which `report --json` prints: JSON has no NaN
    # or infinity (Python's json reads them), so none may come through from the file.
    stack: list[tuple[str, Any]] = [("run", run)]
    while stack:
        key, node = stack.pop()
        if isinstance(node, float) and not math.isfinite(node):
            raise bad(key, node, "a finite number (JSON has no NaN or infinity)")
        if isinstance(node, dict):
            stack.extend((f"{key}.{k}", v) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((f"{key}[{i}]", v) for i, v in enumerate(node))
    for key in _RUN_NUMBERS:
        if run.get(key) is not None and not finite_number(run[key]):
            raise bad(f"run.{key}", run[key], "a number")
    vehicles = run.get("vehicles", {})
    if vehicles is None:
        vehicles = {}
    if not isinstance(vehicles, dict):
        raise bad("run.vehicles", vehicles, "an object of vehicle ids")
    for vid, v in vehicles.items():
        if not isinstance(v, dict):
            raise bad(f"run.vehicles.{vid}", v, "an object")
        a = v.get("activation_sim_s")
        if a is not None and not finite_number(a):
            raise bad(f"run.vehicles.{vid}.activation_sim_s", a, "a number of seconds")
    return run


def activation_offsets(run: Mapping[str, Any]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for vid, v in (run.get("vehicles") or {}).items():
        a = v.get("activation_sim_s") if isinstance(v, dict) else None
        out[str(vid)] = float(a) if finite_number(a) else None
    return out


def report(run_dir: Path, out_dir: Path | None = None, *, pictures: bool = True
           ) -> tuple[dict[str, Any], list[Path]]:
    mission, run = load_run(run_dir)
    end = run.get("mission_time_s")
    summary, flights = analyse(run_dir, mission, activation_offsets(run),
                               float(end) if finite_number(end) else None)
    if run:
        summary["run"] = run
    paths: list[Path] = []
    if pictures:
        out = out_dir or run_dir
        plans = read_plans(run_dir / PLANS_FILE)
        events = read_jsonl(run_dir / EVENTS_FILE)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise RecordError(f"--out {out}: exists and is not a directory") from None
        except OSError as exc:
            raise RecordError(f"--out {out}: cannot create: {exc.strerror or exc}") from None
        try:
            paths = write_pictures(run_dir, mission, flights, summary, plans, events, out)
        except OSError as exc:
            raise RecordError(f"{exc.filename or out}: cannot write the pictures: "
                              f"{exc.strerror or exc}") from None
    return summary, paths


def _fmt(x: Any, spec: str = ".0f") -> str:
    return format(float(x), spec) if isinstance(x, int | float) else "-"


def summary_rows(summaries: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for s in summaries:
        t = s["team"]
        rows.append([
            str(s["scenario"]), f"{t['targets_visited']}/{t['targets_total']}",
            str(t["incursions"]), "yes" if t["left_field"] else "no",
            "yes" if t["all_home"] else "no", _fmt(t["mission_time_s"]),
            _fmt(t["distance_flown_m"]), _fmt(t["min_separation_m"]),
            _fmt((s.get("run") or {}).get("wall_s"), ".0f"),
        ])
    return rows


SUMMARY_COLUMNS = ("scenario", "targets visited", "incursions", "left field", "all home",
                   "time [s]", "distance [m]", "min sep [m]", "wall [s]")


def summary_table(summaries: Sequence[Mapping[str, Any]], title: str = "runs") -> Table:
    table = Table(title=title, title_justify="left")
    for c in SUMMARY_COLUMNS:
        table.add_column(c, justify="left" if c == "scenario" else "right")
    for r in summary_rows(summaries):
        table.add_row(*r)
    return table


def detail_table(summary: Mapping[str, Any]) -> Table:
    table = Table(title=f"{summary['scenario']}: targets", title_justify="left")
    for c in ("target", "visited", "by", "t [s]", "pop-up"):
        table.add_column(c)
    for tid, t in summary["targets"].items():
        table.add_row(tid, "yes" if t["visited"] else "NO", t["by"] or "-", _fmt(t["t"]),
                      _fmt(t["appears_at_s"]) if t["popup"] else "")
    return table


def vehicle_table(summary: Mapping[str, Any]) -> Table:
    table = Table(title=f"{summary['scenario']}: vehicles", title_justify="left")
    for c in ("vehicle", "distance [m]", "closest no-fly [m]", "left field", "final to home [m]",
              "uploads (4-item)"):
        table.add_column(c)
    for vid, v in summary["vehicles"].items():
        near = [d for d in v["min_distance_to_no_fly_m"].values() if d is not None]
        table.add_row(vid, _fmt(v["distance_flown_m"]), _fmt(min(near)) if near else "-",
                      "yes" if v["left_field"] else "no", _fmt(v["final_distance_to_home_m"]),
                      f"{v['uploads']} ({v['uploads_four_item']})")
    return table
