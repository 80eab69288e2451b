"""`ecops-sitl fly` south of the equator and west of Greenwich (issue 13): every coordinate is
negative somewhere on Earth, and the whole chain takes it: the scenario, `fly`'s command lines
for its `ecops-sitl run` children (`--home`, `--start`), the local frame (ecops.geo), the SITL,
the daemons' plans and uploads, an operator's `groundstation target add --lat -33.4 --lon -70.5`
typed the natural way, and the judge reading the tlogs.

- near Canberra (latitude -35.36): one UAV, two targets, flown into a RUN_DIR, then started
  again into it with `--overwrite` as `make demo` does: the second run starts clean (its daemon
  restores nothing of the first flight and takes the new mission and starts on it; stopped by
  SIGTERM once activated: its flight would be the first one's);
- near Santiago de Chile (-33.46, -70.55): two UAVs, two targets, a no-fly area, and a target
  the operator adds in flight with the ground-station CLI.

Each judged from the run record as tests/integration/test_fly.py does. About 30 s wall per
flight (speed-up 10).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from ecops.scenario import parse_scenario
from groundstation.record import read_jsonl, read_tlog
from tests.integration.test_fly import (
    _companion_plans,
    activated,
    check_quality,
    check_record,
    fly_cmd,
    run_fly,
    wait_file,
)
from tests.integration.test_fly_auth import gs

pytestmark = pytest.mark.slow

DATA = Path(__file__).resolve().parent / "data"
SPEEDUP = 10.0


def check_started_where_told(run_dir: Path, mission: object) -> None:
    """Each aircraft's first tlog position is its scenario start: the negative coordinates
    reached the SITL as they are (a sign lost would put it thousands of km away)."""
    for v in mission.vehicles:  # type: ignore[attr-defined]
        tr = read_tlog(run_dir / f"{v.id}.tlog", v.id)
        n, e = mission.frame.to_local(tr.lat[0], tr.lon[0])  # type: ignore[attr-defined]
        s = mission.frame.point(v.start)  # type: ignore[attr-defined]
        assert math.hypot(n - s[0], e - s[1]) < 150.0, (v.id, tr.lat[0], tr.lon[0])


def this_run(run_dir: Path, first_net: str) -> bool:
    """Whether RUN_DIR's record is a new run's: its network.json (fresh ports) is not the
    first run's. Written before the run's events.jsonl, which it starts empty."""
    try:
        net = (run_dir / "network.json").read_text()
    except FileNotFoundError:
        return False
    return net != first_net


def test_canberra_flies_and_flies_again_over_its_record(tmp_path: Path) -> None:
    scen = DATA / "south-canberra.toml"
    mission = parse_scenario(scen.read_bytes(), str(scen))
    assert mission.home.lat < 0
    run_dir = tmp_path / "canberra"
    rc, out, _ = run_fly(scen, run_dir, SPEEDUP)
    assert "Traceback" not in out
    assert rc == 0, out[-3000:]
    s = check_record(run_dir, mission)
    check_started_where_told(run_dir, mission)
    if _companion_plans():
        check_quality(s)
    first = s["run"]["started_utc"], s["run"]["vehicles"]["uav1"]["ports"]
    first_net = (run_dir / "network.json").read_text()

    # Again with --overwrite, up to its activation (its flight would be the first one's): the
    # second run is a run of its own, a new record and a new daemon state, and its daemon
    # takes the new mission and starts on it. Then SIGTERM.
    proc = subprocess.Popen(fly_cmd(scen, run_dir, SPEEDUP, "--quiet", "--no-pictures",
                                    "--overwrite"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 120
        while not (activated(run_dir) and this_run(run_dir, first_net)):  # (not the first's)
            assert proc.poll() is None and time.monotonic() < end, "fly did not activate"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130 and "Traceback" not in out, out[-3000:]
    s = json.loads((run_dir / "summary.json").read_text())
    assert (s["run"]["started_utc"], s["run"]["vehicles"]["uav1"]["ports"]) != first
    check_started_where_told(run_dir, mission)  # its own tlog, from this run's start
    events = read_jsonl(run_dir / "events.jsonl")
    started = [e for e in events if e["kind"] == "started" and e.get("source") == "fly"]
    assert len(started) == 1, started  # one run's events, not two runs' appended
    log_text = (run_dir / "logs" / "uav1-companion.log").read_text()
    assert log_text.count("ecops-companion uav1 (team") == 1, "log of two runs"
    # a state directory of its own, not the first's: its incarnation written once
    assert (run_dir / "state" / "uav1" / "incarnation").is_file()
    assert not (run_dir / "state" / "uav1" / "incarnation.prev").exists()
    assert "from the state directory" not in log_text and "already active" not in log_text
    assert not [e for e in events if e["kind"] == "restored"]
    loaded = [e for e in events if e["kind"] == "mission_loaded" and e.get("vehicle") == "uav1"]
    assert loaded, "the second run's daemon did not take the mission"
    # (the daemon's `activated` names who activated it in `source`: the ground station)
    assert any(e["kind"] == "activated" and e.get("vehicle") == "uav1" for e in events), \
        "the second run's daemon did not start"


def test_santiago_two_uavs_and_an_operators_target_west_and_south(tmp_path: Path) -> None:
    scen = DATA / "southwest-santiago.toml"
    mission = parse_scenario(scen.read_bytes(), str(scen))
    assert mission.home.lat < 0 and mission.home.lon < 0
    run_dir = tmp_path / "santiago"
    proc = subprocess.Popen(fly_cmd(scen, run_dir, SPEEDUP, "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    p1 = (-33.443879, -70.5472)  # (1300 N, 0 E), inside the field, nobody's yet
    try:
        wait_file(run_dir / "network.json", proc)
        end = time.monotonic() + 120
        while not activated(run_dir):
            assert proc.poll() is None and time.monotonic() < end, "fly did not activate"
            time.sleep(0.2)
        net = json.loads((run_dir / "network.json").read_text())
        p = gs(net, "target", "add", "--id", "p1", "--lat", str(p1[0]), "--lon", str(p1[1]),
               "--reward", "100", "--scenario", str(scen), key_file=net["key_file"])
        assert p.returncode == 0, p.stderr
        assert p.stdout.startswith("target p1 added on "), p.stdout
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(60)
    assert "Traceback" not in out
    assert proc.returncode == 0, out[-3000:]
    s = check_record(run_dir, mission)
    check_started_where_told(run_dir, mission)
    if _companion_plans():
        check_quality(s)
    assert set(s["vehicles"]) == {"uav1", "uav2"}
    # The operator's target was flown over, by the tlogs (the scenario's judge knows only t1, t2)
    q = mission.frame.to_local(*p1)
    closest = {}
    for vid in ("uav1", "uav2"):
        tr = read_tlog(run_dir / f"{vid}.tlog", vid)
        ne = mission.frame.to_local(tr.lat, tr.lon)
        closest[vid] = float(np.min(np.hypot(ne[:, 0] - q[0], ne[:, 1] - q[1])))
    assert min(closest.values()) <= mission.visit_radius_m, closest
    events = read_jsonl(run_dir / "events.jsonl")
    assert any(e["kind"] == "visited" and e.get("target") == "p1" for e in events
               if e.get("source") == "companion"), [e for e in events if e["kind"] == "visited"]
