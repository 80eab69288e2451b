"""`ecops-sitl fly`: the whole system in real processes, judged from the tlogs (issue 7).

Each test runs `python -m testbed.cli fly` as an operator would, on free ports, and checks the run
record (SPEC 5.4): what the aircraft did according to its SITL's tlog, not what a daemon says.

Two kinds of checks:
- what the orchestrator and the record must always do (faults in mission time, pop-ups
  revealed, status --json agreeing with the tlog, every upload Home-Current-Next-Home,
  everyone home), always run (clean-up on SIGTERM: tests/integration/test_fly_auth.py, on its
  flight);
- the paper's quality bars that need the companion to plan around obstacles and to trade
  targets (no no-fly incursion, separation, pop-up assigned within 5 s): run once the
  companion no longer flies the straight-line stand-in planner (issue 6), or when
  ECOPS_FLY_QUALITY=1.

Cost: about 80 s (Fig. 13 at speed-up 5: the SITL's failsafe needs 3 controller heartbeats,
3 x 5 = 15 s sim, inside the 20 s dropout), 90-120 s (random, 3 UAVs), and
per paper quality test about 90 s (speed-up 5, as `make demo`: the daemons' planners get
the CPU time the paper's scenarios need).
"""

from __future__ import annotations

import inspect
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.coordination import market_config
from ecops.scenario import parse_scenario
from groundstation.record import daemon_clock_offset_s, read_jsonl, read_tlog

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"
QUALITY_SPEEDUP = 5.0
FLY_LEASE_S = 1.0  # the zenoh lease ecops-sitl fly gives its daemons


def _companion_plans() -> bool:
    if os.environ.get("ECOPS_FLY_QUALITY") == "1":
        return True
    from companion.daemon import Daemon

    src = inspect.getsource(Daemon.__init__)
    return "or DirectRoutePlanner" not in src and "or SoloCoordination" not in src


quality = pytest.mark.skipif(not _companion_plans(), reason="the companion still flies the "
                             "straight-line stand-in planner without the market (issue 6)")


def fly_cmd(scenario: Path, run_dir: Path, speedup: float, *extra: str) -> list[str]:
    return [sys.executable, "-m", "testbed.cli", "fly", str(scenario), "--speedup", f"{speedup:g}",
            "--out", str(run_dir), "--team", "flytest", *extra]


def wait_file(path: Path, proc: subprocess.Popen[str], timeout_s: float = 120.0) -> None:
    end = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, f"fly exited early: {proc.returncode}"
        assert time.monotonic() < end, f"{path} did not appear"
        time.sleep(0.2)


def activated(run_dir: Path) -> bool:
    try:
        return any(e.get("kind") == "activated" and e.get("source") == "fly"
                   for e in read_jsonl(run_dir / "events.jsonl"))
    except Exception:  # half a line while it is written
        return False


def gs_status(run_dir: Path) -> dict[str, Any]:
    net = json.loads((run_dir / "network.json").read_text())
    cmd = [sys.executable, "-m", "groundstation.cli", "status", "--json", "--team", net["team"],
           "--lease-s", "1", "--timeout", "3"]
    for ep in net["connect"]:
        cmd += ["--connect", ep]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    doc: dict[str, Any] = json.loads(p.stdout)
    return doc


