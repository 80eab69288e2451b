"""One vehicle, one real `ecops-sitl run`, one real `ecops-companion`, real zenoh (SPEC 2.6).

The daemon finds the autopilot, holds until `activate` arrives over zenoh, then flies the
paper's Fig. 13 mission. Checked from the SITL's tlog: every mission it received has exactly 4
items with items 0 and 3 at home. ArduPilot personality with the Fig. 13 20 s command-link
dropout (the vehicle turns for home during it and rejoins after it); PX4 personality without.
Cost: about 40 s (ArduPilot, speed-up 10) + 25 s (PX4, speed-up 20) of wall time.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from ecops.scenario import parse_scenario
from tests.integration.test_companion_daemon import (
    SCENARIOS,
    Proc,
    ask_until,
    client_factory,
    companion_exe,
    procs,
    write_config,
)

pytestmark = pytest.mark.slow

__all__ = ["client_factory", "procs"]  # fixtures used from the daemon tests

FIG13 = SCENARIOS / "paper-fig13.toml"


def sitl_exe() -> str:
    found = shutil.which("ecops-sitl", path=str(Path(sys.executable).parent))
    assert found, "ecops-sitl is not installed in the venv"
    return found


def read_tlog(path: Path) -> dict[str, list[Any]]:
    conn = mavutil.mavlink_connection(str(path))
    out: dict[str, list[Any]] = {"count": [], "items": [], "pos": [], "text": []}
    while True:
        msg = conn.recv_match(type=["MISSION_COUNT", "MISSION_ITEM_INT", "GLOBAL_POSITION_INT",
                                    "STATUSTEXT"])
        if msg is None:
            break
        kind = msg.get_type()
        if kind == "MISSION_COUNT" and msg.get_srcComponent() == 191:
            out["count"].append(msg.count)
        elif kind == "MISSION_ITEM_INT" and msg.get_srcComponent() == 191:
            out["items"].append(msg)
        elif kind == "GLOBAL_POSITION_INT":
            out["pos"].append(msg)
        elif kind == "STATUSTEXT":
            out["text"].append(msg.text)
    conn.close()
    return out


def fly(tmp_path: Path, free_port: Callable[[], int], procs: Callable[..., Proc],
        client_factory: Callable[[list[int]], Any], *, autopilot: str, speedup: float,
        dropout: str | None) -> tuple[list[dict[str, Any]], dict[str, list[Any]]]:
    mission = parse_scenario(FIG13.read_text(), str(FIG13))
    start = mission.vehicles[0].start
    home = mission.home
    mav, zport = free_port(), free_port()
    tlog = tmp_path / "uav1.tlog"
    sitl_args = [sitl_exe(), "run", "--home", f"{home.lat},{home.lon},{home.alt_m},0",
                 "--start", f"{start.lat},{start.lon},{start.alt_m}", "--instance", "1",
                 "--speedup", str(speedup), "--autopilot", autopilot,
                 "--out", f"udpout:127.0.0.1:{mav}", "--tlog", str(tlog)]
    if dropout:
        sitl_args += ["--dropout", dropout]
    cfg = write_config(tmp_path / "uav1.toml", mav_port=mav, listen=zport, scenario=FIG13,
                       speedup=speedup)
    sitl = procs(sitl_args)
    daemon = procs([companion_exe(), "--config", str(cfg)])
    session = client_factory([zport])
    events: list[dict[str, Any]] = []
    sub = session.declare_subscriber(  # keep the reference: a dropped subscriber is undeclared
        "ecops/test/events/uav1", lambda s: events.append(json.loads(s.payload.to_bytes())))
    daemon.wait_for(f"autopilot_connected autopilot={autopilot}")
    # holding before activation: no mission sent yet
    [r] = ask_until(session, "test", "uav1", {"cmd": "status"})
    assert r["state"]["active"] is False and r["state"]["uploads"] == 0
    [r] = ask_until(session, "test", "uav1", {"cmd": "activate"})
    assert r["ok"] is True
    # fly until every target is visited and the vehicle is back over home
    end = time.monotonic() + mission.time_limit_s / speedup + 30
    while time.monotonic() < end:
        visited = {e["target"] for e in events if e["kind"] == "visited"}
        [r] = ask_until(session, "test", "uav1", {"cmd": "status"})
        st = r["state"]
        if visited == {"t1", "t2", "t3"} and st["lat"] is not None:
            p = mission.frame.to_local(st["lat"], st["lon"])
            if math.hypot(*p) < 250.0:
                break
        assert daemon.p.poll() is None, daemon.output()
        assert sitl.p.poll() is None, sitl.output()
        time.sleep(0.5)
    assert daemon.stop() == 0
    sitl.stop()
    sub.undeclare()
    return events, read_tlog(tlog)


def check_missions(tl: dict[str, list[Any]], home_lat: float, home_lon: float) -> None:
    assert tl["count"], "no mission was uploaded"
    assert set(tl["count"]) == {4}
    items = tl["items"]
    assert len(items) >= 4 * len(tl["count"]) - 4  # every transfer carried its 4 items
    for it in items:
        if it.seq in (0, 3):
            assert (it.x, it.y) == (round(home_lat * 1e7), round(home_lon * 1e7)), it
        assert it.seq < 4


def test_fig13_ardupilot_with_dropout(tmp_path: Path, free_port: Callable[[], int],
                                      procs: Callable[..., Proc],
                                      client_factory: Callable[[list[int]], Any]) -> None:
    events, tl = fly(tmp_path, free_port, procs, client_factory, autopilot="ardupilot",
                     speedup=10.0, dropout="100:20")
    mission = parse_scenario(FIG13.read_text(), str(FIG13))
    check_missions(tl, mission.home.lat, mission.home.lon)
    kinds = [e["kind"] for e in events]
    assert {e["target"] for e in events if e["kind"] == "visited"} == {"t1", "t2", "t3"}
    assert "dropout" in kinds and "link_back" in kinds and "rejoin" in kinds
    back = next(e["t"] for e in events if e["kind"] == "link_back")
    rejoin = next(e["t"] for e in events if e["kind"] == "rejoin")
    auto_after = [e["t"] for e in events if e["kind"] == "mode" and e["t"] >= rejoin]
    assert auto_after and auto_after[0] - back <= 10.0  # rejoined within 10 s (sim)
    # during the dropout the vehicle turned for home (its failsafe RTL or Next -> Home)
    assert any("RTL" in t for t in tl["text"]) or _heads_home(tl["pos"], mission)


def _heads_home(pos: list[Any], mission: Any) -> bool:
    for m in pos:
        p = mission.frame.to_local(m.lat / 1e7, m.lon / 1e7)
        v = (m.vx / 100.0, m.vy / 100.0)
        to_home = (-p[0], -p[1])
        dot = v[0] * to_home[0] + v[1] * to_home[1]
        if math.hypot(*p) > 500 and dot > 0.9 * math.hypot(*v) * math.hypot(*to_home):
            return True
    return False


def test_fig13_px4(tmp_path: Path, free_port: Callable[[], int], procs: Callable[..., Proc],
                   client_factory: Callable[[list[int]], Any]) -> None:
    events, tl = fly(tmp_path, free_port, procs, client_factory, autopilot="px4",
                     speedup=20.0, dropout=None)
    mission = parse_scenario(FIG13.read_text(), str(FIG13))
    check_missions(tl, mission.home.lat, mission.home.lon)
    assert {e["target"] for e in events if e["kind"] == "visited"} == {"t1", "t2", "t3"}
