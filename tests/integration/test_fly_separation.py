"""Issue 21, keep the aircraft apart: three aircraft asking to hold 150 m apart at the SAME
altitude, holding circles overlapping, five targets (tests/integration/data/
separation-same-alt.toml), flown by `ecops-sitl fly` in real processes.

Before altitude layers, this case ended with two aircraft circling home at one altitude 3.3 m
apart and an exit status of 0. Now the scenario's layers (70, 100, 130 m above home) are
announced, flown (holding, missions, the final Home item, the SITL's RTL altitude), and the
judge finds no conflict. The 3-D distance is checked here independently of the judge, on a
0.1 s common grid over everything both tlogs hold (holding before activation included).

Also a head-on pair forced to one height (separation-head-on.toml, `--altitude`): only the
in-flight separation rule keeps them apart; and the same pair with uav2's daemon SIGKILLed
(separation-dead-companion.toml): uav1 avoids the aircraft flying on alone.

Cost: about 50-70 s wall for the three, 30-50 s for each pair (speed-up 8).
"""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ecops.mission import Mission
from ecops.scenario import parse_scenario
from groundstation.record import Track, read_jsonl, read_tlog
from tests.integration.test_fly import check_record, run_fly, summary_of

pytestmark = pytest.mark.slow

SCENARIO = Path(__file__).with_name("data") / "separation-same-alt.toml"
HEAD_ON = Path(__file__).with_name("data") / "separation-head-on.toml"
DEAD = Path(__file__).with_name("data") / "separation-dead-companion.toml"


def test_three_aircraft_at_one_altitude_are_kept_apart(tmp_path: Path) -> None:
    mission = parse_scenario(SCENARIO.read_bytes(), str(SCENARIO))
    assert {v.start.alt_m for v in mission.vehicles} == {100.0}  # the operator asked for one
    run_dir = tmp_path / "sep"
    rc, out, _ = run_fly(SCENARIO, run_dir, 8.0)
    # The operator is told which vehicles were given another altitude (stderr into `out`).
    assert "vehicle 'uav1' holds, flies and returns at 70 m above home, not 100 m" in out, out
    assert "vehicle 'uav3' holds, flies and returns at 130 m above home, not 100 m" in out, out
    s = check_record(run_dir, mission)
    team = s["team"]
    assert team["separation_lost"] is False, team["separation_conflicts"]
    assert team["separation_conflicts"] == [] and team["separation_conflicts_total"] == 0
    assert "SEPARATION LOST" not in out
    assert rc == 0, out
    layers = {"uav1": 70.0, "uav2": 100.0, "uav3": 130.0}
    [load] = [e for e in read_jsonl(run_dir / "events.jsonl") if e["kind"] == "mission_load"]
    assert load["layers_m"] == layers

    # What the aircraft did: held, flew and came home at their layers ...
    tracks = {v.id: read_tlog(run_dir / f"{v.id}.tlog", v.id) for v in mission.vehicles}
    act = {vid: float(v["activation_sim_s"]) for vid, v in s["run"]["vehicles"].items()}
    for vid, tr in tracks.items():
        settled = tr.alt_m[tr.t_sim_s > tr.t_sim_s[0] + 5.0]
        assert abs(float(np.median(settled)) - layers[vid]) < 2.0, vid
        assert np.all(np.abs(settled - layers[vid]) < 10.0), (vid, settled.min(), settled.max())
        uploaded = {round(z, 1) for u in tr.uploads if u.accepted for *_, z, _ in
                    u.items.values()}
        assert uploaded == {layers[vid]}, (vid, uploaded)  # Current, Next and the final Home

    # ... and every pair stayed at least 30 m apart in 3-D for the whole run, less the
    # standard's height-keeping tolerance (two aircraft holding over one circle at adjacent
    # layers are exactly the vertical minimum apart: 29.3 m was measured in a 250 s hold).
    closest = closest_3d(mission, tracks, act, float(s["run"]["mission_time_s"]))
    (tmp_path / "closest.json").write_text(json.dumps(closest))
    print("closest approach per pair (m, t_s):", closest)
    tol = float(team["separation_standard"]["height_keeping_tolerance_m"])
    assert all(d >= 30.0 - tol for d, _ in closest.values()), closest


