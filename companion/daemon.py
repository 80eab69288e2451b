"""The per-UAV daemon: one asyncio TaskGroup moving messages and time between the parts.

Named coroutines (SPEC 2.1, issue 6):
    autopilot-link      connect to the autopilot, start telemetry streams, watch link health
    autopilot-commands  upload the latest 4-item mission, command AUTO (activation, rejoin)
    zenoh-pump          inbound market bytes, presence, missions and ground-station commands
    coordination-10hz   the trading protocol's timers; market bytes out
    offline-5hz         off-line planning while holding, before activation
    waypoints-1hz       on-line planning, the waypoint counter, uploads, state for the GS
    watchdog            sd_notify WATCHDOG=1 while every tick is alive
    shutdown            waits for SIGTERM/SIGINT, then ends the group

The thinking happens in sans-I/O parts (`ecops.waypoints`, the planner, the market agents); this
module only feeds them time (`SimClock`: monotonic x speed-up) and moves their output.

Autopilot link loss (SPEC 2.6): planning goes on while the link is down; the vehicle's own
fallback takes it home (Next -> Home, or the autopilot's link-loss failsafe). When the link is
back, Current is chosen again from where the vehicle is now, the mission re-uploaded and AUTO
commanded, so the vehicle rejoins its plan. MAVSDK's 3 s heartbeat timeout is wall time, so
the daemon also watches telemetry freshness in sim time (a 20 s sim dropout is 2 s of wall
time at speed-up 10).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import signal
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from companion.autopilot import (
    AutopilotError,
    AutopilotLink,
    AutopilotRejected,
    AutopilotTimeout,
    FlightMode,
    LinkState,
)
from companion.config import CompanionConfig
from companion.coordination import Coordination, SoloCoordination
from companion.network import Command, MarketBytes, MissionText, Network, PeerPresence
from companion.notify import Notifier
from companion.planning import DirectRoutePlanner, Planner, PlanningRunner, PlanStart
from ecops.mission import Mission, Target, VehicleSpec
from ecops.waypoints import FourItemMission, WaypointGenerator, WaypointParams, field_size_m

log = logging.getLogger("companion")

LINK_STALE_SIM_S = 3.0  # no telemetry for this long (sim) = link down, like MAVSDK's 3 s
LINK_STALE_MIN_WALL_S = 0.75  # ...but never react to less than this much wall-clock silence


class SimClock:
    """Daemon time: seconds since start, monotonic, scaled by the simulation speed-up."""

    def __init__(self, speedup: float) -> None:
        self.speedup = speedup
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup

    def wall(self, sim_s: float) -> float:
        return sim_s / self.speedup

    async def sleep(self, sim_s: float) -> None:
        await asyncio.sleep(max(0.0, sim_s / self.speedup))


class Shutdown(Exception):
    """Raised inside the TaskGroup to end it on SIGTERM/SIGINT."""


PlannerFactory = Callable[[Mission, VehicleSpec], Planner]
CoordinationFactory = Callable[[Mission, str], Coordination]


class Daemon:
    def __init__(self, cfg: CompanionConfig, *, mission: Mission | None = None,
                 planner_factory: PlannerFactory | None = None,
                 coordination_factory: CoordinationFactory | None = None,
                 notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.vid = cfg.vehicle.id
        self.clock = SimClock(cfg.runtime.speedup)
        self.notifier = notifier or Notifier()
        self.planner_factory = planner_factory or DirectRoutePlanner
        self.coordination_factory = coordination_factory or SoloCoordination
        self.autopilot = AutopilotLink(
            cfg.mavlink.url, system_id=cfg.mavlink.system_id,
            component_id=cfg.mavlink.component_id,
            connect_timeout_s=cfg.mavlink.connect_timeout_s,
            command_timeout_s=cfg.mavlink.command_timeout_s,
            upload_timeout_s=cfg.mavlink.upload_timeout_s)
        self.network: Network | None = None
        self.mission: Mission | None = None
        self.spec: VehicleSpec | None = None
        self.coordination: Coordination | None = None
        self.planning: PlanningRunner | None = None
        self.generator: WaypointGenerator | None = None
        self.active = False
        self.activated_at_s: float | None = None
        self.link_up = False
        self.mavsdk_connected = False
        self._last_rx_mono = 0.0
        self._pending: FourItemMission | None = None
        self._need_auto = False
        self._rejoin = False
        self._command_wake = asyncio.Event()
        self._stop = asyncio.Event()
        self._beats: dict[str, float] = {}
        self._tg: asyncio.TaskGroup | None = None
        self._last_tasks: tuple[str, ...] = ()
        self._last_coordinator: str | None = None
        self.uploads = 0
        self.peers: set[str] = set()
        if mission is not None:
            self.load_mission(mission)

    # --- mission -----------------------------------------------------------------------------

    def load_mission(self, mission: Mission) -> None:
        if self.active:
            raise ValueError("mission already active; restart the daemon to load another one")
        try:
            spec = mission.vehicle(self.vid)
        except KeyError:
            raise ValueError(f"vehicle {self.vid!r} is not in mission {mission.name!r}") from None
        self.mission = mission
        self.spec = spec
        self.coordination = self.coordination_factory(mission, self.vid)
        if self.planning is not None:
            self.planning.close()
        self.planning = PlanningRunner(self.planner_factory(mission, spec),
                                       speedup=self.cfg.runtime.speedup,
                                       cpu_fraction=self.cfg.timing.planning_cpu_fraction)
        t = self.cfg.timing
        alt = self.cfg.vehicle.altitude_m
        if alt is None:
            alt = max(30.0, spec.start.alt_m - mission.home.alt_m)
        params = WaypointParams(
            field_size_m=field_size_m(mission.field_ne), cruise_speed_mps=spec.cruise_speed_mps,
            altitude_m=alt, recommit_ticks=t.recommit_ticks,
            standard_waypoints=t.standard_waypoints, commit_horizon_s=t.commit_horizon_s,
            near_waypoint_m=t.near_waypoint_m,
            acceptance_radius_m=self.cfg.mavlink.acceptance_radius_m)
        self.generator = WaypointGenerator(params, mission.frame, mission.home)
        self.event("mission_loaded", mission=mission.name, source=mission.source,
                   targets=len(mission.targets), altitude_m=round(alt, 1))

    # --- events and state --------------------------------------------------------------------

    def event(self, kind: str, **fields: Any) -> None:
        """One log line per event that matters; the same as JSON on zenoh for the GS/run record."""
        t = self.mission_time()
        detail = " ".join(f"{k}={v}" for k, v in fields.items())
        log.info("%s %s%s", kind, detail, f" (t={t:.1f})" if t is not None else "")
        if self.network is not None and self.network.is_open:
            self.network.publish_event({"t": t, "kind": kind, "vehicle": self.vid, **fields})

    def mission_time(self) -> float | None:
        if self.activated_at_s is None:
            return None
        return self.clock.now() - self.activated_at_s

    def position_ne(self) -> tuple[float, float] | None:
        tel = self.autopilot.telemetry
        if self.mission is None:
            return None
        if tel.has_position:
            p = self.mission.frame.to_local(tel.lat, tel.lon)
            return float(p[0]), float(p[1])
        return self.spec.start_ne if self.spec is not None else None

    def state(self) -> dict[str, Any]:
        tel = self.autopilot.telemetry
        gen = self.generator

        def fin(x: float, nd: int = 1) -> float | None:
            return round(x, nd) if math.isfinite(x) else None

        return {
            "vehicle": self.vid,
            "team": self.cfg.vehicle.team,
            "t": self.mission_time(),
            "clock_s": round(self.clock.now(), 2),
            "mission": self.mission.name if self.mission else None,
            "active": self.active,
            "link": "up" if self.link_up else "down",
            "autopilot": self.autopilot.personality.value if self.autopilot.personality else None,
            "lat": fin(tel.lat, 7), "lon": fin(tel.lon, 7), "alt_m": fin(tel.alt_rel_m),
            "ground_speed_mps": fin(tel.ground_speed_mps), "heading_deg": fin(tel.heading_deg),
            "mode": tel.mode.value, "armed": tel.armed,
            "mission_item": tel.mission_current, "battery_percent": fin(tel.battery_percent),
            "tasks": list(self.coordination.tasks()) if self.coordination else [],
            "coordinator": self.coordination.coordinator() if self.coordination else None,
            "peers": sorted(self.peers),
            "current_waypoint": gen.current_index if gen and gen.active else None,
            "uploads": self.uploads,
        }

    # --- main --------------------------------------------------------------------------------

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._stop.set)
        self.network = Network(self.cfg.zenoh, self.cfg.vehicle.team, self.vid, loop)
        try:
            self.network.open()
            self.notifier.ready(f"{self.vid}: waiting for autopilot")
            log.info("ecops-companion %s (team %s) up; speed-up %g", self.vid,
                     self.cfg.vehicle.team, self.cfg.runtime.speedup)
            try:
                async with asyncio.TaskGroup() as tg:
                    self._tg = tg
                    self._spawn("shutdown", self._shutdown())
                    self._spawn("autopilot-link", self._autopilot_link())
                    self._spawn("autopilot-commands", self._autopilot_commands())
                    self._spawn("zenoh-pump", self._zenoh_pump())
                    self._spawn("coordination-10hz", self._every(
                        "coordination-10hz", self.cfg.timing.coordination_hz, self._coordinate))
                    self._spawn("offline-5hz", self._every(
                        "offline-5hz", self.cfg.timing.offline_planning_hz, self._offline))
                    self._spawn("waypoints-1hz", self._every(
                        "waypoints-1hz", self.cfg.timing.waypoint_hz, self._waypoints))
                    self._spawn("watchdog", self._watchdog())
            except* Shutdown:
                pass
        finally:
            self.notifier.stopping()
            if self.planning is not None:
                self.planning.close()
            self.autopilot.close()
            if self.network is not None:
                self.network.close()
            self.notifier.close()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
        log.info("ecops-companion %s stopped", self.vid)
        return 0

    def _spawn(self, name: str, coro: Awaitable[None]) -> None:
        assert self._tg is not None
        self._tg.create_task(coro, name=name)  # type: ignore[arg-type]

    async def _shutdown(self) -> None:
        await self._stop.wait()
        log.info("stopping on signal")
        raise Shutdown

    async def _every(self, name: str, hz: float, body: Callable[[float], Awaitable[None]]) -> None:
        """Fixed-rate timer in sim time; a late tick is run once, missed ones are skipped."""
        period = 1.0 / hz
        next_t = self.clock.now()
        while True:
            self._beats[name] = time.monotonic()
            now = self.clock.now()
            try:
                await body(now)
            except (AutopilotError, ValueError, KeyError) as exc:
                log.warning("%s: %s", name, exc)
            next_t += period
            now = self.clock.now()
            if next_t < now:
                next_t = now + period - ((now - next_t) % period)
            await self.clock.sleep(next_t - now)

    # --- autopilot ---------------------------------------------------------------------------

    async def _autopilot_link(self) -> None:
        warned = False
        while True:
            try:
                state = await self.autopilot.connect()
                break
            except AutopilotTimeout as exc:
                if not warned:
                    log.warning("%s; still waiting", exc)
                    warned = True
            except AutopilotRejected as exc:
                log.error("%s; retrying in 5 s", exc)
                await asyncio.sleep(5.0)
        self.mavsdk_connected = True
        self._last_rx_mono = time.monotonic()
        self.autopilot.on_link_change(self._on_mavsdk_link)
        for name, coro in self.autopilot.coroutines().items():
            self._spawn(name, coro)
        self._set_link(True, reason="connected")
        self.event("autopilot_connected", autopilot=state.personality.value
                   if state.personality else "?", system_id=state.system_id)
        self.notifier.status(f"{self.vid}: autopilot {self.cfg.mavlink.url} connected")
        # Link health: MAVSDK's view (3 s wall) and telemetry freshness in sim time.
        stale_wall = max(self.clock.wall(LINK_STALE_SIM_S), LINK_STALE_MIN_WALL_S)
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.autopilot.changed(), 0.1)
                self._last_rx_mono = time.monotonic()
            fresh = time.monotonic() - self._last_rx_mono < stale_wall
            self._set_link(self.mavsdk_connected and fresh,
                           reason="telemetry" if self.mavsdk_connected else "heartbeat")

    def _on_mavsdk_link(self, state: LinkState) -> None:
        self.mavsdk_connected = state.connected

    def _set_link(self, up: bool, *, reason: str) -> None:
        if up == self.link_up:
            return
        self.link_up = up
        if not up:
            self.event("dropout", cause=f"no {reason}")
            return
        if self.generator is not None and self.generator.active:
            self.event("link_back")
            self._rejoin = True
        self._command_wake.set()

    async def _autopilot_commands(self) -> None:
        while True:
            await self._command_wake.wait()
            self._command_wake.clear()
            if not self.link_up:
                continue
            if self._rejoin and self.generator is not None:
                self._rejoin = False
                pos = self.position_ne()
                mission = self.generator.rejoin(self.clock.now(), pos) if pos else None
                if mission is not None:
                    self._pending = mission
                    self._need_auto = True
                    self.event("rejoin", current=mission.current_index)
            try:
                pending = self._pending
                if pending is not None:
                    await self.autopilot.upload(pending)
                    self.uploads += 1
                    if self._pending is pending:
                        self._pending = None
                    self.event("upload", current=pending.current_index,
                               lat=round(pending.current.lat, 6),
                               lon=round(pending.current.lon, 6))
                if self._need_auto and self._pending is None:
                    await self.autopilot.set_mode(FlightMode.AUTO)
                    self._need_auto = False
                    self.event("mode", mode="auto")
            except AutopilotError as exc:
                log.warning("autopilot command failed: %s", exc)
                await asyncio.sleep(0.5)
                self._command_wake.set()
            if self._pending is not None or self._need_auto:
                self._command_wake.set()

    def _send(self, mission: FourItemMission) -> None:
        self._pending = mission
        self._command_wake.set()

    # --- zenoh -------------------------------------------------------------------------------

    async def _zenoh_pump(self) -> None:
        assert self.network is not None
        inbox = self.network.inbox
        while True:
            item = await inbox.get()
            self._beats["zenoh-pump"] = time.monotonic()
            now = self.clock.now()
            if isinstance(item, MarketBytes):
                if self.coordination is not None:
                    self.coordination.receive(item.sender, item.payload, self._mt(now))
            elif isinstance(item, PeerPresence):
                if item.vehicle == self.vid:
                    continue
                if item.alive:
                    self.peers.add(item.vehicle)
                else:
                    self.peers.discard(item.vehicle)
                self.event("peer", peer=item.vehicle, alive=item.alive)
                if self.coordination is not None:
                    self.coordination.presence(item.vehicle, item.alive, self._mt(now))
            elif isinstance(item, MissionText):
                self._load_text(item.scenario, f"zenoh:{item.sender}")
            elif isinstance(item, Command):
                item.reply(self._command(item.body))

    def _mt(self, now: float) -> float:
        """Mission time for the agents: sim seconds since activation (before it: since start)."""
        return now - (self.activated_at_s or 0.0)

    def _load_text(self, text: str, source: str) -> dict[str, Any]:
        from ecops.scenario import parse_scenario  # only needed when a mission arrives

        try:
            self.load_mission(parse_scenario(text, source))
        except ValueError as exc:
            log.warning("mission rejected: %s", exc)
            return {"ok": False, "vehicle": self.vid, "error": str(exc)}
        return {"ok": True, "vehicle": self.vid, "mission": self.mission.name if self.mission
                else None}

    def _command(self, body: dict[str, Any]) -> dict[str, Any]:
        name = str(body.get("cmd", ""))
        base = {"vehicle": self.vid, "cmd": name}
        if name == "activate":
            if self.mission is None:
                return {**base, "ok": False, "error": "no mission loaded"}
            if not self.active:
                self.active = True
                self.activated_at_s = self.clock.now()
                if self.coordination is not None:
                    self.coordination.activate(0.0)
                self.event("activated", mission=self.mission.name)
            return {**base, "ok": True, "t": self.mission_time()}
        if name == "mission_load":
            return {**base, **self._load_text(str(body.get("scenario", "")), "groundstation")}
        if name == "status":
            return {**base, "ok": True, "state": self.state()}
        if name == "target_add":
            return {**base, **self._add_target(body)}
        if name == "ping":
            return {**base, "ok": True}
        return {**base, "ok": False, "error": f"unknown command {name!r}"}

    def _add_target(self, body: dict[str, Any]) -> dict[str, Any]:
        if self.mission is None or self.coordination is None:
            return {"ok": False, "error": "no mission loaded"}
        try:
            tid = str(body["id"])
            lat, lon = float(body["lat"]), float(body["lon"])
            reward = float(body.get("reward", 100.0))
        except (KeyError, TypeError, ValueError) as exc:
            return {"ok": False, "error": f"bad target: {exc}"}
        if any(t.id == tid for t in self.mission.targets):
            return {"ok": True, "known": True}
        from ecops.geo import GeoPoint

        ne = self.mission.frame.to_local(lat, lon)
        target = Target(id=tid, position=GeoPoint(lat, lon), position_ne=(float(ne[0]),
                        float(ne[1])), reward=reward)
        self.mission = dataclasses.replace(self.mission, targets=(*self.mission.targets, target))
        if isinstance(self.planning, PlanningRunner) and isinstance(
                self.planning.planner, DirectRoutePlanner):
            self.planning.planner.mission = self.mission
        self.coordination.add_target(tid, self._mt(self.clock.now()))
        self.event("target_added", target=tid)
        return {"ok": True}

    # --- behaviours --------------------------------------------------------------------------

    async def _coordinate(self, now: float) -> None:
        if self.coordination is None or self.network is None:
            return
        for payload in self.coordination.tick(self._mt(now)):
            self.network.publish_market(payload)
        tasks = self.coordination.tasks()
        if tasks != self._last_tasks:
            self._last_tasks = tasks
            self.event("allocation", tasks=",".join(tasks) or "-")
        coord = self.coordination.coordinator()
        if coord != self._last_coordinator:
            self._last_coordinator = coord
            self.event("coordinator", coordinator=coord)

    def _start_here(self, now: float) -> PlanStart | None:
        pos = self.position_ne()
        if pos is None or self.spec is None:
            return None
        tel = self.autopilot.telemetry
        heading = math.radians(tel.heading_deg) if math.isfinite(tel.heading_deg) else 0.0
        speed = tel.ground_speed_mps if math.isfinite(tel.ground_speed_mps) else 0.0
        return PlanStart(now, pos, heading, speed or self.spec.cruise_speed_mps)

    async def _offline(self, now: float) -> None:
        if self.active or self.planning is None or self.coordination is None:
            return
        start = self._start_here(now)
        if start is not None:
            await self.planning.step(start, self.coordination.tasks(), now,
                                     1.0 / self.cfg.timing.offline_planning_hz)

    async def _waypoints(self, now: float) -> None:
        if self.network is not None:
            self.network.publish_state(self.state())
        gen, planning, coord = self.generator, self.planning, self.coordination
        if not self.active or gen is None or planning is None or coord is None:
            return
        pos = self.position_ne()
        if pos is None:
            return
        self._check_visits(pos, now)
        was_active = gen.active
        out = gen.tick(now, pos, planning.best)
        if out.rejected_evolving:
            log.info("evolving path did not start at the commit point; kept the old plan")
        if out.upload is not None:
            self._send(out.upload)
            if not was_active:
                self._need_auto = True  # activation: fly the first plan
        if out.display is not None and self.network is not None and self.mission is not None:
            geo = self.mission.frame.to_geo(out.display.ne)
            self.network.publish_plan({
                "vehicle": self.vid, "t": self.mission_time(),
                "waypoints": np.round(geo, 7).tolist(),
                "times_s": np.round(out.display.times_s - (self.activated_at_s or 0.0), 2)
                .tolist(),
                "current": gen.current_index})
            self.event("recommit", waypoints=len(out.display), current=gen.current_index)
        # Plan on from the commit point for the next re-commit (off the loop).
        cp = gen.commit_point()
        if cp is not None and self.spec is not None:
            start = PlanStart(cp.t_s, cp.ne, cp.heading_rad, self.spec.cruise_speed_mps)
            await planning.step(start, coord.tasks(), now, 1.0 / self.cfg.timing.waypoint_hz)
        elif not gen.active:
            start_here = self._start_here(now)
            if start_here is not None:
                await planning.step(start_here, coord.tasks(), now,
                                    1.0 / self.cfg.timing.waypoint_hz)

    def _check_visits(self, pos: tuple[float, float], now: float) -> None:
        assert self.mission is not None and self.coordination is not None
        t = self._mt(now)
        for tid in self.coordination.tasks():
            target = self.mission.target(tid)
            tp = target.position_at(max(t, 0.0))
            if math.hypot(pos[0] - tp[0], pos[1] - tp[1]) <= self.mission.visit_radius_m:
                self.coordination.visited(tid, t)
                self.event("visited", target=tid)

    async def _watchdog(self) -> None:
        period = self.cfg.runtime.watchdog_s or self.notifier.watchdog_s
        if period is None:
            return
        limits = {"coordination-10hz": 1 / self.cfg.timing.coordination_hz,
                  "offline-5hz": 1 / self.cfg.timing.offline_planning_hz,
                  "waypoints-1hz": 1 / self.cfg.timing.waypoint_hz}
        while True:
            now = time.monotonic()
            stuck = [n for n, p in limits.items()
                     if now - self._beats.get(n, now) > max(5 * self.clock.wall(p), 2.0)]
            if stuck:
                log.error("not petting the watchdog: %s stalled", ", ".join(stuck))
            else:
                self.notifier.watchdog()
            await asyncio.sleep(period / 2)
