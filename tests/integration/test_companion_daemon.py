"""The real `ecops-companion` process: config errors, systemd notify, zenoh commands, SIGTERM.

No autopilot here (the SITL tests fly); these check the daemon's shape. Cost: about 15 s.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.config import ZenohConfig
from companion.network import ask, open_client, subscribe
from companion.state import PLAUSIBLE_UNIX_S

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"


def companion_exe() -> str:
    found = shutil.which("ecops-companion", path=str(Path(sys.executable).parent))
    assert found, "ecops-companion is not installed in the venv"
    return found


def write_config(path: Path, *, vehicle: str = "uav1", team: str = "test", mav_port: int,
                 listen: int, connect: list[int] = (), scenario: Path | None = None,
                 speedup: float = 10.0, system_id: int = 1, extra: str = "") -> Path:
    lines = [
        "[vehicle]", f'id = "{vehicle}"', f'team = "{team}"',
        *([f'scenario = "{scenario}"'] if scenario else []),
        "[mavlink]", f'url = "udpin://127.0.0.1:{mav_port}"', f"system_id = {system_id}",
        "connect_timeout_s = 2",
        "[zenoh]", f'listen = ["tcp/127.0.0.1:{listen}"]',
        "connect = [" + ", ".join(f'"tcp/127.0.0.1:{p}"' for p in connect) + "]",
        "lease_s = 1.0",
        "[security]", "authenticate = false",  # these tests are about other things
        "[runtime]", f"speedup = {speedup}", f'state_dir = "{path.parent}"',
        extra,
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


class Proc:
    """A child process whose stdout is collected in a thread (so it never blocks)."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        self.lines: list[str] = []
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, env={**os.environ, **(env or {})})
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, needle: str, timeout_s: float = 30.0) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for line in list(self.lines):
                if needle in line:
                    return line
            if self.p.poll() is not None and not any(needle in x for x in self.lines):
                break
            time.sleep(0.05)
        raise AssertionError(f"{needle!r} not seen; output:\n{self.output()}")

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
                raise AssertionError(f"no exit on SIGTERM; output:\n{self.output()}") from None
        self._t.join(5)
        return int(self.p.returncode)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


@pytest.fixture
def procs() -> Iterator[Callable[..., Proc]]:
    started: list[Proc] = []

    def start(args: list[str], env: dict[str, str] | None = None) -> Proc:
        proc = Proc(args, env)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.p.poll() is not None:
            continue
        with_stop = proc.p
        if with_stop.poll() is None:
            os.kill(with_stop.pid, signal.SIGCONT)
        proc.kill()


@pytest.fixture
def client_factory() -> Iterator[Callable[[list[int]], Any]]:
    sessions: list[Any] = []

    def make(ports: list[int]) -> Any:
        s = open_client(ZenohConfig(connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports),
                                    lease_s=1.0))
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        s.close()


def ask_until(session: Any, team: str, vehicle: str, body: dict[str, Any],
              expect: int = 1, timeout_s: float = 20.0) -> list[dict[str, Any]]:
    end = time.monotonic() + timeout_s
    while True:
        replies = ask(session, team, vehicle, body, timeout_s=2.0)
        if len(replies) >= expect or time.monotonic() > end:
            return replies
        time.sleep(0.2)


