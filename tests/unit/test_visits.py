"""Visits judged on every position report (`ecops.visits.VisitTrack`), and the daemon using it.

A pass across a turn is seen by the reports on the way through it; a check that runs seconds
later (a busy market step on a loaded machine) must still count it.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from companion.coordination import MarketView
from ecops.visits import VisitTrack

from .daemon_helpers import daemon

RADIUS_M = 50.0


def arc(centre: tuple[float, float], r_m: float, n: int, t0_s: float = 0.0,
        dt_s: float = 0.2) -> list[tuple[float, tuple[float, float]]]:
    """Fixes on a half turn of radius `r_m` around `centre`, bulging west (towards smaller
    east), one every `dt_s`."""
    out = []
    for k in range(n):
        a = math.pi * k / (n - 1)
        out.append((t0_s + k * dt_s, (centre[0] + r_m * math.cos(a),
                                      centre[1] - r_m * math.sin(a))))
    return out


def static(targets: dict[str, tuple[float, float]]):  # type: ignore[no-untyped-def]
    return lambda tid, t_s: targets.get(tid)


def test_a_pass_on_a_turn_counts_however_late_the_judgement() -> None:
    """A half turn whose middle passes 40 m from the target, and whose ends are 120 m east of
    it: judged once at the end, the track still sees the closest approach at mid-turn, where
    the straight line between the first and the last fix stays 120 m away."""
    track = VisitTrack()
    target = (0.0, 0.0)
    fixes = arc((0.0, 120.0), 80.0, 41)
    for t, p in fixes:
        track.add(t, p)
    seen = track.judge(["t1"], static({"t1": target}), RADIUS_M)
    assert [v.target for v in seen] == ["t1"]
    assert seen[0].distance_m <= RADIUS_M
    assert 2.5 < seen[0].t_s < 4.1  # entering the radius, before mid-turn
    # The chord between the first and the last fix stays 80 m + away from the target.
    first, last = np.array(fixes[0][1]), np.array(fixes[-1][1])
    assert min(np.hypot(*(first + u * (last - first))) for u in np.linspace(0, 1, 101)) > 110


def test_a_moving_target_is_judged_on_the_relative_motion() -> None:
    """Vehicle and target cross on a stretch between two fixes 10 s apart: at the fixes they
    are 200 m apart, at mid-stretch they meet."""
    track = VisitTrack()
    track.add(0.0, (0.0, -100.0))
    track.add(10.0, (0.0, 100.0))

    def moving(tid: str, t_s: float) -> tuple[float, float]:
        return (0.0, 100.0 - 20.0 * t_s)

    seen = track.judge(["t1"], moving, RADIUS_M)
    assert [v.target for v in seen] == ["t1"] and seen[0].t_s == pytest.approx(5.0)
    assert seen[0].distance_m == pytest.approx(0.0, abs=1e-9)


def test_each_stretch_is_judged_once_and_the_next_starts_where_it_ended() -> None:
    track = VisitTrack()
    track.add(0.0, (0.0, -300.0))
    assert track.judge(["t1"], static({"t1": (0.0, 0.0)}), RADIUS_M) == []
    track.add(30.0, (0.0, 300.0))  # the stretch from the last judged fix passes over t1
    assert [v.target for v in track.judge(["t1"], static({"t1": (0.0, 0.0)}),
                                          RADIUS_M)] == ["t1"]
    assert track.judge(["t1"], static({"t1": (0.0, 0.0)}), RADIUS_M) == []  # once
    track.reset()
    track.add(40.0, (0.0, 300.0))
    assert track.judge(["t1"], static({"t1": (0.0, 0.0)}), RADIUS_M) == []


def test_bad_and_backward_fixes_are_ignored_and_unknown_targets_skipped() -> None:
    track = VisitTrack()
    track.add(1.0, (0.0, 500.0))
    track.add(0.5, (0.0, 0.0))  # older than the newest: not on the track
    track.add(math.nan, (0.0, 0.0))
    track.add(2.0, (math.inf, 0.0))
    assert track.pending == 1
    track.add(3.0, (0.0, 400.0))
    assert track.judge(["t1", "t2"], static({"t2": (0.0, 0.0)}), RADIUS_M) == []


@given(st.lists(st.tuples(st.floats(-2000, 2000), st.floats(-2000, 2000)), min_size=2,
                max_size=40),
       st.integers(1, 10), st.tuples(st.floats(-2000, 2000), st.floats(-2000, 2000)))
@example([(0.0, 1.0), (0.0, 0.0)], 2, (0.0, 0.0))  # the track begins within the radius
def test_how_often_it_is_judged_does_not_change_what_is_visited(
        points: list[tuple[float, float]], every: int, target: tuple[float, float]) -> None:
    """Judging after every fix or after every `every` fixes finds the same first pass."""
    look = static({"t1": target})

    def run(k: int) -> list[float]:
        track, times = VisitTrack(), []
        for i, p in enumerate(points):
            track.add(float(i), p)
            if (i + 1) % k == 0 or i == len(points) - 1:
                for v in track.judge([] if times else ["t1"], look, RADIUS_M):
                    times.append(v.t_s)
        return times

    assert run(1) == pytest.approx(run(every))


def fix(frame, north_m: float, east_m: float) -> SimpleNamespace:  # type: ignore[no-untyped-def]
    lat, lon = frame.to_geo([north_m, east_m])
    return SimpleNamespace(latitude_deg=float(lat), longitude_deg=float(lon),
                           relative_altitude_m=100.0, absolute_altitude_m=400.0)


def test_the_daemon_counts_a_pass_its_checks_were_too_far_apart_to_see(
        tmp_path: Path) -> None:
    """The autopilot reports every 0.2 s through a turn past t1; the daemon's visit check runs
    only before and after the turn (its market step took the seconds between). The visit is
    counted, at the time it came within the radius, and told to the market."""
    d, clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None and d.mission is not None
    d.worker.close()
    frame, ap = d.mission.frame, d.autopilot
    t1 = d.mission.target("t1").position_ne
    d._activate("test")
    d.view = MarketView(tasks=("t1",), activated=True)
    centre = (t1[0], t1[1] + 120.0)
    turn = arc(centre, 80.0, 41)
    ap._set_position(fix(frame, *turn[0][1]))
    d._check_visits()
    assert not d.visited
    for t, p in turn[1:]:
        clock.t = t
        ap._set_position(fix(frame, *p))
    d._check_visits()
    assert list(d.visited) == ["t1"] and d._visited_q == ["t1"]
    assert 2.5 < d.visited["t1"] < 4.1