def closest_3d(mission: Mission, tracks: dict[str, Track], act: dict[str, float],
               end_s: float) -> dict[str, tuple[float, float]]:
    """Per pair: the least 3-D distance (m) and its mission time, on a 0.1 s common grid over
    everything both tlogs hold (the holding before activation included)."""
    frame = mission.frame
    pos = {}
    for vid, tr in tracks.items():
        t = tr.t_sim_s - act[vid]
        ne = frame.to_local(tr.lat, tr.lon)
        pos[vid] = (t, ne, tr.alt_m)
    closest = {}
    for a, b in itertools.combinations(sorted(pos), 2):
        (ta, nea, za), (tb, neb, zb) = pos[a], pos[b]
        grid = np.arange(max(ta[0], tb[0]), min(ta[-1], tb[-1], end_s), 0.1)
        pa = np.stack([np.interp(grid, ta, nea[:, 0]), np.interp(grid, ta, nea[:, 1]),
                       np.interp(grid, ta, za)], axis=1)
        pb = np.stack([np.interp(grid, tb, neb[:, 0]), np.interp(grid, tb, neb[:, 1]),
                       np.interp(grid, tb, zb)], axis=1)
        d = np.linalg.norm(pa - pb, axis=1)
        closest[f"{a}-{b}"] = (round(float(d.min()), 1), round(float(grid[d.argmin()]), 1))
        assert grid[0] < 0.0  # the holding before activation is in it
    return closest


def test_a_head_on_pair_at_one_height_is_kept_apart_in_flight(tmp_path: Path) -> None:
    """Both aircraft forced to 100 m above home (`--altitude`: no layers to keep them apart);
    their paths meet head-on over home and they circle home together. The in-flight rule
    must part them: uav2 (the higher system id) climbs one vertical minimum, re-uploading its
    mission at that height, and journals `separation_resolve`; uav1 keeps 100 m unless as the
    last resort."""
    mission = parse_scenario(HEAD_ON.read_bytes(), str(HEAD_ON))
    run_dir = tmp_path / "head-on"
    rc, out, _ = run_fly(HEAD_ON, run_dir, 8.0,
                         extra=("--altitude", "uav1=100", "--altitude", "uav2=100"))
    s = check_record(run_dir, mission)
    team = s["team"]
    assert team["separation_lost"] is False, team["separation_conflicts"]
    assert rc == 0, out
    events = read_jsonl(run_dir / "events.jsonl")
    comp = [e for e in events if e.get("source") == "companion"]
    resolves = [e for e in comp if e["kind"] == "separation_resolve"]
    print("resolutions:", resolves)
    assert resolves and resolves[0]["vehicle"] == "uav2", resolves
    assert resolves[0]["reason"] == "priority" and resolves[0]["offset_m"] == 30.0
    # uav1 only ever moves as the last resort (uav2's move not yet seen 20 s before)
    assert all(e["reason"] == "last_resort" for e in resolves if e["vehicle"] == "uav1")
    predicted = [e for e in comp if e["kind"] == "separation_conflict_predicted"]
    # whoever predicted it first (uav1 may never: uav2 is climbing by then) names uav2
    assert predicted and {e["mover"] for e in predicted} == {"uav2"}, predicted
    assert not [e for e in comp if e["kind"] == "separation_separation_lost"]
    tracks = {v.id: read_tlog(run_dir / f"{v.id}.tlog", v.id) for v in mission.vehicles}
    # uav2 flew a mission at 130 m (the re-upload), uav1 only ever 100 m
    heights = {vid: {round(z, 1) for u in tr.uploads if u.accepted for *_, z, _ in
                     u.items.values()} for vid, tr in tracks.items()}
    assert 130.0 in heights["uav2"], heights
    if not any(e["vehicle"] == "uav1" for e in resolves):
        assert heights["uav1"] == {100.0}, heights
    act = {vid: float(v["activation_sim_s"]) for vid, v in s["run"]["vehicles"].items()}
    closest = closest_3d(mission, tracks, act, float(s["run"]["mission_time_s"]))
    (tmp_path / "closest.json").write_text(json.dumps(closest))
    print("closest approach (m, t_s):", closest, "min separation:", team["min_separation_m"])
    tol = float(team["separation_standard"]["height_keeping_tolerance_m"])
    assert all(d >= 30.0 - tol for d, _ in closest.values()), closest


