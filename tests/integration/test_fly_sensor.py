"""Moving-target sensor reports end to end (issue 7): `ecops-sitl fly` publishes where a moving
target really is; the companion takes the reports into its planner and the UAV visits the
target where it really is, which the scenario's prediction says it is not.

One UAV, one stationary and one moving target; at t = 20 s the moving target turns (a
`target_turn` event: the team is not told), so from then on the scenario's constant-velocity
prediction drifts away from the truth at 5.7 m/s. Judged from the tlog against the truth.
Junk published on the sensor key (unsigned, or signed but malformed) is rejected, counted and
logged, and changes nothing.
About 45 s wall (speed-up 10).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ecops.geo import GeoPoint, LocalFrame
from ecops.scenario import parse_scenario
from groundstation.record import read_jsonl

pytestmark = pytest.mark.slow

HOME = GeoPoint(37.7405, -92.1402)
SPEEDUP = 10.0
RADIUS_M = 60.0
TURN_AT_S = 20.0


def _ll(frame: LocalFrame, n: float, e: float) -> tuple[float, float]:
    lat, lon = frame.to_geo((n, e))
    return round(float(lat), 7), round(float(lon), 7)


def scenario_text() -> str:
    f = LocalFrame(HOME)
    field = [_ll(f, n, e) for n, e in ((-600, -1600), (-600, 1600), (2600, 1600),
                                         (2600, -1600))]
    start = _ll(f, 150.0, 0.0)
    t1 = _ll(f, 1100.0, -900.0)
    t2 = _ll(f, 1700.0, 700.0)  # said to go west at 4 m/s; really goes south from t = 20 s
    return "\n".join([
        'name = "sensor-turn"', "time_limit_s = 420.0", f"visit_radius_m = {RADIUS_M}",
        "[home]", f"lat = {HOME.lat}", f"lon = {HOME.lon}", "alt_m = 0.0",
        "[field]", "polygon = [" + ", ".join(f"[{a}, {b}]" for a, b in field) + "]",
        "[[vehicles]]", 'id = "uav1"',
        f"start = {{ lat = {start[0]}, lon = {start[1]}, alt_m = 100.0 }}",
        "cruise_speed_mps = 18.0", "min_turn_radius_m = 60.0", "endurance_s = 3600.0",
        "[[targets]]", 'id = "t1"', f"lat = {t1[0]}", f"lon = {t1[1]}", "reward = 100.0",
        "[[targets]]", 'id = "t2"', f"lat = {t2[0]}", f"lon = {t2[1]}", "reward = 100.0",
        "velocity_mps = [0.0, -4.0]",
        "[[events]]", f"at_s = {TURN_AT_S}", 'kind = "target_turn"', 'target = "t2"',
        "velocity_mps = [-4.0, 0.0]", "",
    ])


def publish_junk(run_dir: Path, proc: subprocess.Popen[str]) -> int:
    """Once the team is active, put reports on the sensor key of t2 that must change nothing
    until the daemon's log shows it refused both kinds (a fresh session may take a moment to
    meet it): unsigned ones (a stranger's: a forged report would steer the team) and malformed
    ones signed with the run's team key (a member's bug)."""
    from companion.config import ZenohConfig
    from companion.network import key, open_client
    from companion.security import Guard, read_key

    end = time.monotonic() + 120
    events = run_dir / "events.jsonl"
    while time.monotonic() < end and proc.poll() is None:
        if events.exists() and '"activated"' in events.read_text():
            break
        time.sleep(0.2)
    net = json.loads((run_dir / "network.json").read_text())
    log = run_dir / "logs" / "uav1-companion.log"
    session = open_client(ZenohConfig(connect=tuple(net["connect"]), lease_s=1.0))
    junk = [b"not json", b'{"t": "soon", "target": "t2", "lat": 0, "lon": 0}',
            json.dumps({"t": 5.0, "target": "t1", "lat": 37.75, "lon": -92.14}).encode(),
            json.dumps({"t": 5.0, "target": "t2", "lat": 95.0, "lon": -92.14}).encode()]
    forged = json.dumps({"t": 5.0, "target": "t2", "lat": 37.75, "lon": -92.14,
                         "velocity_mps": [0.0, 0.0]}).encode()
    channel = key(net["team"], "sensor", "t2")
    member = Guard(read_key(Path(net["key_file"])), "sensor-test", 1)
    sent = 0
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and proc.poll() is None:
            session.put(channel, forged)
            for payload in junk:
                session.put(channel, member.seal(channel, payload))
                sent += 1
            time.sleep(0.5)
            text = log.read_text()
            if "sensor report on t2 rejected" in text and "refused sensor message" in text:
                break
    finally:
        session.close()
    return sent


def test_the_uav_visits_a_moving_target_where_the_reports_say_not_where_predicted(
        tmp_path: Path) -> None:
    text = scenario_text()
    mission = parse_scenario(text, "sensor-turn.toml")
    scen = tmp_path / "sensor-turn.toml"
    scen.write_text(text)
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "testbed.cli", "fly", str(scen), "--speedup", f"{SPEEDUP:g}",
           "--out", str(run_dir), "--team", "sensortest", "--quiet", "--no-pictures"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        sent = publish_junk(run_dir, proc)
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(60)
    assert proc.returncode == 0, out[-3000:]
    summary: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    visit = summary["targets"]["t2"]
    assert visit["visited"] and visit["by"] == "uav1", summary["targets"]
    # Judged against the truth; where the scenario predicted t2 at that moment is far away,
    # so the visit cannot be the prediction's doing.
    tv = float(visit["t"])
    assert tv > TURN_AT_S + 30.0, visit
    t2 = mission.target("t2")
    pred = t2.position_at(tv)
    truth = np.asarray(t2.position_at(TURN_AT_S)) + np.array([-4.0, 0.0]) * (tv - TURN_AT_S)
    assert math.dist(pred, truth) > 3 * RADIUS_M, (tv, pred, truth)
    assert summary["targets"]["t1"]["visited"]
    events = read_jsonl(run_dir / "events.jsonl")
    tracks = [e for e in events if e.get("kind") == "sensor_track" and e.get("target") == "t2"]
    assert any(e["velocity_mps"] == [-4.0, 0.0] for e in tracks), tracks
    assert any(e.get("kind") == "target_turn" and e.get("source") == "fly" for e in events)
    log = (run_dir / "logs" / "uav1-companion.log").read_text()
    assert "sensor report on t2 rejected" in log, log[-2000:]
    assert "refused sensor message from sensor/t2: unsigned" in log, log[-2000:]
    assert sent >= 4