def run_fly(scenario: Path, run_dir: Path, speedup: float, *, samples: int = 0,
            extra: tuple[str, ...] = ()) -> tuple[int, str, list[dict[str, Any]]]:
    """Fly; take `samples` `groundstation status --json` snapshots during the mission."""
    proc = subprocess.Popen(fly_cmd(scenario, run_dir, speedup, "--quiet", *extra),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    taken: list[dict[str, Any]] = []
    try:
        if samples:
            wait_file(run_dir / "network.json", proc)
            end = time.monotonic() + 180
            while not activated(run_dir) and time.monotonic() < end and proc.poll() is None:
                time.sleep(0.2)
            for _ in range(samples):
                time.sleep(3.0)
                if proc.poll() is not None:
                    break
                taken.append(gs_status(run_dir))
        out, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:  # (draining its pipe: a full one would hold it up)
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    return proc.returncode, out, taken


def summary_of(run_dir: Path) -> dict[str, Any]:
    s: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    return s


def check_record(run_dir: Path, mission: Any) -> dict[str, Any]:
    for v in mission.vehicles:
        assert (run_dir / f"{v.id}.tlog").stat().st_size > 10_000
    for name in ("events.jsonl", "summary.json", "snapshots.png", "final.png",
                 "scenario.toml"):
        assert (run_dir / name).is_file(), name
    assert (run_dir / "snapshots.png").read_bytes()[:4] == b"\x89PNG"
    s = summary_of(run_dir)
    assert s["run"]["ended"] == "all_home", s["run"]
    team = s["team"]
    assert team["targets_visited"] == team["targets_total"], s["targets"]
    assert team["all_home"] and not team["left_field"]
    for vid, v in s["vehicles"].items():
        assert v["uploads"] > 0 and v["uploads"] == v["uploads_four_item"], vid
        assert v["final_distance_to_home_m"] <= 200.0
    return s


def check_quality(s: dict[str, Any]) -> None:
    team = s["team"]
    assert team["incursions"] == 0, s["vehicles"]
    sep = team["min_separation_m"]
    assert sep is None or sep >= 30.0


def test_fig13_dropout_heads_home_and_rejoins(tmp_path: Path) -> None:
    scen = SCENARIOS / "paper-fig13.toml"
    mission = parse_scenario(scen.read_bytes(), str(scen))
    run_dir = tmp_path / "fig13"
    rc, out, samples = run_fly(scen, run_dir, 5.0, samples=2)
    (tmp_path / "status-samples.json").write_text(json.dumps(samples))  # kept for a failure
    assert rc in (0, 1), out
    s = check_record(run_dir, mission)
    assert rc == (0 if s["team"]["incursions"] == 0 else 1)
    assert "Traceback" not in out

    events = read_jsonl(run_dir / "events.jsonl")
    [fault] = [e for e in events if e["kind"] == "fault"]
    assert fault["fault"] == "link_dropout" and 150.0 <= fault["t"] < 153.0
    [end] = [e for e in events if e["kind"] == "fault_end"]
    assert 170.0 <= end["t"] < 174.0
    # Against the faults on the orchestrator's clock: a daemon event's `t_fly` (its own `t`
    # runs behind by its activation's latency x speed-up). A daemon's events before
    # activation have none: under load its telemetry may start late enough for a `dropout`
    # before the flight has begun.
    comp = [e for e in events if e.get("source") == "companion" and e.get("t_fly") is not None]
    assert any(e["kind"] == "dropout" and fault["t"] <= e["t_fly"] <= end["t"] for e in comp)
    # (the relay's blackout ends duration_s after `fault`'s t, whenever fly stamps `fault_end`)
    assert any(e["kind"] == "rejoin" and e["t_fly"] >= fault["t"] + fault["duration_s"]
               for e in comp)
    assert s["run"]["vehicles"]["uav1"]["relay_dropped"] > 0

    # during the dropout the aircraft turned for home (its link-loss failsafe), after it the
    # companion put it back in AUTO on its plan: the SITL's own status texts say so
    act = s["run"]["vehicles"]["uav1"]["activation_sim_s"]
    tr = read_tlog(run_dir / "uav1.tlog", "uav1")
    texts = [(t - act, x) for t, x in tr.texts]
    rtl = [t for t, x in texts if "Mode RTL" in x]
    assert rtl and fault["t"] < rtl[0] <= end["t"] + 2.0, texts
    assert any("Mode AUTO" in x and t > rtl[0] for t, x in texts)
    # ...and it finished the mission after the dropout: a visit after the link came back
    assert max(v["t"] for v in s["targets"].values()) > end["t"]

    if _companion_plans():  # the paper's Fig. 13: it finishes at target 3, around the areas
        check_quality(s)
        last = max(s["targets"].items(), key=lambda kv: kv[1]["t"])[0]
        assert last == "t3" and rc == 0, (s["targets"], out)

    # status --json during the run agreed with the tlog (position within 50 m, coordinator):
    # the position where the tlog has the aircraft when that fix reached the daemon (`fix_t`,
    # not the answer's `t`), on the tlog's clock (the daemon's starts when `activate` reached
    # it: `daemon_clock_offset_s` later). What is left is the autopilot-to-daemon latency.
    assert samples, out
    ne = mission.frame.to_local(tr.lat, tr.lon)
    t_m = tr.t_sim_s - act
    offset = daemon_clock_offset_s(events, "uav1")
    assert offset is not None
    for doc in samples:
        st = doc["vehicles"]["uav1"]
        assert doc["coordinator"] == "uav1" and st["active"] is True
        p = mission.frame.to_local(st["lat"], st["lon"])
        at = float(st["fix_t"]) + offset
        q = np.array([np.interp(at, t_m, ne[:, 0]), np.interp(at, t_m, ne[:, 1])])
        assert float(np.hypot(*(p - q))) < 50.0, (st["t"], st["fix_t"], offset, p, q)


@quality
@pytest.mark.parametrize("name", ["paper-fig11", "paper-fig12"])
def test_paper_scenario_quality_bars(tmp_path: Path, name: str) -> None:
    scen = SCENARIOS / f"{name}.toml"
    mission = parse_scenario(scen.read_bytes(), str(scen))
    run_dir = tmp_path / name
    rc, out, _ = run_fly(scen, run_dir, QUALITY_SPEEDUP)
    s = check_record(run_dir, mission)
    check_quality(s)
    assert rc == 0, out
    if name == "paper-fig12":
        popup = mission.target("t3")
        events = read_jsonl(run_dir / "events.jsonl")
        got = [e["t"] for e in events if e.get("source") == "companion"
               and e["kind"] == "allocation" and "t3" in str(e.get("tasks", "")).split(",")]
        # Auctioned at once: within the protocol's bound from the moment the coordinator took
        # the operator's AddTarget (a round in progress ends, then the auction's phase: the
        # bound test_market_protocol.py holds the harness to), and not before it appeared.
        cfg = market_config(QUALITY_SPEEDUP, FLY_LEASE_S, mission)
        added = [e["t"] for e in events if e["kind"] == "target_added"
                 and e.get("target") == "t3" and e.get("t") is not None]
        bound = min(added) + 4 * cfg.phase_limit_s + cfg.round_gap_s
        assert got and popup.appears_at_s <= min(got) <= bound, (got, added, bound)
        assert s["targets"]["t3"]["visited"]


def test_random_scenario_three_uavs_six_targets(tmp_path: Path) -> None:
    from bench.scenario_gen import random_scenario
    from ecops.scenario import dump_scenario

    doc = random_scenario(np.random.default_rng(7), 3, 6, n_nofly=2, n_threats=1,
                          name="random-3x6")
    # Every vehicle ends holding over home at its own altitude: 40 m apart keeps the 30 m bar.
    for i, v in enumerate(doc["vehicles"]):
        v["start"]["alt_m"] = doc["home"]["alt_m"] + 100.0 + 40.0 * i
    # Daemon faults the orchestrator plays: uav2 hangs for 15 s, uav3's daemon restarts.
    doc["events"] = [
        {"at_s": 40.0, "kind": "stop_companion", "vehicle": "uav2", "duration_s": 15.0},
        {"at_s": 50.0, "kind": "restart_companion", "vehicle": "uav3", "duration_s": 5.0},
    ]
    scen = tmp_path / "random.toml"
    scen.write_text(dump_scenario(doc))
    mission = parse_scenario(scen.read_bytes(), str(scen))
    run_dir = tmp_path / "random"
    rc, out, _ = run_fly(scen, run_dir, 8.0)
    assert rc in (0, 1), out
    s = check_record(run_dir, mission)
    assert len(s["vehicles"]) == 3
    events = read_jsonl(run_dir / "events.jsonl")
    faults = {(e["fault"], e["vehicle"], e["kind"]) for e in events
              if e["kind"] in ("fault", "fault_end")}
    assert faults == {("stop_companion", "uav2", "fault"), ("stop_companion", "uav2", "fault_end"),
                      ("restart_companion", "uav3", "fault"),
                      ("restart_companion", "uav3", "fault_end")}
    [back] = [e for e in events if e["kind"] == "rejoined"]
    assert back["vehicle"] == "uav3" and back["ok"] is True
    log3 = (run_dir / "logs" / "uav3-companion.log").read_text()
    assert log3.count("ecops-companion uav3 (team") == 2 and "Traceback" not in log3
    # while uav2 hung, the others saw it gone (its lease ran out) and back
    peers = [e for e in events if e["kind"] == "peer" and e.get("peer") == "uav2"
             and e["vehicle"] == "uav1"]
    assert [p["alive"] for p in peers if p["t"] is not None and p["t"] > 40.0][:2] == [False,
                                                                                     True]
    if _companion_plans():
        check_quality(s)
        assert rc == 0, out
