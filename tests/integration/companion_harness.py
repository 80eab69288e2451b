"""Fly a scenario with real processes: one `ecops-sitl run` + one `ecops-companion` per vehicle.

Real MAVLink between each daemon (MAVSDK) and its SITL, real zenoh between the daemons and the
test's client session (which plays the ground station: `activate` over the cmd queryable).
Results are judged from what the processes recorded: the SITLs' tlogs (sim-time stamps) and
the daemons' zenoh events (mission time), never from the wall clock.

Also a command line, for the figures in docs/companion.md:

    python -m tests.integration.companion_harness scenarios/paper-fig13.toml \
        --autopilot px4 --speedup 10 --dropout uav1=200:20
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from companion.config import ZenohConfig
from companion.network import ask, open_client
from ecops.mission import Mission
from ecops.scenario import parse_scenario
from groundstation.readiness import judge
from testbed.children import free_ports

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"
TEAM = "test"


def exe(name: str) -> str:
    path = Path(sys.executable).parent / name
    assert path.exists(), f"{name} is not installed in the venv"
    return str(path)


class Proc:
    """A child process whose stdout is collected in a thread (so it never blocks)."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None,
                 log: Path | None = None) -> None:
        self.lines: list[str] = []
        self.args = args
        self._log = log.open("w") if log is not None else None
        self.started = time.monotonic()
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, env={**os.environ, **(env or {})})
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))
            if self._log is not None:
                self._log.write(line)
                self._log.flush()

    def cpu_s(self) -> float:
        """CPU seconds (user + system) the process has used so far (Linux /proc)."""
        try:
            fields = Path(f"/proc/{self.p.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return math.nan
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def output(self, last: int | None = None) -> str:
        lines = self.lines if last is None else self.lines[-last:]
        return "\n".join(lines)

    def wait_for(self, needle: str, timeout_s: float = 60.0) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for line in list(self.lines):
                if needle in line:
                    return line
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{needle!r} not seen; output:\n{self.output(80)}")

    def stop(self, timeout_s: float = 10.0) -> tuple[int, float]:
        """SIGTERM; returns (exit code, seconds it took)."""
        t0 = time.monotonic()
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
                raise AssertionError(f"no exit on SIGTERM; output:\n{self.output(80)}") from None
        took = time.monotonic() - t0
        self._t.join(5)
        if self._log is not None:
            self._log.close()
            self._log = None
        return int(self.p.returncode), took

    def kill(self) -> None:
        if self.p.poll() is None:
            with suppress(ProcessLookupError):
                os.kill(self.p.pid, signal.SIGCONT)
            self.p.kill()
            self.p.wait()


def write_config(path: Path, *, vehicle: str, mav_port: int, listen: int,
                 connect: Sequence[int], scenario: Path | None, speedup: float,
                 system_id: int, extra: str = "") -> Path:
    lines = [
        "[vehicle]", f'id = "{vehicle}"', f'team = "{TEAM}"',
        *([f'scenario = "{scenario}"'] if scenario else []),
        "[mavlink]", f'url = "udpin://127.0.0.1:{mav_port}"', f"system_id = {system_id}",
        "connect_timeout_s = 5",
        "[zenoh]", f'listen = ["tcp/127.0.0.1:{listen}"]',
        "connect = [" + ", ".join(f'"tcp/127.0.0.1:{p}"' for p in connect) + "]",
        "lease_s = 1.0",
        "[security]", "authenticate = false",  # these tests are about other things
        "[runtime]", f"speedup = {speedup}", f'state_dir = "{path.parent / vehicle}"',
        extra,
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class Tlog:
    counts: list[int] = field(default_factory=list)  # MISSION_COUNT from the companion
    items: list[Any] = field(default_factory=list)  # MISSION_ITEM_INT from the companion
    track: list[tuple[float, float, float]] = field(default_factory=list)  # (t_s, north, east)
    texts: list[tuple[float, str]] = field(default_factory=list)
    modes: list[tuple[float, int]] = field(default_factory=list)  # (t_s, custom_mode)


def read_tlog(path: Path, mission: Mission, sysid: int) -> Tlog:
    conn = mavutil.mavlink_connection(str(path))
    out = Tlog()
    t0: float | None = None
    last_mode: int | None = None
    while True:
        msg = conn.recv_match(type=["MISSION_COUNT", "MISSION_ITEM_INT", "GLOBAL_POSITION_INT",
                                    "STATUSTEXT", "HEARTBEAT"])
        if msg is None:
            break
        if t0 is None:
            t0 = float(msg._timestamp)
        t = float(msg._timestamp) - t0  # sim seconds since the SITL started
        kind = msg.get_type()
        comp = msg.get_srcComponent()
        if kind == "MISSION_COUNT" and comp == 191:
            out.counts.append(msg.count)
        elif kind == "MISSION_ITEM_INT" and comp == 191:
            out.items.append(msg)
        elif kind == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == sysid:
            p = mission.frame.to_local(msg.lat / 1e7, msg.lon / 1e7)
            out.track.append((t, float(p[0]), float(p[1])))
        elif kind == "STATUSTEXT":
            out.texts.append((t, msg.text))
        elif (kind == "HEARTBEAT" and msg.get_srcSystem() == sysid and comp == 1
              and msg.custom_mode != last_mode):
            last_mode = msg.custom_mode
            out.modes.append((t, int(msg.custom_mode)))
    conn.close()
    return out


@dataclass
class Flight:
    mission: Mission
    events: list[dict[str, Any]]
    tlogs: dict[str, Tlog]
    daemon_out: dict[str, str]
    stop_s: dict[str, float]
    exit_codes: dict[str, int]
    states: dict[str, dict[str, Any]]
    cpu: dict[str, tuple[float, float]] = field(default_factory=dict)  # (cpu s, wall s)
    plans: list[dict[str, Any]] = field(default_factory=list)  # as published on zenoh
    before: dict[str, dict[str, Any]] = field(default_factory=dict)  # states before activation

    def of(self, kind: str, vehicle: str | None = None) -> list[dict[str, Any]]:
        return [e for e in self.events if e["kind"] == kind
                and (vehicle is None or e["vehicle"] == vehicle)]

    def visits(self) -> dict[str, list[str]]:
        """target -> vehicles that reported visiting it."""
        out: dict[str, list[str]] = {}
        for e in self.of("visited"):
            out.setdefault(e["target"], []).append(e["vehicle"])
        return out

    def min_dist_m(self, vehicle: str, north: float, east: float) -> float:
        return min(math.hypot(n - north, e - east) for _, n, e in self.tlogs[vehicle].track)


@contextmanager
def processes() -> Iterator[Callable[..., Proc]]:
    started: list[Proc] = []

    def start(args: list[str], env: dict[str, str] | None = None,
              log: Path | None = None) -> Proc:
        p = Proc(args, env, log)
        started.append(p)
        return p

    try:
        yield start
    finally:
        for p in started:
            p.kill()


def fly(scenario: Path, workdir: Path, *, autopilot: str = "ardupilot", speedup: float = 10.0,
        dropouts: dict[str, str] | None = None, vehicles: Sequence[str] | None = None,
        max_sim_s: float | None = None, home_radius_m: float = 250.0,
        progress: Callable[[str], None] | None = None) -> Flight:
    """Start everything, activate, fly until every target is visited and every vehicle is
    back near home (or `max_sim_s` of mission time), stop everything, read the records."""
    scenario = scenario.resolve()
    mission = parse_scenario(scenario.read_text(), str(scenario))
    ids = list(vehicles or [v.id for v in mission.vehicles])
    specs = {v.id: v for v in mission.vehicles}
    ports = free_ports(2 * len(ids))
    mav = dict(zip(ids, ports[: len(ids)], strict=True))
    zen = dict(zip(ids, ports[len(ids):], strict=True))
    home = mission.home
    limit = max_sim_s if max_sim_s is not None else mission.time_limit_s
    events: list[dict[str, Any]] = []
    plans: list[dict[str, Any]] = []
    lock = threading.Lock()
    say = progress or (lambda _m: None)

    with processes() as start:
        sitls: dict[str, Proc] = {}
        daemons: dict[str, Proc] = {}
        for i, vid in enumerate(ids):
            spec = specs[vid]
            sysid = spec.index + 1
            args = [exe("ecops-sitl"), "run", "--home", f"{home.lat},{home.lon},{home.alt_m},0",
                    "--start", f"{spec.start.lat},{spec.start.lon},"
                    f"{spec.start.alt_m - home.alt_m}",
                    "--instance", str(sysid), "--speedup", str(speedup),
                    "--autopilot", autopilot, "--cruise-speed", str(spec.cruise_speed_mps),
                    "--out", f"udpout:127.0.0.1:{mav[vid]}",
                    "--tlog", str(workdir / f"{vid}.tlog"), "--log-level", "WARNING"]
            if dropouts and vid in dropouts:
                args += ["--dropout", dropouts[vid]]
            sitls[vid] = start(args, log=workdir / f"{vid}.sitl.log")
            cfg = write_config(workdir / f"{vid}.toml", vehicle=vid, mav_port=mav[vid],
                               listen=zen[vid], connect=[zen[v] for v in ids[:i]],
                               scenario=scenario, speedup=speedup, system_id=sysid)
            daemons[vid] = start([exe("ecops-companion"), "--config", str(cfg)],
                                 log=workdir / f"{vid}.companion.log")
        session = open_client(ZenohConfig(
            connect=tuple(f"tcp/127.0.0.1:{zen[v]}" for v in ids), lease_s=1.0))
        states: dict[str, dict[str, Any]] = {}
        try:
            def on_event(sample: Any) -> None:
                e = json.loads(bytes(sample.payload.to_bytes()))
                with lock:
                    events.append(e)

            def on_plan(sample: Any) -> None:
                p = json.loads(bytes(sample.payload.to_bytes()))
                if p.get("phase") == "online":
                    with lock:
                        plans.append(p)

            sub = session.declare_subscriber(f"ecops/{TEAM}/events/*", on_event)
            plan_sub = session.declare_subscriber(f"ecops/{TEAM}/plan/*", on_plan)
            for vid in ids:
                daemons[vid].wait_for(f"autopilot_connected autopilot={autopilot}", 90.0)
            say("autopilots connected")
            for vid in ids:  # holding before activation: nothing uploaded yet
                [r] = _ask_until(session, vid, {"cmd": "status"})
                assert r["state"]["active"] is False and r["state"]["uploads"] == 0, r
            # The operator activates a formed team: every daemon sees the others and follows
            # the same coordinator (one activated earlier would hold its initial auction alone).
            before = _wait_team(session, ids)
            say(f"team formed: { {v: s['tasks'] for v, s in before.items()} }")
            replies = _ask_until(session, "*", {"cmd": "activate"}, expect=len(ids))
            assert sorted(r["vehicle"] for r in replies) == sorted(ids), replies
            assert all(r["ok"] for r in replies), replies
            say("activated")
            targets = {t.id for t in mission.targets}
            while True:
                for vid in ids:
                    rs = ask(session, TEAM, vid, {"cmd": "status"}, timeout_s=5.0)
                    if rs:
                        states[vid] = rs[0]["state"]
                for vid in ids:
                    for proc in (daemons[vid], sitls[vid]):
                        assert proc.p.poll() is None, f"{proc.args[0]} died:\n{proc.output(60)}"
                with lock:
                    visited = {e["target"] for e in events if e["kind"] == "visited"}
                ts = [s["t"] for s in states.values() if s.get("t") is not None]
                home_now = len(states) == len(ids) and all(
                    s.get("lat") is not None and math.hypot(
                        *mission.frame.to_local(s["lat"], s["lon"])) < home_radius_m
                    for s in states.values())
                if visited >= targets and home_now:
                    break
                if ts and min(ts) > limit:
                    break
                say(f"t={min(ts) if ts else None} visited={sorted(visited)}")
                time.sleep(1.0)
            sub.undeclare()
            plan_sub.undeclare()
        finally:
            session.close()
        codes: dict[str, int] = {}
        took: dict[str, float] = {}
        outs: dict[str, str] = {}
        cpu = {vid: (daemons[vid].cpu_s(), time.monotonic() - daemons[vid].started)
               for vid in ids}
        for vid in ids:
            codes[vid], took[vid] = daemons[vid].stop()
            outs[vid] = daemons[vid].output()
        for vid in ids:
            sitls[vid].stop(15.0)
    tlogs = {vid: read_tlog(workdir / f"{vid}.tlog", mission, specs[vid].index + 1)
             for vid in ids}
    return Flight(mission, events, tlogs, outs, took, codes, states, cpu, plans, before)


def _wait_team(session: Any, ids: Sequence[str],
               timeout_s: float = 60.0) -> dict[str, dict[str, Any]]:
    """Wait as `groundstation activate` does (`groundstation.readiness`): formed, and the
    market converged (or still trading after `timeout_s`)."""
    end = time.monotonic() + timeout_s
    states: dict[str, Any] = {}
    while True:
        for vid in ids:
            rs = ask(session, TEAM, vid, {"cmd": "status"}, timeout_s=5.0)
            if rs:
                states[vid] = rs[0]["state"]
        verdict = judge(states, ids)
        if verdict.ready or (verdict.formed and time.monotonic() > end):
            return states
        if time.monotonic() > end:
            raise AssertionError(f"the team did not form: {verdict.summary()}: {states}")
        time.sleep(0.3)


def _ask_until(session: Any, vehicle: str, body: dict[str, Any], expect: int = 1,
               timeout_s: float = 60.0) -> list[dict[str, Any]]:
    end = time.monotonic() + timeout_s
    while True:
        replies = ask(session, TEAM, vehicle, body, timeout_s=5.0)
        if len(replies) >= expect or time.monotonic() > end:
            return replies
        time.sleep(0.3)


def with_windows(scenario: Path, workdir: Path,
                 windows: dict[str, tuple[float, float]]) -> Path:
    """A copy of `scenario` in `workdir` where targets get time windows (`windows`: target id,
    or "*" for every target without one, -> (start, end) s): time-dependent task weights
    (SPEC 2.4), which make visiting the targets in parallel worth more than one vehicle's
    cheaper tour of them all."""
    lines = scenario.read_text().splitlines()
    out: list[str] = []
    block: list[str] = []

    def flush() -> None:
        if block and block[0].strip().startswith("[[targets]]"):
            keys = {x.split("=")[0].strip(): x.split("=", 1)[1].strip().strip('"')
                    for x in block if "=" in x}
            w = windows.get(keys.get("id", ""), windows.get("*") if "window_s" not in keys
                            else None)
            if w is not None:
                block[:] = [x for x in block if x.split("=")[0].strip() != "window_s"]
                block.insert(1, f"window_s = [{w[0]}, {w[1]}]")
        out.extend(block)
        block.clear()

    for line in lines:
        if line.startswith("["):
            flush()
        block.append(line)
    flush()
    path = workdir / f"{scenario.stem}-windows.toml"
    path.write_text("\n".join(out) + "\n")
    return path


def check_missions(flight: Flight, vehicle: str) -> int:
    """Every mission the SITL got has 4 items, items 0 and 3 at home. Returns the count."""
    tl = flight.tlogs[vehicle]
    home = flight.mission.home
    assert tl.counts, f"{vehicle}: no mission was uploaded"
    assert set(tl.counts) == {4}, f"{vehicle}: mission sizes {sorted(set(tl.counts))}"
    home_xy = (round(home.lat * 1e7), round(home.lon * 1e7))
    for it in tl.items:
        assert it.seq < 4, it
        if it.seq in (0, 3):
            assert (it.x, it.y) == home_xy, it
    # every transfer carried its 4 items (the last one may be cut by the stop)
    assert len(tl.items) >= 4 * len(tl.counts) - 4
    return len(tl.counts)


def summary(flight: Flight) -> dict[str, Any]:
    out: dict[str, Any] = {"visits": {}, "vehicles": {}}
    for e in flight.of("visited"):
        out["visits"].setdefault(e["target"], []).append((e["vehicle"], e["t"]))
    for vid, tl in flight.tlogs.items():
        text = flight.daemon_out[vid]
        line = next((x for x in text.splitlines() if "summary:" in x), "")
        out["vehicles"][vid] = {
            "uploads": len(tl.counts), "sigterm_s": round(flight.stop_s[vid], 2),
            "exit": flight.exit_codes[vid], "summary": line.split("summary: ")[-1],
            "daemon_cpu_s": round(flight.cpu[vid][0], 1),
            "daemon_cores": round(flight.cpu[vid][0] / flight.cpu[vid][1], 2),
            "closest": {t.id: round(flight.min_dist_m(vid, *t.position_ne), 1)
                        for t in flight.mission.targets},
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="companion_harness")
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--autopilot", default="ardupilot", choices=["ardupilot", "px4"])
    ap.add_argument("--speedup", type=float, default=10.0)
    ap.add_argument("--dropout", action="append", default=[], metavar="VEHICLE=START:DUR")
    ap.add_argument("--out", type=Path, default=None, help="keep logs and tlogs here")
    ap.add_argument("--target-window", action="append", default=[], metavar="ID=START:END",
                    help="time window of a target (mission s); ID '*': every target without")
    ns = ap.parse_args(argv)
    drops = dict(d.split("=", 1) for d in ns.dropout)
    work = ns.out or Path(tempfile.mkdtemp(prefix="companion-run-"))
    work.mkdir(parents=True, exist_ok=True)
    scenario = ns.scenario
    if ns.target_window:
        windows: dict[str, tuple[float, float]] = {}
        for spec in ns.target_window:
            tid, span = spec.split("=", 1)
            lo, hi = (float(x) for x in span.split(":"))
            windows[tid] = (lo, hi)
        scenario = with_windows(scenario, work, windows)
    t0 = time.monotonic()
    flight = fly(scenario, work, autopilot=ns.autopilot, speedup=ns.speedup, dropouts=drops,
                 progress=lambda m: sys.stderr.write(f"[{time.monotonic() - t0:6.1f}] {m}\n"))
    with (work / "events.jsonl").open("w") as f:
        for e in flight.events:
            f.write(json.dumps(e) + "\n")
    with (work / "plans.jsonl").open("w") as f:
        for p in flight.plans:
            f.write(json.dumps(p) + "\n")
    res = summary(flight)
    res["wall_s"] = round(time.monotonic() - t0, 1)
    res["workdir"] = str(work)
    sys.stdout.write(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
