"""The run-record judge and `groundstation report`, on tlogs written in the real tlog format.

The tlogs are made here with pymavlink's encoder (8-byte big-endian microseconds + packet, as
the SITL writes them), from flight paths whose answers are known by construction: which target
is passed and when, which no-fly polygon is crossed, how close two UAVs come.
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from ecops.mission import Mission
from ecops.scenario import parse_scenario
from groundstation.record import (
    HOME_RADIUS_M,
    RecordError,
    analyse,
    four_item_ok,
    read_tlog,
    snapshot_times,
)
from groundstation.report import report, summary_rows

ROOT = Path(__file__).resolve().parents[2]
FIG11 = ROOT / "scenarios" / "paper-fig11.toml"
FIG12 = ROOT / "scenarios" / "paper-fig12.toml"


def mission_of(path: Path) -> Mission:
    return parse_scenario(path.read_bytes(), str(path))


class TlogMaker:
    """Write one vehicle's tlog: positions from the autopilot, uploads from the companion."""

    def __init__(self, path: Path, sysid: int) -> None:
        self.f = path.open("wb")
        self.ap = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.cc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)
        self.sysid = sysid

    def _put(self, t_s: float, msg: mavlink.MAVLink_message, enc: mavlink.MAVLink) -> None:
        self.f.write(struct.pack(">Q", int(1.7e15 + t_s * 1e6)) + msg.pack(enc))

    def fix(self, t_s: float, lat: float, lon: float, rel_alt_m: float) -> None:
        self._put(t_s, mavlink.MAVLink_global_position_int_message(
            int(t_s * 1000), round(lat * 1e7), round(lon * 1e7), int(rel_alt_m * 1000),
            int(rel_alt_m * 1000), 0, 0, 0, 0), self.ap)

    def upload(self, t_s: float, points: list[tuple[float, float]], alt_m: float = 100.0,
               *, ack: bool = True) -> None:
        self._put(t_s, mavlink.MAVLink_mission_count_message(self.sysid, 1, len(points), 0),
                  self.cc)
        for seq, (lat, lon) in enumerate(points):
            self._put(t_s, mavlink.MAVLink_mission_item_int_message(
                self.sysid, 1, seq, 6, 16, int(seq == 1), 1, 0, 30, 0, 0, round(lat * 1e7),
                round(lon * 1e7), alt_m, 0), self.cc)
        if ack:
            self._put(t_s, mavlink.MAVLink_mission_ack_message(self.sysid, 191, 0, 0), self.ap)

    def close(self) -> None:
        self.f.close()


