"""Real `ecops-sitl run` + real `ecops-companion` processes + real zenoh (SPEC 2.6, issue 6).

Each daemon finds its autopilot, plans off-line while holding, starts on `activate` (sent over
zenoh by the test, as `groundstation activate` does), and flies the evolutionary planner's
plan with 4-item missions. Judged from the records: the SITL's tlog (every mission it received
has exactly 4 items, items 0 and 3 at home; the flown track; sim-time stamps) and the daemons'
zenoh events (mission time), never from the wall clock.

- Fig. 13, ArduPilot personality, with a 20 s command-link dropout mid-mission: the vehicle
  turns for home during it, rejoins after it (rejoin, upload, AUTO), visits t1, t2,
  t3 in their windows and comes home.
- Fig. 13, PX4 personality (it flies item 0, so the daemon sets current = 1): same mission.
- Fig. 11, two vehicles, two daemons, two SITLs: the targets are split by trading (none twice,
  none left out), both vehicles work, both daemons agree on one coordinator, both come home.
  t1 and t2 get a time window closing at 180 s: with constant rewards one vehicle's tour of
  all three (about 6.4 km) beats two tours (about 9 km) on team J (10), and trading rightly
  gives one vehicle everything; the paper's time-dependent weights are what make sharing pay.
  One vehicle cannot reach both by 180 s (at least 207 s), two can (about 120 s each).

Judged by sim time (mission time from the daemons, tlog stamps from the SITL). A loaded CPU
still costs sim time where the daemons compute: at speed-up 10 a second of wall time spent
planning or trading is 10 s of the aircraft circling. So the team is activated only once it is
formed and its market converged (as `groundstation activate` waits), and a departure evolves
for at most 5 s of mission time; measured on 2 unloaded cores, t2 (window to 180 s) is visited
at 143-148 s. Cost on 2 shared cores: about 35-100 s of wall time each (speed-up 10).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion.config import MavlinkConfig
from tests.integration.companion_harness import (
    SCENARIOS,
    Flight,
    check_missions,
    fly,
    with_windows,
)

pytestmark = pytest.mark.slow

FIG13 = SCENARIOS / "paper-fig13.toml"
FIG11 = SCENARIOS / "paper-fig11.toml"
ARDUPLANE_RTL = 11
FIG13_SPEEDUP = 10.0
# the daemon's defaults (`[mavlink]`, docs/companion.md), which the harness keeps
MAVLINK_UPLOAD_TIMEOUT_S = MavlinkConfig.upload_timeout_s
MAVLINK_COMMAND_TIMEOUT_S = MavlinkConfig.command_timeout_s


def _visits_in_windows(flight: Flight) -> None:
    visits = flight.visits()
    assert sorted(visits) == sorted(t.id for t in flight.mission.targets), visits
    for target in flight.mission.targets:
        assert len(visits[target.id]) == 1, f"{target.id} visited by {visits[target.id]}"
        # confirmed from the SITL's own track, not only from the daemon's word
        (who,) = visits[target.id]
        d = flight.min_dist_m(who, *target.position_ne)
        assert d <= flight.mission.visit_radius_m, f"{who} passed {target.id} at {d:.0f} m"


def _ends_home(flight: Flight, vehicle: str, radius_m: float = 300.0) -> None:
    _, n, e = flight.tlogs[vehicle].track[-1]
    assert math.hypot(n, e) < radius_m, f"{vehicle} ended {math.hypot(n, e):.0f} m from home"


def _clean_exit(flight: Flight) -> None:
    for vid, code in flight.exit_codes.items():
        assert code == 0, flight.daemon_out[vid][-3000:]
        # The 2 s bar is measured (docs/companion.md: ~0.02 s); on a loaded shared CPU a
        # wall-clock bound can only catch a hang, so it is generous here.
        assert flight.stop_s[vid] < 5.0, f"{vid}: SIGTERM took {flight.stop_s[vid]:.2f} s"
        out = flight.daemon_out[vid]
        assert "zenoh session closed" in out and "Traceback" not in out, out[-3000:]


def test_fig13_ardupilot_with_dropout(tmp_path: Path) -> None:
    # Dropout at 150 s of SITL time: activation comes 5-30 s (sim) after the SITL starts, so
    # this is 120-145 s into the mission, between t1 and t2, as in the paper.
    flight = fly(FIG13, tmp_path, autopilot="ardupilot", speedup=FIG13_SPEEDUP,
                 dropouts={"uav1": "150:20"})
    check_missions(flight, "uav1")
    _visits_in_windows(flight)
    windows = {t.id: t.window_s for t in flight.mission.targets}
    for e in flight.of("visited"):
        w = windows[e["target"]]
        assert w is None or w[0] <= e["t"] <= w[1], e
    assert [e["target"] for e in flight.of("visited")] == ["t1", "t2", "t3"]
    # (not a `dropout` before activation, t null: under load the telemetry may start late)
    drop = next(e["t"] for e in flight.of("dropout") if e["t"] is not None)
    back = next(e["t"] for e in flight.of("link_back") if e["t"] is not None)
    # Rejoined after the link came back: a rejoin, then AUTO, every upload between them through
    # at its first attempt. How many sim seconds that takes is the round trips' wall time x
    # the speed-up, which load sets, not the protocol (at load ~40: 9.9 s sim at speed-up 5,
    # 21 s at 10; an upload in flight at the dropout may land first): the bar is the first
    # attempt's own limits (each upload + its set current, then set mode), past which the
    # daemon retries.
    rejoin = next(float(e["t"]) for e in flight.of("rejoin") if e["t"] >= back)
    auto = next(float(e["t"]) for e in flight.of("mode")
                if e["mode"] == "auto" and e["t"] >= rejoin)
    ups = [e for e in flight.of("upload") if back <= e["t"] <= auto]
    assert ups and all(e["retries"] == 0 for e in ups), ups
    first_attempt_s = (len(ups) * (MAVLINK_UPLOAD_TIMEOUT_S + MAVLINK_COMMAND_TIMEOUT_S)
                       + MAVLINK_COMMAND_TIMEOUT_S) * FIG13_SPEEDUP
    assert auto - back <= first_attempt_s, (back, rejoin, auto)
    # mid-mission: flying the plan and with targets still to visit (the dropout is scheduled in
    # SITL time, so where it falls in the mission depends on how soon activation came)
    flying = min(e["t"] for e in flight.of("upload"))
    assert flying < drop < flight.of("visited")[-1]["t"]
    # during the dropout the vehicle turned for home: its failsafe RTL or Next -> Home
    tl = flight.tlogs["uav1"]
    rtl = any(mode == ARDUPLANE_RTL for _, mode in tl.modes)
    assert rtl or _heads_home(flight), tl.modes
    _ends_home(flight, "uav1")
    _clean_exit(flight)


def _heads_home(flight: Flight) -> bool:
    track = flight.tlogs["uav1"].track
    for (t0, n0, e0), (_, n1, e1) in zip(track, track[5:], strict=False):
        step = (n1 - n0, e1 - e0)
        home = (-n0, -e0)
        norm = math.hypot(*step) * math.hypot(*home)
        if math.hypot(n0, e0) > 500 and norm > 0 and (step[0] * home[0] + step[1] * home[1]) \
                > 0.9 * norm and t0 > 60:
            return True
    return False


def test_fig13_px4(tmp_path: Path) -> None:
    flight = fly(FIG13, tmp_path, autopilot="px4", speedup=10.0)
    check_missions(flight, "uav1")
    _visits_in_windows(flight)
    assert [e["target"] for e in flight.of("visited")] == ["t1", "t2", "t3"]
    _ends_home(flight, "uav1")
    _clean_exit(flight)


def test_fig11_two_vehicles_share_the_targets(tmp_path: Path) -> None:
    scenario = with_windows(FIG11, tmp_path, {"t1": (0.0, 180.0), "t2": (0.0, 180.0)})
    flight = fly(scenario, tmp_path, autopilot="ardupilot", speedup=10.0)
    for vid in ("uav1", "uav2"):
        check_missions(flight, vid)
        _ends_home(flight, vid)
    _visits_in_windows(flight)  # each target exactly once, none left out
    workers = {e["vehicle"] for e in flight.of("visited")}
    assert workers == {"uav1", "uav2"}, flight.visits()  # shared out: both vehicles work
    windows = {t.id: t.window_s for t in flight.mission.targets}
    for e in flight.of("visited"):
        w = windows[e["target"]]
        assert w is None or w[0] <= e["t"] <= w[1], e
    # every visit was by the vehicle the market gave the target to at the time
    for e in flight.of("visited"):
        owned = list(flight.before[e["vehicle"]]["tasks"])
        for a in flight.of("allocation", e["vehicle"]):
            if a["t"] is not None and a["t"] <= e["t"]:
                owned = a["tasks"].split(",")
        assert e["target"] in owned, (e, flight.before, flight.of("allocation"))
    # one active coordinator, and both daemons follow it (from activation on)
    coords = {vid: [flight.before[vid]["coordinator"]] + [
        e["coordinator"] for e in flight.of("coordinator", vid)] for vid in ("uav1", "uav2")}
    assert coords["uav1"][-1] == coords["uav2"][-1] is not None, coords
    assert {flight.states[v]["coordinator"] for v in ("uav1", "uav2")} == {coords["uav1"][-1]}
    assert sum(flight.states[v]["is_coordinator"] for v in ("uav1", "uav2")) == 1
    _clean_exit(flight)
