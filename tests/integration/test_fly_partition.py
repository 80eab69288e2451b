"""Network partition end to end (issue 8): `ecops-sitl fly` with a `partition` event.

Three UAVs, each with its SITL and companion in a network namespace of its own
(`testbed.netpart`); 40 s into the mission uav1's zenoh traffic to the other two is blacked out
for 30 s (sim), then healed. Judged from the tlogs and events.jsonl:

- during the cut no zenoh traffic crosses (each side sees the other's peers gone, and hears
  nothing from them until the heal), while every vehicle keeps flying (its tlog shows it
  flying on, a vehicle with targets making for them, its autopilot accepting the missions
  its companion uploads: the MAVLink link lives inside its namespace);
- after the heal the team reconciles: one coordinator for all, no target owned by two
  vehicles, every target not yet visited owned; never two owners again to the end (a trade's
  hand-over, bounded by a phase limit and the claim lease, is not two owners);
- every target is visited, no incursion, everyone home (fly's own judge, exit 0).

Measured and printed (docs/reliability.md): time from the cut to each side seeing the other
gone, and from the heal to the reconciled allocation (sim s). About 75 s wall (speed-up 5).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ecops.geo import GeoPoint, LocalFrame
from ecops.scenario import parse_scenario
from groundstation.record import flights_for, load_tracks, read_jsonl
from testbed import netpart

REASON = netpart.unavailable_reason()
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(REASON is not None, reason=f"netpart: {REASON}")]

HOME = GeoPoint(37.7405, -92.1402)
SPEEDUP = 5.0
CUT_AT_S = 40.0
CUT_S = 30.0
ISOLATED = "uav1"
OTHERS = ("uav2", "uav3")
# Bound from the timers involved. Reconnect: zenoh's default connect retry backs off to 4 s
# wall and one attempt may take its 10 s open timeout (SYN retransmissions), wall seconds, so
# x SPEEDUP in sim. Then the market (companion.coordination.market_config at this speed-up,
# lease 1 s wall): presence 5 s, phase limit 5 s, so a trading round <= 4 phases = 20 s; a
# term sync and one round, twice. Measured: 3-15 s (docs/reliability.md).
RECONCILE_BOUND_S = (4.0 + 10.0) * SPEEDUP + 5.0 + 2 * 20.0
HANDOVER_S = 5.0 + 3.0  # phase limit + claim lease at this speed-up


def _ll(frame: LocalFrame, n: float, e: float) -> tuple[float, float]:
    lat, lon = frame.to_geo((n, e))
    return round(float(lat), 7), round(float(lon), 7)


def scenario_text() -> str:
    f = LocalFrame(HOME)
    field = [_ll(f, n, e) for n, e in ((-600, -1600), (-600, 1600), (2100, 1600),
                                         (2100, -1600))]
    lines = ['name = "partition-30s"', "time_limit_s = 600.0", "visit_radius_m = 60.0",
             "[home]", f"lat = {HOME.lat}", f"lon = {HOME.lon}", "alt_m = 0.0",
             "[field]", "polygon = [" + ", ".join(f"[{a}, {b}]" for a, b in field) + "]",
             # ...but a late visit still counts for something, so none is ever given up.
             "[objective]", "out_of_window_fraction = 0.3"]
    for i, (e, alt) in enumerate(((-300.0, 100.0), (0.0, 125.0), (300.0, 150.0)), start=1):
        lat, lon = _ll(f, 150.0, e)
        lines += ["[[vehicles]]", f'id = "uav{i}"',
                  f"start = {{ lat = {lat}, lon = {lon}, alt_m = {alt} }}",
                  "cruise_speed_mps = 18.0", "min_turn_radius_m = 60.0", "endurance_s = 3600.0"]
    for i, (n, e) in enumerate(((800, -900), (1400, -600), (1500, 0), (850, 150),
                                (1350, 700), (750, 950)), start=1):
        lat, lon = _ll(f, n, e)
        # Windows a single vehicle could not meet for all six: the targets are shared out.
        lines += ["[[targets]]", f'id = "t{i}"', f"lat = {lat}", f"lon = {lon}",
                  "reward = 100.0", "window_s = [0.0, 130.0]"]
    lines += ["[[events]]", f"at_s = {CUT_AT_S}", 'kind = "partition"', f'vehicle = "{ISOLATED}"',
              f"duration_s = {CUT_S}", ""]
    return "\n".join(lines)


def _t(e: dict[str, Any]) -> float:
    """One clock for every event: fly's mission time (on receipt for a daemon's event);
    before activation (no mission time yet) counts as -1."""
    t = e.get("t_fly", e.get("t"))
    return -1.0 if t is None else float(t)


def owners_at(events: list[dict[str, Any]], t: float) -> dict[str, set[str]]:
    """Each vehicle's tasks as its latest `allocation` event at or before `t` says."""
    out: dict[str, set[str]] = {}
    for e in events:
        te = _t(e)
        if e.get("kind") == "allocation" and te <= t:
            tasks = str(e.get("tasks", "-"))
            out[str(e["vehicle"])] = set() if tasks == "-" else set(tasks.split(","))
    return out


