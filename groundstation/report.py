"""`groundstation report RUN_DIR`: pictures and a summary from a run record (SPEC 5.4).

Everything is recomputed from the record itself (the scenario copy, the tlogs, the plans the
team published, the run metadata in summary.json), so a record copied to another machine gives
the same answer. See docs/run-record.md.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rich.table import Table

from ecops.mission import Mission
from ecops.scenario import ScenarioError, parse_scenario
from groundstation.record import (
    EVENTS_FILE,
    PLANS_FILE,
    SCENARIO_FILE,
    SUMMARY_FILE,
    RecordError,
    analyse,
    read_jsonl,
    write_pictures,
)


def load_run(run_dir: Path) -> tuple[Mission, dict[str, Any]]:
    """The scenario and the run metadata (`summary.json` `run`, may be empty)."""
    if not run_dir.is_dir():
        raise RecordError(f"{run_dir}: no such run directory")
    scen = run_dir / SCENARIO_FILE
    if not scen.is_file():
        raise RecordError(f"{scen}: missing (not a run record of `ecops-sitl fly`?)")
    try:
        mission = parse_scenario(scen.read_bytes(), str(scen))
    except ScenarioError as exc:
        raise RecordError(str(exc)) from None
    run: dict[str, Any] = {}
    summ = run_dir / SUMMARY_FILE
    if summ.is_file():
        try:
            doc = json.loads(summ.read_text(encoding="utf-8"))
        except ValueError as exc:
            raise RecordError(f"{summ}: not JSON: {exc}") from None
        if isinstance(doc, dict) and isinstance(doc.get("run"), dict):
            run = doc["run"]
    if not any((run_dir / f"{v.id}.tlog").is_file() for v in mission.vehicles):
        raise RecordError(f"{run_dir}: no tlog of any vehicle ("
                          + ", ".join(f"{v.id}.tlog" for v in mission.vehicles) + ")")
    return mission, run


def activation_offsets(run: Mapping[str, Any]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for vid, v in (run.get("vehicles") or {}).items():
        a = v.get("activation_sim_s") if isinstance(v, dict) else None
        out[str(vid)] = float(a) if isinstance(a, int | float) else None
    return out


def report(run_dir: Path, out_dir: Path | None = None, *, pictures: bool = True
           ) -> tuple[dict[str, Any], list[Path]]:
    mission, run = load_run(run_dir)
    end = run.get("mission_time_s")
    summary, flights = analyse(run_dir, mission, activation_offsets(run),
                               float(end) if isinstance(end, int | float) else None)
    if run:
        summary["run"] = run
    paths: list[Path] = []
    if pictures:
        out = out_dir or run_dir
        out.mkdir(parents=True, exist_ok=True)
        paths = write_pictures(run_dir, mission, flights, summary,
                               read_jsonl(run_dir / PLANS_FILE), read_jsonl(run_dir / EVENTS_FILE),
                               out)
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