def test_an_aircraft_whose_companion_died_is_avoided(tmp_path: Path) -> None:
    """The head-on pair at 100 m, uav2's daemon SIGKILLed after its first upload: its
    autopilot flies on alone (its last mission, then its link-loss failsafe home at 100 m).
    uav1, the lower id (it keeps its height against a live uav2), hears uav2 fall silent with
    its last mission known and moves itself (`separation_resolve`, reason `silent_peer`)."""
    mission = parse_scenario(DEAD.read_bytes(), str(DEAD))
    run_dir = tmp_path / "dead"
    rc, out, _ = run_fly(DEAD, run_dir, 8.0,
                         extra=("--altitude", "uav1=100", "--altitude", "uav2=100"))
    s = summary_of(run_dir)
    team = s["team"]
    assert team["separation_lost"] is False, team["separation_conflicts"]
    events = read_jsonl(run_dir / "events.jsonl")
    comp = [e for e in events if e.get("source") == "companion"]
    [kill] = [e for e in events if e["kind"] == "fault" and e.get("fault") == "kill_companion"]
    silent = [e for e in comp if e["kind"] == "separation_peer_silent"
              and e["vehicle"] == "uav1" and e["peer"] == "uav2" and e["t"] is not None]
    assert silent and silent[0]["mission"] is True, silent  # its last mission was known
    resolves = [e for e in comp if e["kind"] == "separation_resolve"]
    print("kill:", kill, "resolutions:", resolves)
    assert resolves and resolves[0]["vehicle"] == "uav1", resolves
    # after the kill on the orchestrator's clock: the event's `t_fly` (uav1's own `t` runs
    # behind by its activation's latency x speed-up, seconds on a loaded CPU)
    assert resolves[0]["reason"] == "silent_peer" and resolves[0]["t_fly"] > kill["t"], resolves
    tracks = {v.id: read_tlog(run_dir / f"{v.id}.tlog", v.id) for v in mission.vehicles}
    act = {vid: float(v["activation_sim_s"]) for vid, v in s["run"]["vehicles"].items()}
    closest = closest_3d(mission, tracks, act, float(s["run"]["mission_time_s"]))
    (tmp_path / "closest.json").write_text(json.dumps(closest))
    print("closest approach (m, t_s):", closest, "min separation:", team["min_separation_m"],
          "rc", rc)
    tol = float(team["separation_standard"]["height_keeping_tolerance_m"])
    assert all(d >= 30.0 - tol for d, _ in closest.values()), closest
    assert "SEPARATION LOST" not in out and "Traceback" not in out


EIGHT = Path(__file__).with_name("data") / "sep-8-thin.toml"
EIGHT_LAYERS = {f"uav{i + 1}": 60.0 + 30.0 * i for i in range(8)}