def coordinators_at(events: list[dict[str, Any]], t: float) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for e in events:
        te = _t(e)
        if e.get("kind") == "coordinator" and te <= t:
            out[str(e["vehicle"])] = e.get("coordinator")
    return out


def consistent(events: list[dict[str, Any]], t: float, vehicles: list[str],
               targets: set[str]) -> bool:
    """One coordinator followed by all, no target in two vehicles' task sets, and every
    target not visited yet owned by someone."""
    coords = coordinators_at(events, t)
    if len({coords.get(v) for v in vehicles}) != 1 or coords.get(vehicles[0]) is None:
        return False
    own = owners_at(events, t)
    seen: set[str] = set()
    for v in vehicles:
        tasks = own.get(v, set())
        if tasks & seen:
            return False
        seen |= tasks
    visited = {str(e["target"]) for e in events if e.get("kind") == "visited" and _t(e) <= t}
    return targets - visited <= seen


def judge_partition(run_dir: Path, scen: Path) -> dict[str, Any]:
    """Every check of the test on one run record; returns the measured figures."""
    events = read_jsonl(run_dir / "events.jsonl")
    cut = next(e for e in events if e.get("kind") == "fault" and e.get("fault") == "partition")
    heal = next(e for e in events if e.get("kind") == "fault_end"
                and e.get("fault") == "partition")
    # From the moment the cut began (its `ip` calls take a moment, seconds of sim time on a
    # loaded machine); to the moment the heal began.
    t_cut, t_heal = float(cut["t_begin"]), float(heal["t_begin"])
    assert cut["groups"] == [ISOLATED, ",".join(OTHERS)]
    # The orchestrator's loop plays timers every 0.1 s wall (0.5 s sim) when not starved.
    assert t_heal - t_cut == pytest.approx(CUT_S, abs=5.0)
    vehicles = [ISOLATED, *OTHERS]

    # Nothing crosses the cut: for every pair across it, the zenoh liveliness of the other
    # goes during the cut on at least one side, and once gone it does not come back before the
    # heal. (Both sides usually see it within one lease; with gossip on — the companion's
    # default — the side that holds a second, gossip-made TCP link to the peer may only see
    # it go when TCP gives up, 8-13 s wall: docs/reliability.md.) Back after the heal.
    def peer_events(me: str, peer: str, alive: bool) -> list[float]:
        return [_t(e) for e in events if e.get("kind") == "peer" and e.get("vehicle") == me
                and e.get("peer") == peer and e.get("alive") is alive]

    detect: dict[str, float | None] = {}
    back_s: dict[str, float] = {}
    for other in OTHERS:
        pair = ((ISOLATED, other), (other, ISOLATED))
        for me, peer in pair:
            gone = [t for t in peer_events(me, peer, False) if t_cut <= t <= t_heal]
            detect[f"{me}->{peer}"] = round(min(gone) - t_cut, 1) if gone else None
            if gone:
                assert not [t for t in peer_events(me, peer, True) if min(gone) < t < t_heal]
            back = [t for t in peer_events(me, peer, True) if t >= t_heal]
            assert back, f"{me} never saw {peer} back after the heal"
            back_s[f"{me}->{peer}"] = round(min(back) - t_heal, 1)
        assert any(detect[f"{a}->{b}"] is not None for a, b in pair), detect

    # Every vehicle flies on through the cut (judged from its tlog): airborne and flying; one
    # that owned targets keeps making for them and its autopilot keeps accepting the missions
    # its companion uploads (the MAVLink link lives inside the vehicle's namespace).
    summary: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    mission = parse_scenario(scen.read_text(), str(scen))
    tracks = load_tracks(run_dir, mission)
    activation = {v: summary["run"]["vehicles"][v]["activation_sim_s"] for v in vehicles}
    flights = flights_for(mission, tracks, activation)
    owned_at_cut = owners_at(events, t_cut)
    for vid in vehicles:
        f = flights[vid]
        inside = (f.t_s >= t_cut) & (f.t_s <= t_heal)
        assert inside.sum() > 10, vid
        ne = f.ne[inside]
        flown = float(np.linalg.norm(np.diff(ne, axis=0), axis=1).sum())
        speed = mission.vehicle(vid).cruise_speed_mps
        assert flown > 0.5 * speed * (t_heal - t_cut), f"{vid} flew {flown:.0f} m in the cut"
        mine = owned_at_cut.get(vid, set())
        if not mine:
            continue
        spots = np.array([mission.target(t).position_ne for t in sorted(mine)])
        d = np.min(np.hypot(*(ne[:, None, :] - spots[None, :, :]).transpose(2, 0, 1)), axis=1)
        assert d.min() <= mission.visit_radius_m or d.min() < d[0] - 150.0, (vid, d[0], d.min())
        act = activation[vid]
        assert act is not None
        acked = [u for u in tracks[vid].uploads if u.accepted
                 and t_cut < u.t_sim_s - act <= t_heal]
        assert acked, f"{vid}: no mission accepted during the cut"

    # After the heal the team reconciles: one coordinator followed by all, no target with two
    # owners, every target not visited yet owned (a daemon's `visited` claim frees it); and
    # from then on to the end of the mission no target ever has two owners again (a later
    # re-election may leave a target unowned for a moment; that is not a reconciliation
    # failure, a second owner would be).
    # Up to the end of the mission (at shutdown the daemons stop one by one and re-elect).
    t_end = next(float(e["t"]) for e in events if e.get("kind") == "stopped")
    grid = np.arange(t_heal, t_end - 1.0, 0.5)
    targets = {t.id for t in mission.targets}
    ok = [float(t) for t in grid if consistent(events, float(t), vehicles, targets)]
    assert ok, "the team never reconciled after the heal"
    t_reconciled = ok[0]
    reconcile_s = round(t_reconciled - t_heal, 1)
    assert reconcile_s <= RECONCILE_BOUND_S, reconcile_s
    # A trade's hand-over lists the task on both sides for a moment (the seller keeps it as
    # pending release until the buyer's claim is confirmed, so it never flies unowned): that
    # is bounded by a phase limit plus the claim lease. Longer is two owners.
    run_s = 0.0
    for t in grid[grid >= t_reconciled]:
        own = owners_at(events, float(t))
        flat = [x for v in vehicles for x in own.get(v, set())]
        run_s = run_s + 0.5 if len(flat) != len(set(flat)) else 0.0
        assert run_s <= HANDOVER_S, (float(t), own)
    coordinator_during = {v: coordinators_at(events, t_heal).get(v) for v in vehicles}
    # The market's own detection: the majority side elects a coordinator of its own.
    elected = [_t(e) for e in events if e.get("kind") == "market_coordinator_elected"
               and e.get("vehicle") in OTHERS and t_cut <= _t(e) <= t_heal]

    team = summary["team"]
    assert team["targets_visited"] == team["targets_total"] == 6, summary["targets"]
    assert team["incursions"] == 0 and team["all_home"]
    return {"detect_s": detect, "peer_back_after_heal_s": back_s,
            "majority_elects_s": round(min(elected) - t_cut, 1) if elected else None,
            "reconcile_after_heal_s": reconcile_s, "coordinators_before_heal": coordinator_during,
            "mission_time_s": team["mission_time_s"], "wall_s": summary["run"]["wall_s"]}


