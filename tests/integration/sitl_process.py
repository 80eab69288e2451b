"""Helpers for SITL integration tests: start `ecops-sitl run`, read tlogs, talk raw MAVLink.

Import `mavutil` from here: MAVLINK20 must be set before pymavlink is first imported.
"""

from __future__ import annotations

import os
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

HOME_LAT, HOME_LON = 37.7405, -92.1402
HOME_ARG = f"{HOME_LAT},{HOME_LON},0,0"
M_PER_DEG_LAT = 111_000.0


def ll(north_m: float, east_m: float) -> tuple[int, int]:
    """Local offset from home -> (lat*1e7, lon*1e7); a flat-earth approximation is enough."""
    import math

    lat = HOME_LAT + north_m / M_PER_DEG_LAT
    lon = HOME_LON + east_m / (M_PER_DEG_LAT * math.cos(math.radians(HOME_LAT)))
    return round(lat * 1e7), round(lon * 1e7)


def ne(lat_e7: int, lon_e7: int) -> tuple[float, float]:
    import math

    return ((lat_e7 / 1e7 - HOME_LAT) * M_PER_DEG_LAT,
            (lon_e7 / 1e7 - HOME_LON) * M_PER_DEG_LAT * math.cos(math.radians(HOME_LAT)))


@dataclass
class Sitl:
    proc: subprocess.Popen[bytes]
    log: Path

    def output(self) -> str:
        return self.log.read_text(errors="replace")


@contextmanager
def run_sitl(tmp_path: Path, *args: str, name: str = "sitl") -> Iterator[Sitl]:
    """Start `ecops-sitl run ARGS`; stop it with SIGTERM and check it exits cleanly."""
    log = tmp_path / f"{name}.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sitl.cli", "run", "--home", HOME_ARG, *args],
            stdout=out, stderr=subprocess.STDOUT,
        )
    sitl = Sitl(proc, log)
    clean = False
    try:
        yield sitl
        clean = True
    finally:
        proc.terminate()
        try:
            rc = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            rc = None
        if clean:
            assert rc == 0, f"SITL did not exit cleanly on SIGTERM ({rc}):\n{sitl.output()}"
            assert "Traceback" not in sitl.output(), sitl.output()


def connect(port: int, sysid: int = 1, compid: int = 191) -> Any:
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid,
                                      source_component=compid)
    # A default socket buffer holds ~1 s of a speed-up-20 stream: a test process starved of
    # CPU for longer would lose messages, so ask for 4 MB (the kernel may cap it).
    conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    hb = conn.wait_heartbeat(timeout=20)
    assert hb is not None, "no heartbeat from the SITL"
    return conn


# Wall-clock ceiling for waits expressed in simulation seconds: only reached when the SITL
# is starved of CPU for minutes (then the test should fail rather than hang).
WALL_CAP_S = 240.0


def sim_time_s(conn: Any) -> float:
    """The SITL's simulation clock as last reported (time_boot_ms of any streamed message)."""
    best = 0.0
    for name in ("ATTITUDE", "GLOBAL_POSITION_INT", "SYSTEM_TIME", "LOCAL_POSITION_NED"):
        msg = conn.messages.get(name)
        if msg is not None:
            best = max(best, msg.time_boot_ms / 1000.0)
    return best


def expect(conn: Any, mtype: str | list[str], timeout_s: float = 15.0,
           cond: Any = None, sim_s: float | None = None) -> Any:
    """Next message of `mtype` (satisfying `cond`), or fail.

    `timeout_s` is a generous wall budget for protocol replies (they need no simulated time,
    only CPU); waits for something the aircraft must *fly* give `sim_s`, a budget in
    simulation seconds, so that a CPU-starved SITL (slower than its speed-up) does not fail
    the test.
    """
    wall_deadline = time.monotonic() + (timeout_s if sim_s is None else WALL_CAP_S)
    sim_deadline = None if sim_s is None else sim_time_s(conn) + sim_s
    while time.monotonic() < wall_deadline:
        msg = conn.recv_match(type=mtype, blocking=True, timeout=0.1)
        if msg is not None and (cond is None or cond(msg)):
            return msg
        if sim_deadline is not None and sim_time_s(conn) > sim_deadline:
            raise AssertionError(f"no {mtype} within {sim_s} s of simulation")
    raise AssertionError(f"no {mtype} within {timeout_s if sim_s is None else WALL_CAP_S} s")


