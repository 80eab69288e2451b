"""The judge's separation verdict (issue 21), on tlogs in the real tlog format: two aircraft
in conflict by the scenario's standard (closer than both minima at once) fail the run.

The "old behaviour" case is the one of the issue: every aircraft went home and circled it at
the same altitude; the judge before this one passed it (only a 3-D figure, no verdict).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import groundstation.plot
from ecops.mission import Mission
from ecops.separation import SeparationStandard
from groundstation.record import (
    Flight,
    analyse,
    separation_conflicts,
    separation_text,
)
from groundstation.report import report
from testbed.fly import mission_ok
from tests.unit.test_record import FIG11, TlogMaker, fig11_run, mission_of

R_M = 80.0  # home circle radius
OMEGA = 18.0 / R_M  # rad/s at 18 m/s


def circling_home(mission: Mission, run: Path, sysid: int, *, alt_m: float, lag_rad: float,
                  t0_s: float = 10.0, duration_s: float = 120.0) -> None:
    """A tlog of one aircraft circling home (from activation at sim time t0_s) at `alt_m`,
    `lag_rad` behind the reference phase."""
    tm = TlogMaker(run / f"{mission.vehicles[sysid - 1].id}.tlog", sysid)
    home = (mission.home.lat, mission.home.lon)
    tm.upload(t0_s, [home, home, home, home])
    for t in np.arange(0.0, duration_s, 0.2):
        a = OMEGA * t - lag_rad
        la, lo = mission.frame.to_geo(np.array([[R_M * math.cos(a), R_M * math.sin(a)]]))[0]
        tm.fix(t0_s + float(t), float(la), float(lo), alt_m)
    tm.close()


def home_circle_run(tmp_path: Path, alt2_m: float, name: str = "run") -> tuple[Mission, Path]:
    m = mission_of(FIG11)
    run = tmp_path / name
    run.mkdir()
    (run / "scenario.toml").write_bytes(FIG11.read_bytes())
    circling_home(m, run, 1, alt_m=100.0, lag_rad=0.0)
    circling_home(m, run, 2, alt_m=alt2_m, lag_rad=0.3)  # 2 R sin(0.15) = 24 m behind
    meta = {"run": {"vehicles": {"uav1": {"activation_sim_s": 10.0},
                                 "uav2": {"activation_sim_s": 10.0}}}}
    (run / "summary.json").write_text(json.dumps(meta))
    return m, run


def test_old_behaviour_circling_home_at_one_altitude_fails(tmp_path: Path) -> None:
    m, run = home_circle_run(tmp_path, alt2_m=100.0)
    summary, _ = analyse(run, m, {"uav1": 10.0, "uav2": 10.0})
    team = summary["team"]
    assert team["separation_lost"] is True
    assert team["min_separation_m"] == pytest.approx(2 * R_M * math.sin(0.15), abs=0.5)
    assert team["separation_conflict_pair"] == ["uav1", "uav2"]
    assert team["min_horizontal_separation_m"] == pytest.approx(23.9, abs=0.5)
    assert team["min_vertical_separation_m"] == 0.0
    [c] = team["separation_conflicts"]
    assert c["pair"] == ["uav1", "uav2"] and c["start_s"] == pytest.approx(0.0, abs=0.3)
    assert c["end_s"] == pytest.approx(119.8, abs=0.3)
    assert not mission_ok(summary | {"team": team | {"targets_visited": 3, "all_home": True,
                                                      "left_field": False}})
    line = separation_text(team)
    assert line is not None and line.startswith("SEPARATION LOST: uav1 and uav2 at t = 0.0 s")
    assert "\n" not in line


def test_the_same_pair_30_m_apart_vertically_passes(tmp_path: Path) -> None:
    m, run = home_circle_run(tmp_path, alt2_m=130.0)
    summary, _ = analyse(run, m, {"uav1": 10.0, "uav2": 10.0})
    team = summary["team"]
    assert team["separation_lost"] is False and team["separation_conflicts"] == []
    assert team["min_separation_m"] >= 30.0
    assert separation_text(team) is None
    assert team["separation_standard"] == {"min_horizontal_separation_m": 100.0,
                                           "min_vertical_separation_m": 30.0,
                                           "height_keeping_tolerance_m": 3.0}
    # Layers 30 m apart kept to within the height-keeping tolerance (3 m) are separated ...
    m, run = home_circle_run(tmp_path, alt2_m=127.5, name="run27")
    team = analyse(run, m, {"uav1": 10.0, "uav2": 10.0})[0]["team"]
    assert team["separation_lost"] is False
    # ... 26 m apart is a conflict, though the 3-D distance is more than 26 m.
    m, run = home_circle_run(tmp_path, alt2_m=126.0, name="run26")
    team = analyse(run, m, {"uav1": 10.0, "uav2": 10.0})[0]["team"]
    assert team["separation_lost"] is True and team["min_vertical_separation_m"] == 26.0
    assert team["min_horizontal_separation_m"] == pytest.approx(23.9, abs=0.5)


def _flight(vid: str, t: list[float], ne: list[tuple[float, float]], alt: list[float]) -> Flight:
    arr = np.asarray(ne, float)
    return Flight(vid, np.asarray(t, float), arr, np.asarray(alt, float), arr[:, 0], arr[:, 1])


def test_exact_geometry_finds_a_crossing_between_reports() -> None:
    # Head-on at the same height, position reports 10 s apart: at the reports they are
    # 200 m apart, in between they pass through each other.
    std = SeparationStandard(100.0, 30.0)
    a = _flight("a", [0, 10, 20], [(0, -100), (0, 100), (0, 300)], [100, 100, 100])
    b = _flight("b", [0, 10, 20], [(0, 100), (0, -100), (0, -300)], [100, 100, 100])
    [c] = separation_conflicts(std, {"a": a, "b": b})
    assert c.min_h_m == pytest.approx(0.0, abs=1e-6) and c.min_3d_m == pytest.approx(0.0)
    assert (c.start_s, c.end_s) == (pytest.approx(2.5), pytest.approx(7.5))
    # Two conflicts of one pair are listed apart; before activation (t < 0) counts.
    a2 = _flight("a", [-20, -10, 0, 10, 20], [(0, 0)] * 5, [100, 100, 150, 100, 100])
    b2 = _flight("b", [-20, -10, 0, 10, 20], [(0, 50)] * 5, [100, 100, 100, 100, 100])
    cs = separation_conflicts(std, {"a": a2, "b": b2})
    assert [(round(c.start_s, 1), round(c.end_s, 1)) for c in cs] == [(-20.0, -4.0),
                                                                      (4.0, 20.0)]
    assert all(c.min_v_m == 0.0 and c.min_h_m == pytest.approx(50.0) for c in cs)
    # Tracks that never share a moment are not compared.
    late = _flight("b", [30, 40], [(0, 0), (0, 10)], [100, 100])
    assert separation_conflicts(std, {"a": a2, "b": late}) == []


def test_report_fails_the_run_and_the_picture_says_so(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    _, run = home_circle_run(tmp_path, alt2_m=100.0)
    titles: list[str] = []
    real = groundstation.plot.plot_mission

    def recording(*args: object, **kw: object) -> object:
        titles.append(str(kw.get("title")))
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(groundstation.plot, "plot_mission", recording)
    summary, _ = report(run, tmp_path / "pics")
    assert summary["team"]["separation_lost"] is True
    assert any(t.endswith(", SEPARATION LOST") for t in titles), titles
    gs = [sys.executable, "-m", "groundstation.cli", "report", "--no-pictures"]
    bad = subprocess.run([*gs, str(run)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1, bad.stderr
    assert bad.stderr.count("\n") == 1 and "SEPARATION LOST: uav1 and uav2" in bad.stderr
    _, ok_run = home_circle_run(tmp_path, alt2_m=130.0, name="ok")
    good = subprocess.run([*gs, str(ok_run), "--json"], capture_output=True, text=True,
                          timeout=120)
    assert good.returncode == 0, good.stderr
    assert json.loads(good.stdout)["team"]["separation_lost"] is False


def test_the_clean_fig11_record_passes(tmp_path: Path) -> None:
    m, run = fig11_run(tmp_path)
    team = analyse(run, m, {"uav1": 30.0, "uav2": 50.0})[0]["team"]
    assert team["separation_lost"] is False, team["separation_conflicts"]