def test_a_30_s_partition_each_side_flies_on_and_the_team_reconciles(tmp_path: Path) -> None:
    scen = tmp_path / "partition.toml"
    scen.write_text(scenario_text())
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "testbed.cli", "fly", str(scen), "--speedup", f"{SPEEDUP:g}",
           "--out", str(run_dir), "--team", "parttest", "--quiet", "--no-pictures"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    figures = judge_partition(run_dir, scen)
    print("partition figures:", json.dumps(figures))


def test_sigterm_removes_the_namespaces_and_every_child(tmp_path: Path) -> None:
    """`--netns` without a partition: SIGTERM while it flies ends with 130, the record, no
    child left and no namespace, veth or bridge of the run left."""
    doc = scenario_text()
    scen = tmp_path / "one.toml"
    scen.write_text(doc[:doc.index("[[events]]")])
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "testbed.cli", "fly", str(scen), "--speedup", f"{SPEEDUP:g}",
           "--out", str(run_dir), "--team", "partterm", "--quiet", "--no-pictures", "--netns"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 120
        while not any(e.get("kind") == "activated" for e in _events_so_far(run_dir)):
            assert proc.poll() is None, proc.communicate()[0][-2000:]
            assert time.monotonic() < end, "no activation"
            time.sleep(0.2)
        net = json.loads((run_dir / "network.json").read_text())
        run_id = net["netns"]["run"]
        assert len(_leftovers(run_id)) >= 3 * 3  # namespaces, veths, observer links
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, out[-2000:]
    assert _leftovers(run_id) == []
    for pids in net["pids"].values():
        for pid in pids.values():
            assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(
                f"/proc/{pid}/status").read_text()
    assert (run_dir / "summary.json").exists()


def _events_so_far(run_dir: Path) -> list[dict[str, Any]]:
    try:
        return read_jsonl(run_dir / "events.jsonl")
    except Exception:  # not there yet, or half a line being written
        return []


def _leftovers(run_id: str) -> list[str]:
    spaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    return [w for w in (spaces + links).replace(":", " ").replace("@", " ").split()
            if run_id in w]