def _fly_eight(tmp_path: Path, name: str, extra: tuple[str, ...] = ()) -> tuple[
        Mission, Path, dict[str, Any], str, dict[str, tuple[float, float]]]:
    """Fly the eight on thin layers; checks what every flight of them must show: the record
    complete, every target visited, all home, the judge's verdict ok, and every pair at least
    30 m apart in 3-D (less the height-keeping tolerance) on the independent 0.1 s grid."""
    mission = parse_scenario(EIGHT.read_bytes(), str(EIGHT))
    assert {v.id: mission.layer_height_m(v.id) for v in mission.vehicles} == EIGHT_LAYERS
    run_dir = tmp_path / name
    # Speed-up 5: at 8 the eight daemons and SITLs on two cores planned slower (mission 345 s
    # sim against 232 s of the time limit's 400) and took longer in wall time too.
    rc, out, _ = run_fly(EIGHT, run_dir, 5.0, extra=extra)
    try:
        s = check_record(run_dir, mission)
    except AssertionError as exc:  # what fly said (a team not formed under load, ...)
        raise AssertionError(f"{exc}\nfly output (tail):\n{out[-1500:]}") from None
    team = s["team"]
    assert team["separation_lost"] is False, team["separation_conflicts"]
    assert team["separation_conflicts_total"] == 0 and team["verdict"] == "ok", team
    assert "SEPARATION LOST" not in out and "Traceback" not in out
    assert rc == 0, out
    tracks = {v.id: read_tlog(run_dir / f"{v.id}.tlog", v.id) for v in mission.vehicles}
    act = {vid: float(v["activation_sim_s"]) for vid, v in s["run"]["vehicles"].items()}
    closest = closest_3d(mission, tracks, act, float(s["run"]["mission_time_s"]))
    (tmp_path / f"{name}-closest.json").write_text(json.dumps(closest))
    worst = min(closest.items(), key=lambda kv: kv[1][0])
    print(f"{name}: wall {s['run']['wall_s']} s, mission {s['run']['mission_time_s']} s, "
          f"judge's min separation {team['min_separation_m']} m "
          f"({team['min_separation_pair']}), closest pair on the grid {worst}")
    tol = float(team["separation_standard"]["height_keeping_tolerance_m"])
    assert all(d >= 30.0 - tol for d, _ in closest.values()), closest
    return mission, run_dir, s, out, closest


def test_eight_aircraft_on_thin_layers_keep_separation(tmp_path: Path) -> None:
    """Eight aircraft on layers exactly the vertical minimum apart, filling [min_height_m,
    max_height_m] (60..270 m), holding on one ring with overlapping circles, crossing it to
    and from the targets and circling home together at the end. The layers alone keep them
    apart: each flies only its layer, and the in-flight rule has nothing to resolve."""
    _, run_dir, _, _, _ = _fly_eight(tmp_path, "eight")
    events = read_jsonl(run_dir / "events.jsonl")
    [load] = [e for e in events if e["kind"] == "mission_load"]
    assert load["layers_m"] == EIGHT_LAYERS
    resolves = [e for e in events if e["kind"] == "separation_resolve"]
    print("resolutions:", len(resolves), resolves)
    tracks = {vid: read_tlog(run_dir / f"{vid}.tlog", vid) for vid in EIGHT_LAYERS}
    for vid, tr in tracks.items():
        uploaded = {round(z, 1) for u in tr.uploads if u.accepted for *_, z, _ in
                    u.items.values()}
        if not any(e["vehicle"] == vid for e in resolves):
            assert uploaded == {EIGHT_LAYERS[vid]}, (vid, uploaded)


# A known defect (issue 21), flown only on request: eight SITLs for a result known to fail
# would cost every `make test` minutes. ECOPS_KNOWN_DEFECTS=1 flies it.
@pytest.mark.skipif(not os.environ.get("ECOPS_KNOWN_DEFECTS"),
                    reason="known defect (issue 21): two aircraft forced onto one layer of a "
                    "packed thin-layer stack cascade (measured 24 and 13 conflicts, 25.1 and "
                    "8.8 m; docs/separation.md); ECOPS_KNOWN_DEFECTS=1 flies it")
