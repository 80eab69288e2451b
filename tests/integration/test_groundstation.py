"""`groundstation` against real `ecops-companion` daemons over real zenoh (no autopilot needed).

Every command runs as its own process, the way an operator runs it. Checked: exit codes, the
one-line errors, and that a refused command changed nothing on any vehicle (the daemons' own
answers to `status` say so). Cost: about 30 s.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.integration.test_companion_daemon import (
    SCENARIOS,
    Proc,
    companion_exe,
    procs,
    write_config,
)

pytestmark = pytest.mark.slow

__all__ = ["procs"]

FIG11 = SCENARIOS / "paper-fig11.toml"
FIG13 = SCENARIOS / "paper-fig13.toml"
TEAM = "gs"


def gs(port: int, *args: str, timeout_s: float = 3.0) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "groundstation.cli", *args, "--team", TEAM,
           "--connect", f"tcp/127.0.0.1:{port}", "--timeout", str(timeout_s), "--lease-s", "1"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def one_line(p: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in p.stderr, p.stderr
    assert p.stderr.count("\n") == 1, p.stderr
    return p.stderr


def status(port: int) -> dict[str, Any]:
    p = gs(port, "status", "--json")
    assert p.returncode == 0, p.stderr
    doc: dict[str, Any] = json.loads(p.stdout)
    return doc


def start_team(tmp_path: Path, free_port: Callable[[], int], procs: Callable[..., Proc]
               ) -> tuple[int, list[Proc]]:
    z1, z2 = free_port(), free_port()
    c1 = write_config(tmp_path / "uav1.toml", vehicle="uav1", team=TEAM, mav_port=free_port(),
                      listen=z1)
    c2 = write_config(tmp_path / "uav2.toml", vehicle="uav2", team=TEAM, mav_port=free_port(),
                      listen=z2, connect=[z1], system_id=2)
    d1 = procs([companion_exe(), "--config", str(c1)])
    d2 = procs([companion_exe(), "--config", str(c2)])
    d1.wait_for("peer peer=uav2 alive=True")
    d2.wait_for("peer peer=uav1 alive=True")
    return z1, [d1, d2]


def test_operator_session(tmp_path: Path, free_port: Callable[[], int],
                          procs: Callable[..., Proc]) -> None:
    port, (d1, d2) = start_team(tmp_path, free_port, procs)

    doc = status(port)
    assert set(doc["vehicles"]) == {"uav1", "uav2"} and doc["missing"] == []
    assert all(v["mission"] is None for v in doc["vehicles"].values())

    p = gs(port, "status", "--vehicles", "uav1,uav3", timeout_s=1.5)
    assert p.returncode == 1 and "uav3" in one_line(p)

    # a scenario that does not fit the team is refused before anything is sent
    p = gs(port, "mission", "load", str(FIG13))
    assert p.returncode == 2 and "uav2" in one_line(p) and "nothing was changed" in p.stderr
    assert all(v["mission"] is None for v in status(port)["vehicles"].values())
    bad = tmp_path / "bad.toml"
    bad.write_text(FIG11.read_text().replace("visit_radius_m = 50.0", "visit_radius_m = -5"))
    p = gs(port, "mission", "load", str(bad))
    assert p.returncode == 2 and "visit_radius_m" in one_line(p) and str(bad) in p.stderr

    p = gs(port, "mission", "load", str(FIG11))
    assert p.returncode == 0, p.stderr
    assert "paper-fig11 loaded on uav1, uav2" in p.stdout
    assert {v["mission"] for v in status(port)["vehicles"].values()} == {"paper-fig11"}

    # activation needs every vehicle: a silent one (SIGSTOP: hung, radio loss) is named and
    # the others are not activated either
    os.kill(d2.p.pid, signal.SIGSTOP)
    try:
        p = gs(port, "activate", "--vehicles", "uav1,uav2", timeout_s=1.5)
    finally:
        os.kill(d2.p.pid, signal.SIGCONT)
    assert p.returncode == 1 and "uav2" in one_line(p) and "nothing was changed" in p.stderr
    p = gs(port, "activate", "--vehicles", "uav1,uav2,uav3", "--scenario", str(FIG11))
    assert p.returncode == 2 and "uav3" in one_line(p)
    assert not any(v["active"] for v in status(port)["vehicles"].values())

    # pop-up targets: bad input is refused locally with one line and exit 2
    for args, needle in [
        (["--lat", "95", "--lon", "-92.14"], "latitude"),
        (["--lat", "37.75", "--lon", "east"], "--lon"),
        (["--lat", "37.70", "--lon", "-92.14", "--scenario", str(FIG11)], "outside the field"),
        (["--lat", "37.75", "--lon", "-92.14", "--window", "50,10"], "--window"),
    ]:
        p = gs(port, "target", "add", "--id", "t9", *args)
        assert p.returncode == 2 and needle in one_line(p), (args, p.stderr)
    p = gs(port, "target", "add", "--id", "bad id", "--lat", "37.75", "--lon", "-92.14")
    assert p.returncode == 2 and "bad id" in one_line(p)
    p = gs(port, "target", "add", "--id", "t9", "--lat", "37.7520", "--lon", "-92.1400",
           "--reward", "50", "--scenario", str(FIG11))
    assert p.returncode == 0, p.stderr
    assert "target t9 added on uav1, uav2" in p.stdout
    p = gs(port, "target", "add", "--id", "t9", "--lat", "37.7520", "--lon", "-92.1400")
    assert p.returncode == 0 and "already known" in p.stdout

    p = gs(port, "activate")
    assert p.returncode == 0, p.stderr
    assert "uav1, uav2 acknowledged" in p.stdout
    doc = status(port)
    assert all(v["active"] for v in doc["vehicles"].values())
    assert doc["coordinator"] in {"uav1", "uav2"}

    # once flying, another mission is refused on every vehicle
    p = gs(port, "mission", "load", str(FIG11))
    assert p.returncode == 1 and "already flying" in one_line(p)

    p = gs(port, "status")
    assert p.returncode == 0
    assert "uav1" in p.stdout and "uav2" in p.stdout and "coordinator" in p.stdout

    # watch: the live table and a map picture, for a few seconds
    pic = tmp_path / "map.png"
    p = gs(port, "watch", "--scenario", str(FIG11), "--map", str(pic), "--duration", "3",
           "--interval", "0.5", "--map-every", "1")
    assert p.returncode == 0, p.stderr
    assert "uav1" in p.stdout and pic.read_bytes()[:4] == b"\x89PNG"
    p = gs(port, "watch", "--map", str(pic))
    assert p.returncode == 2 and "--scenario" in one_line(p)

    assert d1.stop() == 0 and d2.stop() == 0


def test_unreachable_team_and_bad_endpoint(free_port: Callable[[], int]) -> None:
    port = free_port()
    p = gs(port, "status", timeout_s=1.0)
    assert p.returncode == 2 and "unreachable" in one_line(p)
    p = gs(port, "activate", timeout_s=1.0)
    assert p.returncode == 2 and "unreachable" in one_line(p)
    p = subprocess.run([sys.executable, "-m", "groundstation.cli", "status", "--connect",
                        "localhost:7447"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--connect" in one_line(p)
    p = subprocess.run([sys.executable, "-m", "groundstation.cli", "mission", "load",
                        "/nonexistent.toml"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "/nonexistent.toml" in one_line(p)
    p = subprocess.run([sys.executable, "-m", "groundstation.cli", "frobnicate"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and one_line(p)
