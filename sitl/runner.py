"""The `ecops-sitl run` process: paces the vehicle against the wall clock and moves packets.

One loop, no threads: step the vehicle by one controller period, let the protocol machine
run its timers, send what it produced, then wait (in `select` on the endpoints) until the wall
clock reaches `start + sim_time / speedup`. Sleeping to an absolute target instead of a fixed
period means timing error never accumulates; after a stall longer than `MAX_LAG_S` the
schedule is re-based instead of racing to catch up.
"""

from __future__ import annotations

import contextlib
import logging
import select
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl.link import Dropout, LinkFaults, TlogWriter, open_endpoint
from sitl.protocol import AutopilotServer, ServerConfig
from sitl.vehicle import Vehicle, VehicleConfig

log = logging.getLogger("sitl.runner")

MAX_LAG_S = 1.0  # wall seconds behind schedule before re-basing


@dataclass(frozen=True)
class RunConfig:
    vehicle: VehicleConfig
    server: ServerConfig
    endpoints: tuple[str, ...]
    speedup: float = 1.0  # 0 or less: as fast as possible
    tlog: Path | None = None
    dropouts: tuple[Dropout, ...] = ()
    loss_pct: float = 0.0
    seed: int = 0
    duration_s: float | None = None  # stop after this much simulation time


@dataclass
class RunStats:
    sim_s: float = 0.0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    steps: int = 0
    rebased: int = 0
    sent: int = 0
    received: int = 0
    dropped: int = 0
    max_lag_s: float = 0.0  # worst wall-clock lateness of a step against its schedule

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def cpu_fraction(self) -> float:
        return self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0

    def as_dict(self) -> dict[str, float]:
        return {"sim_s": self.sim_s, "wall_s": self.wall_s, "cpu_s": self.cpu_s,
                "steps": self.steps, "rebased": self.rebased, "sent": self.sent,
                "received": self.received, "dropped": self.dropped,
                "max_lag_s": self.max_lag_s, "realtime_factor": self.realtime_factor,
                "cpu_fraction": self.cpu_fraction}


class Runner:
    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.vehicle = Vehicle(cfg.vehicle)
        self.server = AutopilotServer(self.vehicle, cfg.server)
        self.faults = LinkFaults(cfg.dropouts, cfg.loss_pct, cfg.seed)
        self.packer = mavlink.MAVLink(None, srcSystem=cfg.server.system_id,
                                      srcComponent=cfg.server.component_id)
        self.packer.robust_parsing = True
        self.conns: list[Any] = []
        self.tlog: TlogWriter | None = None
        self.stats = RunStats()
        self._stop = False

    def open(self) -> None:
        """Open every endpoint (raises `EndpointError`) and the tlog (raises OSError)."""
        try:
            for spec in self.cfg.endpoints:
                self.conns.append(open_endpoint(spec, self.cfg.server.system_id,
                                                self.cfg.server.component_id))
        except Exception:
            self.close()
            raise
        if self.cfg.tlog is not None:
            self.cfg.tlog.parent.mkdir(parents=True, exist_ok=True)
            self.tlog = TlogWriter(self.cfg.tlog)

    def close(self) -> None:
        for conn in self.conns:
            with contextlib.suppress(OSError):
                conn.close()
        self.conns = []
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None

    def request_stop(self, *_: object) -> None:
        self._stop = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)

    # ----- packets ----------------------------------------------------------------------
    def _t_us(self) -> int:
        return self.cfg.server.unix_base_us + int(self.vehicle.t_s * 1e6)

    def _poll_incoming(self) -> None:
        now = time.monotonic()
        t = self.vehicle.t_s
        for link, conn in enumerate(self.conns):
            for _ in range(200):
                try:
                    msg = conn.recv_msg()
                except OSError:
                    msg = None
                if msg is None:
                    break
                if msg.get_type() == "BAD_DATA":
                    continue
                if self.faults.drop(t, link):
                    continue
                self.stats.received += 1
                if self.tlog is not None:
                    self.tlog.write(self._t_us(), bytes(msg.get_msgbuf()))
                self.server.receive(msg, link, now)
        self._flush_outgoing()

    def _flush_outgoing(self) -> None:
        out = self.server.take_outgoing()
        if not out:
            return
        t = self.vehicle.t_s
        for link, msg in out:
            buf = msg.pack(self.packer)
            targets = range(len(self.conns)) if link is None else (link,)
            sent = False
            for i in targets:
                if self.faults.drop(t, i):
                    continue
                try:
                    self.conns[i].write(buf)
                    sent = True
                except OSError:
                    pass  # nobody listening on a udpin/tcpin yet
            if sent:
                self.stats.sent += 1
                if self.tlog is not None:
                    self.tlog.write(self._t_us(), bytes(buf))

    def _wait_until(self, target_wall: float) -> None:
        while not self._stop:
            now = time.monotonic()
            if now >= target_wall:
                return
            fds = [c.fd for c in self.conns if getattr(c, "fd", None) is not None]
            timeout = target_wall - now
            try:
                if fds:
                    ready = select.select(fds, [], [], timeout)[0]
                else:
                    time.sleep(timeout)
                    ready = []
            except (OSError, ValueError):
                time.sleep(min(0.005, max(0.0, timeout)))
                ready = []
            if ready:
                self._poll_incoming()

    # ----- main loop ----------------------------------------------------------------------
    def run(self) -> RunStats:
        speed = self.cfg.speedup
        v = self.vehicle
        wall0 = time.monotonic()
        cpu0 = time.process_time()
        base = wall0
        last_flush = wall0
        self.server.tick(wall0)
        self._flush_outgoing()
        while not self._stop:
            if self.cfg.duration_s is not None and v.t_s >= self.cfg.duration_s:
                break
            self._poll_incoming()
            v.step()
            self.stats.steps += 1
            now = time.monotonic()
            self.server.tick(now)
            self._flush_outgoing()
            if speed > 0:
                target = base + v.t_s / speed
                self.stats.max_lag_s = max(self.stats.max_lag_s, now - target)
                if now - target > MAX_LAG_S:
                    base += now - target
                    self.stats.rebased += 1
                    log.warning("SITL fell %.1f s behind the wall clock; re-based", now - target)
                    target = now
                self._wait_until(target)
            if self.tlog is not None and now - last_flush > 1.0:
                self.tlog.flush()
                last_flush = now
        self.stats.sim_s = v.t_s
        self.stats.wall_s = time.monotonic() - wall0
        self.stats.cpu_s = time.process_time() - cpu0
        self.stats.dropped = self.faults.dropped
        return self.stats