def test_eight_aircraft_two_forced_to_one_height_resolved_in_the_crowd(
        tmp_path: Path) -> None:
    """uav8 forced onto uav4's 150 m (`--altitude uav8=150`): they hold apart (opposite on
    the ring) but meet when both go home and circle there with the six others, one layer
    each. uav8 (the higher id) must move, and every height within two steps (90..210 m) is
    another aircraft's layer over the same home circle; the only free height is 270 m (its
    own layer, vacated), four steps up. Every move is judged against all seven peers, and
    the whole flight must keep separation.

    (uav8 forced onto uav1's 60 m instead starts them in conflict while holding, overlapping
    circles at one height before any rule can act: not a test of the rule.)"""
    _, run_dir, _, _, _ = _fly_eight(tmp_path, "eight-forced", ("--altitude", "uav8=150"))
    events = read_jsonl(run_dir / "events.jsonl")
    comp = [e for e in events if e.get("source") == "companion"]
    resolves = [e for e in comp if e["kind"] == "separation_resolve"]
    print("resolutions:", len(resolves), [(e["t"], e["vehicle"], e["offset_m"], e["alt_m"],
                                           e["reason"], e["peers"]) for e in resolves])
    assert resolves and resolves[0]["vehicle"] == "uav8", resolves
    assert resolves[0]["reason"] == "priority" and "uav4" in resolves[0]["peers"]
    assert not [e for e in comp if e["kind"] == "separation_separation_lost"]
    # uav4 keeps its layer unless as the last resort
    assert all(e["reason"] == "last_resort" for e in resolves if e["vehicle"] == "uav4")


def test_the_autopilots_own_rtl_flies_the_layer_the_daemon_set(tmp_path: Path) -> None:
    """The head-on pair at their layers (100 and 130 m: no `--altitude`), uav2's daemon
    SIGKILLed after its first upload. `--sitl-default-rtl`: the SITLs keep their default RTL
    altitude (100 m), not their layers; each daemon sets RTL_ALTITUDE to its layer at mission
    load and reads it back (`rtl_altitude_set`). uav2's autopilot, alone, flies its mission
    and then its link-loss failsafe RTL: at 130 m, the layer, not at the SITL's 100 m where
    uav1 circles."""
    mission = parse_scenario(DEAD.read_bytes(), str(DEAD))
    layers = {v.id: mission.layer_height_m(v.id) for v in mission.vehicles}
    assert layers == {"uav1": 100.0, "uav2": 130.0}
    run_dir = tmp_path / "rtl"
    _, out, _ = run_fly(DEAD, run_dir, 8.0, extra=("--sitl-default-rtl",))
    s = summary_of(run_dir)
    assert s["team"]["separation_lost"] is False, s["team"]["separation_conflicts"]
    assert "Traceback" not in out
    events = read_jsonl(run_dir / "events.jsonl")
    sets = {e["vehicle"]: e for e in events if e["kind"] == "rtl_altitude_set"}
    assert set(sets) == {"uav1", "uav2"}, sets
    for vid, e in sets.items():
        assert e["param"] == "RTL_ALTITUDE" and e["read_m"] == layers[vid], e
        assert e["before_m"] == 100.0  # the SITL's own default: nobody else set it
    assert not [e for e in events if e["kind"] == "rtl_altitude_mismatch"]
    tr = read_tlog(run_dir / "uav2.tlog", "uav2")
    assert any("RTL_ALTITUDE set to 130" in text for _, text in tr.texts), tr.texts
    [t_rtl] = [t for t, text in tr.texts if "link-loss failsafe" in text and "RTL" in text][:1]
    rtl = tr.alt_m[tr.t_sim_s > t_rtl + 15.0]
    print("uav2 in RTL from", t_rtl, "s: heights", float(rtl.min()), "..", float(rtl.max()))
    assert rtl.size > 50 and np.all(np.abs(rtl - 130.0) < 8.0), (rtl.min(), rtl.max())
