"""The daemon's event journal (companion/journal.py) and the fault judge reading it."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from companion.journal import Journal, read_journal
from groundstation.faults import log_events


def test_records_are_whole_lines_with_exact_values(tmp_path: Path) -> None:
    j = Journal(tmp_path / "events.jsonl")
    j.write({"kind": "allocation", "t": 12.345678, "tasks": "t1,t2"})
    j.write({"kind": "market_operator", "t": None, "detail": "mission paper-fig11: 3 targets",
             "bad": math.nan, "far": [math.inf, 1.0]})
    recs = read_journal(tmp_path / "events.jsonl")
    assert recs[0]["t"] == 12.345678  # not rounded to 0.1 s as the log line is
    assert recs[1]["detail"] == "mission paper-fig11: 3 targets"  # spaces kept
    assert recs[1]["bad"] is None and recs[1]["far"] == [None, 1.0]  # JSON has no NaN


def test_the_journal_is_bounded_by_one_rotation(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    j = Journal(path, max_bytes=1000)
    for i in range(200):
        j.write({"kind": "upload", "i": i})
    assert path.stat().st_size <= 1000
    assert path.with_name("events.jsonl.1").stat().st_size <= 1000
    assert not path.with_name("events.jsonl.2").exists()
    seen = [r["i"] for r in read_journal(path)]
    assert seen == sorted(seen) and seen[-1] == 199  # the newest kept, in order


def test_a_journal_that_cannot_be_written_is_said_once_and_flight_goes_on(
        tmp_path: Path, caplog: object) -> None:
    target = tmp_path / "elsewhere.jsonl"
    os.symlink(target, tmp_path / "events.jsonl")  # the state directory's rule: no links
    j = Journal(tmp_path / "events.jsonl")
    for _ in range(3):
        j.write({"kind": "upload"})  # no exception
    assert not target.exists()
    warnings = [r for r in caplog.records if "journal" in r.getMessage()]  # type: ignore[attr-defined]
    assert len(warnings) == 1


def test_a_torn_last_line_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_text('{"kind": "up", "t": null}\n{"kind": "upl')
    assert [r["kind"] for r in read_journal(path)] == ["up"]


def _journal_line(life: int, kind: str, t: float | None, **fields: object) -> str:
    return json.dumps({"t": t, "kind": kind, "vehicle": "uav2", "daemon_incarnation": life,
                       **fields})


def test_the_fault_judge_reads_each_life_on_the_orchestrators_clock(tmp_path: Path) -> None:
    """Two lives of uav2 (a restart): each is moved by the offset its own zenoh events show,
    values are what the daemon said (a bool, a subject, text with spaces)."""
    state = tmp_path / "state" / "uav2"
    state.mkdir(parents=True)
    (state / "events.jsonl").write_text("\n".join([
        _journal_line(1, "up", None),
        _journal_line(1, "coordinator", 10.123, coordinator="uav2", me=True),
        _journal_line(1, "market_vehicle_lost", 20.5, subject="uav1", tasks=["t1"]),
        _journal_line(2, "up", None),
        _journal_line(2, "resumed", 60.25, detail="after 4.0 s stopped"),
    ]) + "\n")
    zenoh = [  # what the orchestrator stamped on receipt: life 1 is 0.5 s late, life 2 is 40 s
        {"source": "companion", "vehicle": "uav2", "kind": "coordinator", "t": 10.12,
         "t_fly": 10.62},
        {"source": "companion", "vehicle": "uav2", "kind": "resumed", "t": 60.25,
         "t_fly": 100.25},
    ]
    got = log_events(tmp_path, "uav2", zenoh)
    assert [e["kind"] for e in got] == ["coordinator", "market_vehicle_lost", "resumed"]
    coord, lost, resumed = got
    assert coord["me"] is True and coord["t_fly"] == 10.62
    assert lost["subject"] == "uav1" and lost["vehicle"] == "uav2" and lost["t_fly"] == 21.0
    assert resumed["detail"] == "after 4.0 s stopped" and resumed["t_fly"] == 100.25


def test_an_older_record_without_journals_is_read_from_the_logs(tmp_path: Path) -> None:
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "uav2-companion.log").write_text(
        "2026-12-17 20:06:31,802 INFO companion: ecops-companion uav2 (team t) up; speed-up 1; "
        "incarnation 5\n"
        "2026-12-17 20:06:34,188 INFO companion: coordinator coordinator=uav1 epoch=2 me=False "
        "(t=4.0)\n")
    (got,) = [e for e in log_events(tmp_path, "uav2", []) if e["kind"] == "coordinator"]
    assert got["kind"] == "coordinator" and got["me"] is False and got["t_fly"] == 4.0