def test_bad_config_exits_78_naming_the_key(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[vehicle]\nid = "uav1"\nteam = "t"\n[mavlink]\nurl = "udp://:5"\n'
                   "system_id = 1\n")
    proc = subprocess.run([companion_exe(), "--config", str(cfg)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 78
    assert "mavlink.url = 'udp://:5'" in proc.stderr and str(cfg) in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1


def test_bad_mission_file_exits_78(tmp_path: Path) -> None:
    bad = tmp_path / "mission.toml"
    bad.write_text('name = "x"\n')
    cfg = tmp_path / "uav1.toml"
    cfg.write_text(f'[vehicle]\nid = "uav1"\nteam = "t"\nscenario = "{bad}"\n[mavlink]\n'
                   'url = "udpin://0.0.0.0:5"\nsystem_id = 1\n')
    proc = subprocess.run([companion_exe(), "--config", str(cfg)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 78, proc.stderr
    assert str(bad) in proc.stderr and "Traceback" not in proc.stderr


def test_check_validates_and_exits_zero(tmp_path: Path, free_port: Callable[[], int]) -> None:
    cfg = write_config(tmp_path / "uav1.toml", mav_port=free_port(), listen=free_port(),
                       scenario=SCENARIOS / "paper-fig13.toml")
    proc = subprocess.run([companion_exe(), "--config", str(cfg), "--check"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_notify_commands_and_sigterm(tmp_path: Path, free_port: Callable[[], int],
                                     procs: Callable[..., Proc],
                                     client_factory: Callable[[list[int]], Any]) -> None:
    zport = free_port()
    cfg = write_config(tmp_path / "uav1.toml", mav_port=free_port(), listen=zport)
    sock_path = tmp_path / "notify.sock"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(sock_path))
    notify.settimeout(20.0)
    try:
        daemon = procs([companion_exe(), "--config", str(cfg)],
                       {"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "1000000"})
        assert notify.recv(4096).decode().startswith("READY=1")
        session = client_factory([zport])
        events: list[dict[str, Any]] = []
        sub = subscribe(session, "test", "events", lambda v, b: events.append(json.loads(b)))

        replies = ask_until(session, "test", "uav1", {"cmd": "ping"})
        assert replies == [{"vehicle": "uav1", "cmd": "ping", "ok": True}]
        # no mission yet: activation is refused, and says why
        [r] = ask(session, "test", "*", {"cmd": "activate"})
        assert r["ok"] is False and "no mission" in r["error"]
        # the ground station loads the mission over zenoh, then activates
        text = (SCENARIOS / "paper-fig13.toml").read_text()
        [r] = ask(session, "test", "uav1", {"cmd": "mission_load", "scenario": text})
        assert r["ok"] is True and r["mission"] == "paper-fig13"
        [r] = ask(session, "test", "uav1", {"cmd": "mission_load", "scenario": "name = 1"})
        assert r["ok"] is False and "name" in r["error"]
        [r] = ask(session, "test", "uav1", {"cmd": "activate"})
        assert r["ok"] is True
        # the market (this vehicle's coordinator agent, elected alone) allocates every target
        end = time.monotonic() + 20
        while True:
            [r] = ask(session, "test", "uav1", {"cmd": "status"})
            state = r["state"]
            if state["tasks"] == ["t1", "t2", "t3"] or time.monotonic() > end:
                break
            time.sleep(0.2)
        assert state["active"] is True and state["mission"] == "paper-fig13"
        assert state["link"] == "down" and state["tasks"] == ["t1", "t2", "t3"]
        assert state["coordinator"] == "uav1" and state["is_coordinator"] is True
        # the state directory: incarnation bumped at start, the loaded mission kept (atomically:
        # no temporary file left behind)
        # (counted up from the wall clock's seconds, so a wiped directory does not go back)
        incarnation = int((tmp_path / "incarnation").read_text().strip())
        assert incarnation == state["incarnation"] >= PLAUSIBLE_UNIX_S
        assert (tmp_path / "mission.toml").read_text() == text
        assert not list(tmp_path.glob(".*.tmp"))
        [r] = ask(session, "test", "uav1", {"cmd": "target_add", "id": "t9", "lat": 37.75,
                                            "lon": -92.14, "reward": 50})
        assert r["ok"] is True
        [r] = ask(session, "test", "uav1", {"cmd": "target_add", "id": "t9"})
        assert r["ok"] is False and "bad target" in r["error"]
        [r] = ask(session, "test", "uav1", {"cmd": "warp"})
        assert r["ok"] is False and "unknown command" in r["error"]
        # state is also a queryable of its own
        replies = list(session.get("test/none"))  # nothing there: no reply, no hang
        assert replies == []
        got = [json.loads(x.ok.payload.to_bytes()) for x in session.get("ecops/test/state/*")]
        assert got and got[0]["vehicle"] == "uav1"
        # the main loop pets the watchdog
        seen = set()
        for _ in range(20):
            seen.add(notify.recv(4096).decode())
            if "WATCHDOG=1" in seen:
                break
        assert "WATCHDOG=1" in seen
        deadline = time.monotonic() + 5
        while not any(e["kind"] == "activated" for e in events) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any(e["kind"] == "activated" and e["vehicle"] == "uav1" for e in events)
        sub.undeclare()

        t0 = time.monotonic()
        assert daemon.stop() == 0
        print(f"SIGTERM -> exit in {time.monotonic() - t0:.2f} s")
        while True:
            msg = notify.recv(4096).decode()
            if "STOPPING=1" in msg:
                break
        out = daemon.output()
        assert "zenoh session closed" in out and "Traceback" not in out
    finally:
        notify.close()


def test_two_daemons_see_each_other_come_and_go(tmp_path: Path, free_port: Callable[[], int],
                                                procs: Callable[..., Proc]) -> None:
    z1, z2 = free_port(), free_port()
    mission = SCENARIOS / "paper-fig11.toml"
    c1 = write_config(tmp_path / "uav1.toml", vehicle="uav1", mav_port=free_port(), listen=z1,
                      scenario=mission)
    c2 = write_config(tmp_path / "uav2.toml", vehicle="uav2", mav_port=free_port(), listen=z2,
                      connect=[z1], scenario=mission, system_id=2)
    d1 = procs([companion_exe(), "--config", str(c1)])
    d2 = procs([companion_exe(), "--config", str(c2)])
    d1.wait_for("peer peer=uav2 alive=True")
    d2.wait_for("peer peer=uav1 alive=True")
    # a silent peer (SIGSTOP: hung, radio loss) is seen gone after its lease (1 s here)
    os.kill(d2.p.pid, signal.SIGSTOP)
    d1.wait_for("peer peer=uav2 alive=False")
    os.kill(d2.p.pid, signal.SIGCONT)
    assert d2.stop() == 0
    assert d1.stop() == 0