def path_through(mission: Mission, waypoints_ne: list[tuple[float, float]], speed: float = 18.0,
                 dt: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Times and lat/lon of a constant-speed polyline through local waypoints."""
    pts = np.asarray(waypoints_ne, float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_total = float(seg.sum())
    s = np.arange(0.0, s_total, speed * dt)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    ne = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)
    return s / speed, mission.frame.to_geo(ne)


def write_vehicle(mission: Mission, path: Path, sysid: int, waypoints_ne: list[tuple[float,
                  float]], *, boot_at_activation_s: float, alt_m: float = 100.0,
                  uploads: int = 2, bad_upload: bool = False) -> None:
    t, ll = path_through(mission, waypoints_ne)
    home = (mission.home.lat, mission.home.lon)
    tm = TlogMaker(path, sysid)
    for k in range(20):  # holding before activation, over the start
        v = mission.vehicles[sysid - 1]
        tm.fix(boot_at_activation_s - 10.0 + k * 0.5, v.start.lat, v.start.lon, alt_m)
    for i, (ti, (la, lo)) in enumerate(zip(t, ll, strict=True)):
        if i % max(1, len(t) // uploads) == 0:
            cur, nxt = ll[min(i + 5, len(ll) - 1)], ll[min(i + 10, len(ll) - 1)]
            pts = [home, tuple(cur), tuple(nxt), home]
            if bad_upload and i == 0:
                pts = [home, tuple(cur), tuple(nxt)]
            tm.upload(boot_at_activation_s + ti, pts)
        tm.fix(boot_at_activation_s + ti, la, lo, alt_m)
    if uploads:  # a transfer cut short at the end of the run: no ACK, not a mission
        tm.upload(boot_at_activation_s + float(t[-1]), [home, home], ack=False)
    tm.close()


def fig11_run(tmp_path: Path, *, through_nofly: bool = False, bad_upload: bool = False
              ) -> tuple[Mission, Path]:
    m = mission_of(FIG11)
    run = tmp_path / "run"
    run.mkdir()
    (run / "scenario.toml").write_bytes(FIG11.read_bytes())
    t = {x.id: x.position_ne for x in m.targets}
    v1, v2 = m.vehicles
    route1 = [v1.start_ne, (600.0, -300.0), (1400.0, -300.0), t["t1"], (1400.0, -300.0),
              (600.0, -300.0), (0.0, 0.0)]
    if through_nofly:
        o1 = np.mean(np.asarray(m.no_fly[0].polygon_ne), axis=0)
        route1 = [v1.start_ne, tuple(o1), t["t1"], (0.0, 0.0)]
    route2 = [v2.start_ne, (600.0, 0.0), (1400.0, 0.0), t["t2"], t["t3"], (600.0, 1000.0),
              (0.0, 0.0)]
    write_vehicle(m, run / "uav1.tlog", 1, route1, boot_at_activation_s=30.0, alt_m=100.0,
                  bad_upload=bad_upload)
    write_vehicle(m, run / "uav2.tlog", 2, route2, boot_at_activation_s=50.0, alt_m=130.0)
    meta = {"run": {"vehicles": {"uav1": {"activation_sim_s": 30.0},
                                 "uav2": {"activation_sim_s": 50.0}}, "wall_s": 12.0}}
    (run / "summary.json").write_text(json.dumps(meta))
    return m, run


def test_tlog_reader_separates_autopilot_and_companion(tmp_path: Path) -> None:
    m, run = fig11_run(tmp_path)
    tr = read_tlog(run / "uav1.tlog", "uav1")
    assert len(tr) > 100 and tr.t_sim_s[0] == pytest.approx(20.0)
    assert np.all(np.diff(tr.t_sim_s) >= 0)
    assert len(tr.uploads) >= 3
    done = [u for u in tr.uploads if u.accepted]
    assert all(four_item_ok(u, m.home.lat, m.home.lon) for u in done)
    assert [u.accepted for u in tr.uploads] == [True] * len(done) + [False]
    assert not four_item_ok(tr.uploads[-1], m.home.lat, m.home.lon)
    assert tr.alt_m.max() == pytest.approx(100.0)


def test_judge_clean_flight(tmp_path: Path) -> None:
    m, run = fig11_run(tmp_path)
    summary, flights = analyse(run, m, {"uav1": 30.0, "uav2": 50.0})
    tg = summary["targets"]
    assert {k: v["by"] for k, v in tg.items()} == {"t1": "uav1", "t2": "uav2", "t3": "uav2"}
    assert tg["t2"]["t"] < tg["t3"]["t"]
    team = summary["team"]
    assert team["targets_visited"] == 3 and team["incursions"] == 0
    assert team["left_field"] is False and team["all_home"] is True
    assert team["all_uploads_four_item"] is True
    for v in summary["vehicles"].values():
        assert v["transfers_unfinished"] == 1
        assert v["final_distance_to_home_m"] < HOME_RADIUS_M
        assert all(d > 0 for d in v["min_distance_to_no_fly_m"].values())
    # mission time starts at activation: uav1 flew 30 s of sim time before it (holding)
    assert flights["uav1"].t_s[0] == pytest.approx(-10.0)
    # the two start 30 m apart in altitude and ~500 m apart, diverge, then both come home
    assert 25.0 <= team["min_separation_m"] < 500.0
    d1 = summary["vehicles"]["uav1"]["distance_flown_m"]
    assert 4000 < d1 < 6000


def test_judge_stops_at_the_end_of_the_run(tmp_path: Path) -> None:
    m, run = fig11_run(tmp_path)
    full, _ = analyse(run, m, {"uav1": 30.0, "uav2": 50.0})
    cut, _ = analyse(run, m, {"uav1": 30.0, "uav2": 50.0}, end_s=150.0)
    assert full["team"]["mission_time_s"] > 250.0 and cut["team"]["mission_time_s"] <= 150.0
    late = [k for k, v in full["targets"].items() if v["t"] > 150.0]
    assert late and all(not cut["targets"][k]["visited"] for k in late)
    assert cut["vehicles"]["uav1"]["distance_flown_m"] < full["vehicles"]["uav1"][
        "distance_flown_m"]
    assert cut["team"]["all_home"] is False


def test_judge_counts_incursions_and_bad_uploads(tmp_path: Path) -> None:
    m, run = fig11_run(tmp_path, through_nofly=True, bad_upload=True)
    summary, _ = analyse(run, m, {"uav1": 30.0, "uav2": 50.0})
    v1 = summary["vehicles"]["uav1"]
    assert v1["points_inside_no_fly"]["o1"] > 0 and v1["min_distance_to_no_fly_m"]["o1"] == 0
    assert summary["team"]["incursions"] == v1["points_inside_no_fly"]["o1"]
    assert v1["uploads_four_item"] == v1["uploads"] - 1
    assert summary["team"]["all_uploads_four_item"] is False


def test_activation_falls_back_to_first_upload(tmp_path: Path) -> None:
    m, run = fig11_run(tmp_path)
    (run / "summary.json").unlink()
    summary, flights = analyse(run, m, {})
    assert flights["uav2"].t_s[0] == pytest.approx(-10.0)
    assert summary["team"]["targets_visited"] == 3


def test_popup_counts_only_after_it_appears(tmp_path: Path) -> None:
    m = mission_of(FIG12)
    run = tmp_path / "run"
    run.mkdir()
    t3 = m.target("t3")
    assert t3.appears_at_s == 90.0
    v1 = m.vehicles[0]
    # passes t3 at about t = 2 km / 18 m/s ~ 110 s, back at ~ 170 s ... and once early
    early = [v1.start_ne, t3.position_ne, (0.0, 0.0)]
    write_vehicle(m, run / "uav1.tlog", 1, early, boot_at_activation_s=10.0)
    summary, _ = analyse(run, m, {"uav1": 10.0})
    t_pass = summary["targets"]["t3"]["t"]
    assert summary["targets"]["t3"]["visited"] is True and t_pass >= 90.0
    # the same path flown 60 s earlier passes t3 before it exists: not a visit
    summary, _ = analyse(run, m, {"uav1": 70.0})
    assert summary["targets"]["t3"]["visited"] is False


def test_snapshot_times_follow_the_scenario() -> None:
    m12 = mission_of(FIG12)
    times = snapshot_times(m12, [], 400.0)
    assert [x[0] for x in times] == ["a", "b", "c", "d"]
    assert [x[1] for x in times][1:] == [90.0, 150.0, 400.0]
    m13 = mission_of(ROOT / "scenarios" / "paper-fig13.toml")
    assert [x[1] for x in snapshot_times(m13, [], 380.0)][1:3] == [160.0, 210.0]
    m11 = mission_of(FIG11)
    assert [x[1] for x in snapshot_times(m11, [], 300.0)] == [30.0, 100.0, 200.0, 300.0]


def test_report_writes_pictures_and_summary_rows(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    plan = {"vehicle": "uav1", "t": 0.0, "waypoints": [[37.742, -92.143], [37.75, -92.15]]}
    (run / "plans.jsonl").write_text(json.dumps(plan) + "\n")
    summary, paths = report(run, tmp_path / "pics")
    assert [p.name for p in paths] == ["snapshots.png", "final.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000
    [row] = summary_rows([summary])
    assert row[:5] == ["paper-fig11", "3/3", "0", "no", "yes"] and row[-1] == "12"


def test_report_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match="no such run directory"):
        report(tmp_path / "nope")
    (tmp_path / "r").mkdir()
    with pytest.raises(RecordError, match=r"scenario\.toml: missing"):
        report(tmp_path / "r")
    (tmp_path / "r" / "scenario.toml").write_bytes(FIG11.read_bytes())
    with pytest.raises(RecordError, match="no tlog"):
        report(tmp_path / "r")


def test_report_cli_json_and_one_line_errors(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    gs = [sys.executable, "-m", "groundstation.cli", "report"]
    ok = subprocess.run([*gs, str(run), "--json", "--no-pictures"], capture_output=True,
                        text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    doc = json.loads(ok.stdout)
    assert doc["team"]["targets_visited"] == 3 and doc["run"]["wall_s"] == 12.0
    bad = subprocess.run([*gs, str(tmp_path / "missing")], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr
    assert "missing" in bad.stderr


# --- malformed records (issue 13): one-line RecordError, never a traceback -------------------


def _report_error(run: Path, out: Path | None = None, pictures: bool = True) -> str:
    with pytest.raises(RecordError) as info:
        report(run, out, pictures=pictures)
    message = str(info.value)
    assert "\n" not in message and message, message
    return message


def test_clean_flight_has_an_ok_verdict(tmp_path: Path) -> None:
    m, run = fig11_run(tmp_path)
    summary, _ = analyse(run, m, {"uav1": 30.0, "uav2": 50.0})
    assert summary["team"]["verdict"] == "ok" and summary["team"]["problems"] == []


def test_empty_or_garbage_tlogs_are_no_evidence_not_a_pass(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    (run / "uav1.tlog").write_bytes(b"")
    (run / "uav2.tlog").write_bytes(os.urandom(4096))
    summary, _ = report(run, pictures=False)
    team = summary["team"]
    assert team["all_uploads_four_item"] is False
    assert team["verdict"].startswith("fail: ")
    assert "no track after activation (uav1, uav2)" in team["problems"]
    assert "no uploads (uav1, uav2)" in team["problems"]
    # one good vehicle does not make the run pass either
    (tmp_path / "b").mkdir()
    _, run2 = fig11_run(tmp_path / "b")
    (run2 / "uav2.tlog").unlink()
    summary2, _ = report(run2, pictures=False)
    assert summary2["team"]["problems"] == ["no tlog (uav2)", "targets missed (t2, t3)"]


def test_summary_with_the_wrong_shapes_names_the_key(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    summ = run / "summary.json"
    for doc, needle in (({"run": {"vehicles": ["uav1", "uav2"]}}, "run.vehicles = ["),
                        ({"run": {"vehicles": {"uav1": 3}}}, "run.vehicles.uav1 = 3"),
                        ({"run": {"vehicles": {"uav1": {"activation_sim_s": "x"}}}},
                         "activation_sim_s = 'x'"),
                        ({"run": {"mission_time_s": 10**400}}, "run.mission_time_s"),
                        ({"run": {"wall_s": [1]}}, "run.wall_s"),
                        ({"run": 5}, "run = 5"), ([1, 2], "expected a JSON object")):
        summ.write_text(json.dumps(doc))
        assert needle in _report_error(run, pictures=False)
    summ.write_text("[" * 100_000 + "]" * 100_000)
    assert "nested more than" in _report_error(run, pictures=False)
    summ.write_bytes(b'{"run": "\xff"}')
    assert "not UTF-8" in _report_error(run, pictures=False)


def test_nan_in_the_run_metadata_is_refused_not_printed_as_json(tmp_path: Path) -> None:
    """`run` is copied into the judged summary: a NaN there (Python's json reads it) made
    `report --json` print `"run": NaN`, which is not JSON (found by test_fuzz_record)."""
    _, run = fig11_run(tmp_path)
    summ = run / "summary.json"
    meta = json.loads(summ.read_text())
    for where, value in ((("vehicles", "uav2", "note"), math.nan), (("extra",), [1, math.inf]),
                         (("vehicles", "uav1", "t"), -math.inf)):
        doc = json.loads(json.dumps(meta))
        node = doc["run"]
        for step in where[:-1]:
            node = node[step]
        node[where[-1]] = value
        summ.write_text(json.dumps(doc))
        assert "expected a finite number" in _report_error(run, pictures=False)
    summ.write_text('{"run": {"vehicles": {"uav1": {"activation_sim_s": 30.0}, '
                    '"uav2": {"run": NaN}}}}')
    bad = subprocess.run([sys.executable, "-m", "groundstation.cli", "report", str(run),
                          "--json", "--no-pictures"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stdout == "", bad.stdout[-300:]
    assert bad.stderr.count("\n") == 1 and "run.vehicles.uav2.run = nan" in bad.stderr


def test_a_key_with_a_newline_stays_on_the_one_line(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    (run / "summary.json").write_text(json.dumps({"run": {"vehicles": {"a\nb": 3}}}))
    assert "run.vehicles.a\\nb = 3" in _report_error(run, pictures=False)


def test_bad_event_and_plan_lines_name_file_and_line(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    events = run / "events.jsonl"
    events.write_bytes(b'{"t": 0, "kind": "activated"}\n{"kind": "\xff\xfe"}\n')
    assert "events.jsonl:2: not UTF-8" in _report_error(run)
    events.write_text('{"t": 0}\n' + "[" * 5000 + "]" * 5000 + "\n")
    assert "events.jsonl:2: JSON nested more than" in _report_error(run)
    events.write_text('{"t": 0, "kind": "activated"}\n')
    plans = run / "plans.jsonl"
    for plan, needle in (({"vehicle": "uav1", "t": 0.0, "waypoints": [[37.74, "x"]]},
                          "waypoints[0]"),
                         ({"vehicle": "uav1", "t": 0.0, "waypoints": [[37.74, -92.1, 5.0]]},
                          "waypoints[0]"),
                         ({"vehicle": "uav1", "t": 0.0, "waypoints": "junk"}, "waypoints"),
                         ({"vehicle": "uav1", "t": "soon", "waypoints": []}, "t: expected"),
                         ({"t": 0.0, "waypoints": []}, "vehicle: expected"),
                         ({"vehicle": "uav1", "t": 0.0, "waypoints": [[1e400, 0.0]]},
                          "waypoints[0]")):
        plans.write_text(json.dumps(plan) + "\n")
        message = _report_error(run)
        assert "plans.jsonl: plan 1" in message and needle in message, message
    plans.write_text('{"vehicle": "uav1", "t": NaN, "waypoints": []}\n')
    assert "t: expected a number" in _report_error(run)


@pytest.mark.timeout(60)
def test_a_tlog_or_out_dir_of_the_wrong_kind_is_one_line(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    (run / "uav1.tlog").unlink()
    (run / "uav1.tlog").mkdir()
    assert "uav1.tlog: cannot read: not a regular file (a directory)" in _report_error(
        run, pictures=False)
    (run / "uav1.tlog").rmdir()
    os.mkfifo(run / "uav1.tlog")  # would block the tlog reader forever
    assert "not a regular file (a FIFO)" in _report_error(run, pictures=False)
    (run / "uav1.tlog").unlink()
    out = tmp_path / "out.png"
    out.write_text("a file, not a directory\n")
    assert f"--out {out}: exists and is not a directory" in _report_error(run, out)
    assert "--out" in _report_error(run, out / "sub")


def test_report_cli_on_a_malformed_record_is_one_line(tmp_path: Path) -> None:
    _, run = fig11_run(tmp_path)
    (run / "summary.json").write_text(json.dumps({"run": {"vehicles": ["uav1"]}}))
    gs = [sys.executable, "-m", "groundstation.cli", "report"]
    bad = subprocess.run([*gs, str(run), "--json"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1, bad.stderr
    assert "Traceback" not in bad.stderr and "run.vehicles" in bad.stderr