def wait_sim(conn: Any, sim_s: float) -> None:
    """Let `sim_s` seconds of simulation pass (reading, and dropping, what arrives)."""
    start = sim_time_s(conn)
    wall_deadline = time.monotonic() + WALL_CAP_S
    while sim_time_s(conn) < start + sim_s:
        conn.recv_match(blocking=True, timeout=0.1)
        assert time.monotonic() < wall_deadline, "the SITL stopped advancing"


def expect_request(conn: Any, seq: int, target: int | None = None) -> Any:
    """The SITL's MISSION_REQUEST_INT for `seq`.

    The SITL re-requests an item after 0.4 s wall without an answer, so under CPU contention
    a repeat of the previous request can still be queued: skip requests for `seq - 1`, fail on
    any other sequence number or on a MISSION_ACK.
    """
    while True:
        msg = expect(conn, ["MISSION_REQUEST_INT", "MISSION_ACK"],
                     cond=lambda m: target is None or m.target_system == target)
        if msg.get_type() == "MISSION_ACK":
            raise AssertionError(f"MISSION_ACK {msg.type} while waiting for request {seq}")
        if msg.seq == seq:
            return msg
        assert msg.seq == seq - 1, f"requested item {msg.seq}, expected {seq}"


class Heartbeater:
    """Send GCS-style heartbeats from `conn` at `rate_hz` wall until stopped or paused."""

    def __init__(self, conn: Any, rate_hz: float = 5.0) -> None:
        self.conn = conn
        self.rate_hz = rate_hz
        self.paused = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Heartbeater:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(1.0 / self.rate_hz):
            if not self.paused.is_set():
                self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                             mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def upload(conn: Any, items: list[tuple[int, int, float]], target: int = 1,
           accept_m: float = 25.0) -> int:
    """Upload (lat_e7, lon_e7, rel_alt_m) waypoints with the MISSION_INT protocol; ACK type."""
    conn.mav.mission_count_send(target, 1, len(items), 0)
    answered: set[int] = set()
    while True:
        msg = expect(conn, ["MISSION_REQUEST_INT", "MISSION_ACK"],
                     cond=lambda m: m.target_system == conn.source_system)
        if msg.get_type() == "MISSION_ACK":
            return int(msg.type)
        if msg.seq in answered and msg.seq + 1 in answered:
            continue  # a stale repeat (see expect_request)
        answered.add(msg.seq)
        lat, lon, alt = items[msg.seq]
        conn.mav.mission_item_int_send(target, 1, msg.seq, 6, 16, int(msg.seq == 1), 1, 0.0,
                                       accept_m, 0.0, 0.0, lat, lon, alt, 0)


def download(conn: Any, target: int = 1) -> list[Any]:
    conn.mav.mission_request_list_send(target, 1, 0)
    count = expect(conn, "MISSION_COUNT").count
    out = []
    for seq in range(count):
        conn.mav.mission_request_int_send(target, 1, seq, 0)
        out.append(expect(conn, "MISSION_ITEM_INT", cond=lambda m, s=seq: m.seq == s))
    conn.mav.mission_ack_send(target, 1, 0, 0)
    return out


@dataclass(frozen=True)
class TlogRecord:
    t_s: float
    msg: Any


def read_tlog(path: Path) -> list[TlogRecord]:
    log = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        msg = log.recv_match()
        if msg is None:
            return out
        out.append(TlogRecord(float(msg._timestamp), msg))


class LineReader:
    """Collect a child process's stdout lines on a thread (MAVProxy prints as it goes)."""

    def __init__(self, stream: Any) -> None:
        self.lines: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        threading.Thread(target=self._run, args=(stream,), daemon=True).start()

    def _run(self, stream: Any) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            self.all.append(line)
            self.lines.put(line)

    def wait_for(self, predicate: Any, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            if predicate(line):
                return line
        raise AssertionError("expected output not seen; got:\n" + "\n".join(self.all[-40:]))
