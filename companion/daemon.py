"""The per-UAV daemon: one asyncio TaskGroup moving messages and time between the parts.

Named coroutines (SPEC 2.1, issue 6):
    autopilot-link      connect to the autopilot, start telemetry streams, watch link health
    autopilot-commands  upload the latest 4-item mission, command AUTO (activation, rejoin)
    zenoh-pump          inbound market bytes, presence, missions and ground-station commands
    coordination-10hz   the market node: messages heard, presence, timers; market bytes out;
                        target visits
    offline-5hz         off-line planning while holding, before activation
    waypoints-1hz       the waypoint counter, uploads, the plan for display; on-line planning
                        from the commit point
    separation-2hz      this vehicle's state out (ground station, peers), the in-flight
                        separation rule (`companion.separation`) and its height changes
    watchdog            sd_notify WATCHDOG=1 while every tick is alive
    shutdown            waits for SIGTERM/SIGINT, then ends the group

The thinking happens in sans-I/O parts: `ecops.waypoints` (on the loop: cheap), the planner and
the market node (on one worker thread, `companion.planning.Worker`, as they are costly and the
planner is the market's valuer). This module feeds them time (`SimClock`: monotonic x
speed-up) and moves their output.

Autopilot link loss (SPEC 2.6): planning goes on while the link is down, but the waypoint
counter stands still (nothing can be sent, and the vehicle is off the plan); the vehicle's own
fallback takes it home (Next -> Home, or the autopilot's link-loss failsafe). When the link is
back, Current is chosen again from where the vehicle is now, the plan re-timed by how late the
vehicle is, the mission re-uploaded and AUTO commanded, so the vehicle rejoins its plan.
MAVSDK's 3 s heartbeat timeout is wall time, so the daemon also watches telemetry freshness in
sim time (a 20 s sim dropout is 2 s of wall time at speed-up 10).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import os
import signal
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any

import numpy as np
from shapely.geometry import Point, Polygon

from companion.autopilot import (
    AutopilotError,
    AutopilotLink,
    AutopilotRejected,
    AutopilotTimeout,
    FlightMode,
    LinkState,
    NotConnected,
    Telemetry,
)
from companion.config import CompanionConfig
from companion.coordination import (
    MarketCoordination,
    MarketView,
    OperatorCheck,
    market_config,
    operator_check,
)
from companion.journal import JOURNAL_NAME, Journal
from companion.network import (
    VEHICLE_ID,
    Command,
    MarketBytes,
    MissionText,
    Network,
    PeerPresence,
    SensorBytes,
)
from companion.network import key as zkey
from companion.notify import Notifier
from companion.planning import PlanningRunner, PlanResult, Worker, fuel_left, make_planner
from companion.security import Guard, parse_replay, replay_json, summarise
from companion.sensor import SensorError, decode_report
from companion.separation import SeparationFeed, event_fields, event_kind, peer_plan
from companion.stall import LoopRate, StallWatch
from companion.state import Progress, StateDir, boot_id
from companion.wire import Plan as WirePlan
from companion.wire import State as WireState
from ecops.market.auth import TeamKey
from ecops.market.messages import TaskSpec
from ecops.market.tasks import spec_of, target_of
from ecops.mission import Mission, Target, VehicleSpec
from ecops.planner import VehicleState
from ecops.separation import MonitorConfig
from ecops.separation.plans import MALFORMED as PLAN_MALFORMED
from ecops.separation.plans import PeerPlanBook
from ecops.separation.tracks import TimedPath
from ecops.visits import VisitTrack
from ecops.waypoints import (
    CommitPoint,
    FourItemMission,
    KeepOut,
    RanOutWatch,
    Trajectory,
    WaypointGenerator,
    WaypointParams,
    field_size_m,
)

log = logging.getLogger("companion")

LINK_STALE_SIM_S = 3.0  # no telemetry for this long (sim) = link down, like MAVSDK's 3 s
LINK_STALE_MIN_WALL_S = 0.75  # ...but never react to less than this much wall-clock silence
RTL_ALTITUDE_ATTEMPTS = 3  # a set/read of the RTL altitude that timed out, tried again
MAVSDK_CLOSE_WALL_S = 1.0  # SIGTERM must end the process within 2 s
HARD_STOP_WALL_S = 1.6  # ...whatever happens: then zenoh is closed and the process exits
STATE_SAVE_WALL_S = 5.0  # state.json in the state directory at most this often
FAILSAFE_GRACE_S = 60.0  # after a link_back, a failsafe RTL/LOITER is taken back (sim s)
ALLOCATION_WAIT_S = 20.0  # after activation, hold this long (sim) for a first task
RAN_OUT_S = 10.0  # the autopilot on its final Home item this long (sim) with a plan unflown
MISSED_VISIT_S = 30.0  # a committed target not visited this long after its plan time: replan
MISSED_LAG_MAX_S = 120.0  # ...plus how late the vehicle is on its plan, up to this
MAX_INBOX = 5000  # market messages buffered between two coordination ticks
REPLAY_SAVE_WALL_S = 5.0  # replay.json at most this often (a new sender at once)
RESTORE_CLOCK_SLACK_S = 5.0  # an activation this far "ahead" of the clocks is a clock step
# Presence tokens cannot be signed: anyone on the network can declare any number of them.
MAX_PEERS = 64  # names kept as peers before a mission names the team's members
PEER_LOG_MAX = 20  # `peer` lines (and events) at most per window; the rest are counted
PEER_LOG_WINDOW_S = 10.0  # wall seconds
# sim: the state out and the separation rule's evaluation (peers' monitors need >= 2 Hz)
SEPARATION_PERIOD_S = MonitorConfig.period_s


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


class Daemon:
    def __init__(self, cfg: CompanionConfig, *, mission: Mission | None = None,
                 mission_text: str | None = None, notifier: Notifier | None = None,
                 key: TeamKey | None = None) -> None:
        self.cfg = cfg
        self.key = key  # None: an unauthenticated team (security.authenticate = false)
        self.vid = cfg.vehicle.id
        self.clock = SimClock(cfg.runtime.speedup)
        self.notifier = notifier or Notifier()
        self.state_dir = StateDir(cfg.runtime.state_dir)
        self.journal = Journal(cfg.runtime.state_dir / JOURNAL_NAME)
        self.stall = StallWatch()
        self.incarnation = 0
        self.autopilot = AutopilotLink(
            cfg.mavlink.url, system_id=cfg.mavlink.system_id,
            component_id=cfg.mavlink.component_id,
            connect_timeout_s=cfg.mavlink.connect_timeout_s,
            command_timeout_s=cfg.mavlink.command_timeout_s,
            upload_timeout_s=cfg.mavlink.upload_timeout_s)
        self.autopilot.on_position(self._on_position_fix)
        self.network: Network | None = None
        self._initial_mission = (mission, mission_text)
        self.mission: Mission | None = None
        self.spec: VehicleSpec | None = None
        self.worker: Worker | None = None
        self.market: MarketCoordination | None = None
        self.planning: PlanningRunner | None = None
        self.generator: WaypointGenerator | None = None
        self.view = MarketView()
        self.active = False
        self.activated_at_s: float | None = None
        self.link_up = False
        self._dropout_said = False  # a `dropout` was logged: the next link up is a `link_back`
        self.mavsdk_connected = False
        self._last_rx_mono = 0.0
        self._pending: FourItemMission | None = None
        self._need_auto = False
        self._rejoin = False
        self._command_wake = asyncio.Event()
        self._stop = asyncio.Event()
        self._beats: dict[str, float] = {}
        self.loops: dict[str, LoopRate] = {}  # per fixed-rate timer (`_every`)
        self._tg: asyncio.TaskGroup | None = None
        self._inbox: list[tuple[str, bytes]] = []
        self._presence_dirty = True
        self._visited_q: list[str] = []
        self.visited: dict[str, float] = {}  # target -> mission time of the visit
        self._track = VisitTrack()  # position fixes not yet judged for visits
        self._fix_t: float | None = None  # mission time the latest position fix arrived
        self._rooted_cp: CommitPoint | None = None
        self._shift_seen = 0.0
        # visit times (mission s) of the plan the committed trajectory was last taken from
        self._plan_visits: dict[str, float] = {}
        self._plan_wake = asyncio.Event()  # a waypoint tick asks for an on-line planning step
        self._last_save = -math.inf
        self._loading = False
        self._offline_rooted = False
        self._rejoin_until = -math.inf
        self._off_auto_ticks = 0
        self._ran_out = RanOutWatch(RAN_OUT_S)
        self._failsafe_texts = 0
        self._failsafe_owed = False  # a failsafe RTL/LOITER not taken back yet
        self._resume_pending = False  # stopped (SIGSTOP) and the market not told yet
        self._activated_mono: tuple[float, float] | None = None  # (monotonic, unix) at activation
        self._restored_at: float | None = None  # clock time of a restore from the state dir
        self._saved_claims: dict[str, tuple[int, int]] = {}
        self.uploads = 0
        self.upload_retries = 0  # call-site retries of a timed-out upload step, all told
        self.upload_ms: list[float] = []
        self.peers: set[str] = set()  # members present (at most MAX_PEERS before a mission)
        self.roster: frozenset[str] | None = None  # the mission's vehicles, once there is one
        self._presence_refused: Counter[str] = Counter()  # reason -> ignored presence changes
        self._peer_lines = 0  # `peer` lines in this window ...
        self._peer_unlogged = 0  # ... and those left out
        self._peer_window_t0 = -math.inf
        self.sensor_reports = 0  # used to update a target
        self.sensor_rejected = 0  # malformed or inconsistent, dropped
        self.reported: dict[str, Target] = {}  # latest sensor-updated prediction per target
        self._sensor_last_warn = -math.inf
        self._problems_told = 0  # state directory problems published as events
        self._replay_saved = (0, 0)  # the guard's replay_changes() at the last save
        self._replay_saved_mono = -math.inf
        self._replay_writing: threading.Thread | None = None
        self.sep: SeparationFeed | None = None  # the in-flight separation rule, with a mission
        self._sep_keep: tuple[FourItemMission, int] | None = None  # a re-upload at a new height
        self.plans: PeerPlanBook | None = None  # the peers' committed plans, with a mission
        # The autopilot's RTL altitude, set to the layer at mission load ([vehicle]
        # set_rtl_altitude): the height still to set (None: nothing to do), the attempts that
        # timed out, and what happened, for state.json.
        self._rtl_want_m: float | None = None
        self._rtl_timeouts = 0
        self.rtl_altitude: dict[str, Any] | None = None

    # --- mission -----------------------------------------------------------------------------

    async def load_mission(self, mission: Mission, text: str | None = None, *,
                           new_flight: bool | None = None, proof: bytes = b"") -> None:
        """Take a mission: planner and market node for it, built on the worker thread.
        `text` (the scenario) is saved in the state directory; a `new_flight` (by default:
        whenever `text` is given) sets the former flight's progress aside. `proof`: the
        operator's signed frame it came in (relayed to the team with it)."""
        if self.active:
            raise ValueError("mission already active; restart the daemon to load another one")
        try:
            spec = mission.vehicle(self.vid)
        except KeyError:
            raise ValueError(f"vehicle {self.vid!r} is not in mission {mission.name!r}") from None
        if self._loading:
            raise ValueError("another mission is being loaded")
        self._loading = True
        try:
            worker = Worker()
            seed = self.cfg.mavlink.system_id * 1000 + self.incarnation
            valuer = await worker.run(make_planner, mission, self.vid, seed)
            mcfg = market_config(self.cfg.runtime.speedup, self.cfg.zenoh.lease_s, mission)
            check = self._operator_check(mission)
            market = await worker.run(lambda: MarketCoordination(
                mission, self.vid, valuer, mcfg, incarnation=self.incarnation,
                operator_check=check))
            await worker.run(market.load_mission, proof)
        finally:
            self._loading = False
        if self.active:  # activated by the team while we were building
            worker.close()
            raise ValueError("mission already active")
        # Saved before it is taken: a mission the state directory cannot hold would be lost
        # at the next restart, so it is refused and the daemon keeps what it had.
        cleared = new_flight if new_flight is not None else text is not None
        if cleared:
            self.state_dir.clear_progress()  # first: a crash must not pair it with the new one
        if text is not None:
            problem = self.state_dir.save_mission(text)
            if problem is not None:
                if cleared:
                    self.state_dir.unclear_progress()
                worker.close()
                raise ValueError(f"cannot save the mission in the state directory ({problem}); "
                                 "nothing was changed")
        if self.worker is not None:
            self.worker.close()
        self.worker, self.market = worker, market
        self.planning = PlanningRunner(valuer, worker, speedup=self.cfg.runtime.speedup,
                                       cpu_fraction=self.cfg.timing.planning_cpu_fraction)
        self.mission, self.spec = mission, spec
        self._track.reset()
        self.view = MarketView()
        self.reported = {}
        # The team's members are the mission's vehicles: strangers' presence tokens are no
        # peers. Ask again who is present: before, only MAX_PEERS names were kept.
        self.roster = frozenset(v.id for v in mission.vehicles)
        self.peers &= self.roster
        if self.network is not None and self.network.is_open:
            self.network.query_presence()
        self._presence_dirty = True
        self._offline_rooted = False
        t = self.cfg.timing
        # Every vehicle flies, holds, returns and circles home at its own altitude layer (the
        # scenario's, the same on every daemon); a configured altitude overrides it.
        alt = mission.layer_height_m(self.vid)
        if self.cfg.vehicle.altitude_m is not None:
            if abs(self.cfg.vehicle.altitude_m - alt) > 0.5:
                log.warning("[vehicle] altitude_m = %g overrides the altitude layer %g m above "
                            "home: separation from the other vehicles' layers is not assured",
                            self.cfg.vehicle.altitude_m, alt)
            alt = self.cfg.vehicle.altitude_m
        params = WaypointParams(
            field_size_m=field_size_m(mission.field_ne), cruise_speed_mps=spec.cruise_speed_mps,
            altitude_m=alt, recommit_ticks=t.recommit_ticks, tick_period_s=1.0 / t.waypoint_hz,
            standard_waypoints=t.standard_waypoints, commit_horizon_s=t.commit_horizon_s,
            near_waypoint_m=t.near_waypoint_m,
            acceptance_radius_m=self.cfg.mavlink.acceptance_radius_m,
            visit_span_s=2.0 * mission.visit_radius_m / spec.cruise_speed_mps,
            visit_radius_m=mission.visit_radius_m)
        # Legs keep half the planner's margin: the plan keeps all of it, so splitting a leg
        # a few times always gets there, and the other half is the aircraft's to wander in.
        keep_out = KeepOut.of_mission(mission, 0.5 * mission.no_fly_margin_m)
        self.generator = WaypointGenerator(params, mission.frame, mission.home, keep_out)
        # A peer is silent after 2 s without a state, but never after less wall time than the
        # link watch allows (at speed-up 8, 2 s is 0.25 s wall: a busy loop's hiccup).
        stale_s = max(MonitorConfig.stale_after_s, LINK_STALE_MIN_WALL_S * self.cfg.runtime.speedup)
        self.plans = PeerPlanBook(self.vid)
        self.sep = SeparationFeed(mission, self.vid, alt,
                                  loiter_radius_m=3.0 * self.cfg.mavlink.acceptance_radius_m,
                                  config=MonitorConfig(stale_after_s=stale_s))
        self.event("mission_loaded", mission=mission.name, source=mission.source,
                   targets=len(mission.targets), altitude_m=round(alt, 1))
        # Its own RTL and failsafe returns fly the layer too: the autopilot's parameter is set
        # (by the command loop, between uploads, once the link is up) and read back.
        if self.cfg.vehicle.set_rtl_altitude:
            self._rtl_want_m, self._rtl_timeouts = alt, 0
            self._command_wake.set()
        else:
            self.rtl_altitude = {"set": False, "asked_m": None}

    # --- events and state --------------------------------------------------------------------

    def event(self, kind: str, **fields: Any) -> None:
        """One log line per event that matters (for people); the same in the journal, exact,
        and as JSON on zenoh for the ground station and the run record."""
        t = self.mission_time()
        detail = " ".join(f"{k}={v}" for k, v in fields.items())
        log.info("%s %s%s", kind, detail, f" (t={t:.1f})" if t is not None else "")
        self._journal(kind, **fields)
        if self.network is not None and self.network.is_open:
            self.network.publish_event({"t": None if t is None else round(t, 2), "kind": kind,
                                        "vehicle": self.vid, **fields})

    def _journal(self, kind: str, **fields: Any) -> None:
        # `vehicle` is this daemon; an event's own `vehicle` (a market event about another
        # vehicle: lost, joined) is its `subject`.
        self.journal.write({"t": self.mission_time(), "clock_s": self.clock.now(),
                            "wall_s": time.time(), "kind": kind, "vehicle": self.vid,
                            "daemon_incarnation": self.incarnation,
                            **{("subject" if k == "vehicle" else k): v
                               for k, v in fields.items()}})

    def mission_time(self) -> float | None:
        if self.activated_at_s is None:
            return None
        return self.clock.now() - self.activated_at_s

    def position_ne(self) -> tuple[float, float] | None:
        tel = self.autopilot.telemetry
        if self.mission is None or not tel.has_position:
            return None
        p = self.mission.frame.to_local(tel.lat, tel.lon)
        return float(p[0]), float(p[1])

    def state(self) -> dict[str, Any]:
        tel = self.autopilot.telemetry
        gen = self.generator
        best = self.planning.best if self.planning else None

        def fin(x: float, nd: int = 1) -> float | None:
            return round(x, nd) if math.isfinite(x) else None

        t = self.mission_time()
        return {
            "vehicle": self.vid,
            "team": self.cfg.vehicle.team,
            "t": None if t is None else round(t, 2),
            "clock_s": round(self.clock.now(), 2),
            "mission": self.mission.name if self.mission else None,
            "active": self.active,
            "link": "up" if self.link_up else "down",
            "autopilot": self.autopilot.personality.value if self.autopilot.personality else None,
            "lat": fin(tel.lat, 7), "lon": fin(tel.lon, 7), "alt_m": fin(tel.alt_rel_m),
            # `lat`/`lon` are where the aircraft was at `fix_t`, not at `t`: a loaded process
            # hears its autopilot late and answers late, each wall second speed-up x late
            "fix_t": None if self._fix_t is None else round(self._fix_t, 2),
            "ground_speed_mps": fin(tel.ground_speed_mps), "heading_deg": fin(tel.heading_deg),
            "mode": tel.mode.value, "armed": tel.armed,
            "mission_item": tel.mission_current, "battery_percent": fin(tel.battery_percent),
            "tasks": list(self.view.tasks),
            "visited": sorted(self.visited),
            "coordinator": self.view.coordinator,
            "is_coordinator": self.view.is_coordinator,
            "epoch": self.view.epoch,
            "term": {"members": list(self.view.term_members), "listed": self.view.listed,
                     "converged": self.view.converged},
            "peers": sorted(self.peers),
            "roster": None if self.roster is None else sorted(self.roster),
            "current_waypoint": gen.current_index if gen and gen.active else None,
            "uploads": self.uploads,
            "sensor": {"reports": self.sensor_reports, "rejected": self.sensor_rejected},
            "upload_retries": self.upload_retries,
            "plan": None if best is None else {
                "order": list(best.task_order), "J": round(best.J, 2),
                "feasible": best.feasible,
                "committed": list(best.committed)},  # flown by the committed part, not `order`
            "planning": None if self.planning is None else {
                "ticks": self.planning.ticks, "generations": self.planning.generations,
                "cpu_s": round(self.planning.cpu_s, 3),
                "last_tick_ms": round(self.planning.last_tick_ms, 1),
                "idle_ticks": self.planning.idle_ticks},
            "loops": {n: r.published(self.clock.now()) for n, r in sorted(self.loops.items())},
            "incarnation": self.incarnation,
            "state_errors": list(self.state_dir.problems),  # what the state dir could not give
            "auth": None if self.key is None else self.key.fingerprint,
            "rejected": self.rejected(),
            "separation": None if self.sep is None else self.sep.published(
                tel, self.clock.now(), active=self.active),
            "rtl_altitude": self.rtl_altitude,
        }

    def rejected(self) -> dict[str, Any]:
        """Messages this daemon refused, by reason and subscriber: the network's (signature,
        replay, age, queue) and the market's (codec: malformed, oversized, wrong version)."""
        items = self.network.guard.items() if self.network is not None else []
        items += [(("market", reason), n) for reason, n in self.view.rejected.items()]
        items += [(("presence", reason), n) for reason, n in self._presence_refused.items()]
        if self.plans is not None:
            items += [(("plan", reason), n) for reason, n in self.plans.refused.items()]
        return summarise(items)

    # --- main --------------------------------------------------------------------------------

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._stop.set)
        self.network = Network(self.cfg.zenoh, self.cfg.vehicle.team, self.vid, loop)
        try:
            self.state_dir.prepare()
            self.stall.start()
            self.incarnation = self.state_dir.next_incarnation()
            self._journal("up", team=self.cfg.vehicle.team, speedup=self.cfg.runtime.speedup)
            self.network.guard = self._make_guard()
            if self.key is not None:
                log.info("team key loaded (fingerprint %s); every market message and command "
                         "is signed and checked", self.key.fingerprint)
            else:
                log.warning("security.authenticate = false: this team is NOT authenticated; "
                            "anyone on its network can command it")
            self.network.on_peer_state = self._on_peer_state
            self.network.on_peer_plan = self._on_peer_plan
            self.network.open()
            await self.start_mission()
            self.notifier.ready(f"{self.vid}: waiting for autopilot")
            log.info("ecops-companion %s (team %s) up; speed-up %g; incarnation %d", self.vid,
                     self.cfg.vehicle.team, self.cfg.runtime.speedup, self.incarnation)
            t = self.cfg.timing
            try:
                async with asyncio.TaskGroup() as tg:
                    self._tg = tg
                    self._spawn("shutdown", self._shutdown())
                    self._spawn("autopilot-link", self._autopilot_link())
                    self._spawn("autopilot-commands", self._autopilot_commands())
                    self._spawn("zenoh-pump", self._zenoh_pump())
                    self._spawn("coordination-10hz", self._every(
                        "coordination-10hz", t.coordination_hz, self._coordinate))
                    self._spawn("offline-5hz", self._every(
                        "offline-5hz", t.offline_planning_hz, self._offline))
                    self._spawn("waypoints-1hz", self._every(
                        "waypoints-1hz", t.waypoint_hz, self._waypoints))
                    self._spawn("online-planning", self._online_planning())
                    self._spawn("separation-2hz", self._every(
                        "separation-2hz", 1.0 / SEPARATION_PERIOD_S, self._separation))
                    self._spawn("watchdog", self._watchdog())
            except* Shutdown:
                pass
        finally:
            self.notifier.stopping()
            self._save_replay(final=True)
            self.stall.close()
            if self.worker is not None:
                self.worker.close()
            if self.network is not None:
                self.network.close()  # first: an open session hangs the process at exit
            # MAVSDK's C library may take its time to stop its threads: bounded wait.
            closer = threading.Thread(target=self.autopilot.close, name="mavsdk-close",
                                      daemon=True)
            closer.start()
            closer.join(MAVSDK_CLOSE_WALL_S)
            if closer.is_alive():
                log.warning("MAVSDK did not close within %.1f s; leaving it", MAVSDK_CLOSE_WALL_S)
            self.notifier.close()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
        log.info("ecops-companion %s stopped", self.vid)
        return 0

    def _operator_check(self, mission: Mission) -> OperatorCheck | None:
        """With a team key: how operator commands relayed by the other vehicles are checked
        (the operator's own frame inside, on an operator channel of this team, fresh)."""
        guard = self.network.guard if self.network is not None else None
        if guard is None or not guard.authenticated:
            return None
        team = self.cfg.vehicle.team
        channels = frozenset([zkey(team, "cmd", v.id) for v in mission.vehicles]
                             + [zkey(team, "cmd", "*"), zkey(team, "mission")])
        return operator_check(lambda proof: guard.check_operator(proof, channels))

    def _make_guard(self) -> Guard:
        """The signer and verifier of this life. The incarnation orders its signed frames after
        those of its former lives (the peers' replay windows); the replay windows of its former
        life come back from the state directory, so frames heard then (or stamped before this
        start) are not accepted again."""
        sec = self.cfg.security
        guard = Guard(self.key, self.vid, self.incarnation,
                      command_max_age_s=sec.command_max_age_s,
                      market_max_age_s=sec.market_max_age_s)
        if self.key is not None:
            records = self.state_dir.load_replay(parse_replay)
            if records is not None:
                guard.restore_replay(records)
                log.info("replay protection: %d senders restored from the state directory",
                         len(records))
        self._replay_saved = guard.replay_changes()
        self._replay_saved_mono = time.monotonic()
        return guard

    def _save_replay(self, *, final: bool = False) -> None:
        """Keep the replay windows in the state directory: soon after a sender is first heard
        (until saved it has no floor after a restart), else at most every
        `REPLAY_SAVE_WALL_S` while frames arrive, and at the end."""
        network = self.network
        if network is None or not network.guard.authenticated:
            return
        changes = network.guard.replay_changes()
        if changes == self._replay_saved:
            return
        new_sender = changes[1] != self._replay_saved[1]
        if not (final or new_sender
                or time.monotonic() - self._replay_saved_mono >= REPLAY_SAVE_WALL_S):
            return
        writing = self._replay_writing
        if writing is not None and writing.is_alive():
            if not final:
                return  # the one under way is a moment older; the next tick tries again
            writing.join(1.0)
        data = replay_json(network.guard.replay_records())
        self._replay_saved, self._replay_saved_mono = changes, time.monotonic()
        if final:
            self.state_dir.save_replay(data)
            return
        # Off the event loop: an fsync on a busy disk can take a second, and the loop must
        # keep the market's heartbeats going (a silent term for a presence timeout is lost).
        self._replay_writing = threading.Thread(target=self.state_dir.save_replay,
                                                args=(data,), name="replay-save", daemon=True)
        self._replay_writing.start()

    async def start_mission(self) -> None:
        """The mission at start, and the flight's progress if it is the flight in the state
        directory. A restart carries on whatever the config says: the config's mission, the
        same as the saved one, is not a new mission (a systemd restart had lost the visits,
        activation and claims of every flight whose config names its scenario). Only a
        different mission from the config starts a new flight (the former progress set aside
        as `progress.json.replaced`, with a warning)."""
        progress = self.state_dir.load_progress()
        saved = self.state_dir.load_mission(
            self._parse_saved,
            accept_prev=lambda m: progress is not None and m.name == progress.mission)
        mission, text = self._initial_mission
        new_flight = False
        if mission is None:
            if saved is not None:
                mission, text = saved[0], None
                log.info("mission %s from the state directory", mission.name)
        elif saved is not None and _same_mission(saved[0], mission):
            log.info("mission %s (config) is the one in the state directory: carrying on",
                     mission.name)
            text = None if saved[1] == text else text  # (re-saved if only the text differs)
        elif saved is None and progress is not None and progress.mission == mission.name:
            log.warning("no readable mission in the state directory; the config's mission %s "
                        "is the one of the flight in progress.json: carrying on", mission.name)
        else:
            new_flight = True
            if progress is not None:
                log.warning("the config's mission %s replaces the flight of mission %s in the "
                            "state directory (its progress set aside as "
                            "progress.json.replaced)", mission.name, progress.mission)
        if mission is not None:
            await self.load_mission(mission, text, new_flight=new_flight)
            if not new_flight and progress is not None:
                await self._restore(progress)
        self._report_state_problems()

    def _parse_saved(self, text: str, source: str) -> Mission:
        from ecops.scenario import parse_scenario

        mission = parse_scenario(text, source)
        mission.vehicle(self.vid)  # KeyError: not a mission for this vehicle
        return mission

    def _report_state_problems(self) -> None:
        """What the state directory could not be trusted with, as `state_error` events (the
        ERROR lines are logged where it was found)."""
        problems = self.state_dir.problems
        for text in problems[self._problems_told:]:
            self.event("state_error", problem=text)
        self._problems_told = len(problems)

    async def _restore(self, progress: Progress) -> None:
        """Carry on a flight after a restart: the mission clock, visits and claims saved in the
        state directory. Progress that does not fit (another mission, an activation the clocks
        put in the future) is not used: the daemon starts inactive with no claims, so it can
        fly nothing stale, and says why."""
        if self.mission is None or self.market is None or self.worker is None:
            return
        path = self.state_dir.root / "progress.json"
        if progress.mission != self.mission.name:
            self.state_dir.problem(f"{path}: of mission {progress.mission!r}, not "
                                   f"{self.mission.name!r}: not restored; starting inactive")
            return
        ago_s = progress.activated_ago_s()
        if not math.isfinite(ago_s) or ago_s < -RESTORE_CLOCK_SLACK_S:
            self.state_dir.problem(f"{path}: activated {-ago_s:.0f} s in the future by this "
                                   "machine's clocks: not restored; starting inactive")
            return
        flown_s = max(0.0, ago_s) * self.cfg.runtime.speedup
        if self.spec is not None and flown_s > self.spec.endurance_s:
            # No aircraft is still flying that flight: carrying on would fly a stale plan.
            log.warning("%s: the flight of mission %s was activated %.0f s ago (mission "
                        "time), beyond the vehicle's endurance of %.0f s: over, not restored; "
                        "load or activate a mission", path, progress.mission, flown_s,
                        self.spec.endurance_s)
            self.event("not_restored", mission=progress.mission, reason="over",
                       mission_time_s=round(flown_s, 1))
            return
        now = self.clock.now()
        self.active = True
        self.activated_at_s = now - max(0.0, ago_s) * self.cfg.runtime.speedup
        self._restored_at = now
        # In this boot's clocks: saved as they were, a reboot's first save paired the former
        # boot's CLOCK_MONOTONIC reading with this boot's id (the next restart then found the
        # activation days "in the future" and did not restore).
        self._activated_mono = (time.monotonic() - max(0.0, ago_s),
                                time.time() - max(0.0, ago_s))
        self.visited = dict(progress.visited)
        claims = {t: v for t, v in progress.claims.items() if t not in self.visited}
        await self.worker.run(self.market.restore, claims, sorted(self.visited))
        self._saved_claims = dict(claims)
        self.event("restored", mission=self.mission.name, visited=",".join(self.visited) or "-",
                   claims=",".join(sorted(claims)) or "-", incarnation=self.incarnation)

    def _save_progress(self) -> None:
        if self.mission is None or self._activated_mono is None:
            return
        self.state_dir.save_progress(Progress(
            mission=self.mission.name, activated_mono_s=self._activated_mono[0],
            activated_unix_s=self._activated_mono[1], boot_id=boot_id(),
            visited=dict(self.visited), claims=dict(self._saved_claims)))

    def _log_summary(self) -> None:
        p = self.planning
        if p is None or p.ticks == 0:
            return
        ms = sorted(self.upload_ms)
        log.info("summary: planning %d ticks, %d generations, %.2f s CPU (%.1f ms/tick), "
                 "%d ticks skipped converged; %d uploads (median %.0f ms); visited %s",
                 p.ticks, p.generations, p.cpu_s, 1000 * p.cpu_s / p.ticks, p.idle_ticks,
                 self.uploads, ms[len(ms) // 2] if ms else math.nan,
                 ",".join(self.visited) or "-")

    def _spawn(self, name: str, coro: Awaitable[None]) -> None:
        assert self._tg is not None
        self._tg.create_task(coro, name=name)  # type: ignore[arg-type]

    async def _shutdown(self) -> None:
        await self._stop.wait()
        log.info("stopping on signal")
        self.notifier.stopping()  # shutdown has begun (sent again on the way out; harmless)
        self._log_summary()  # now: the hard stop below may end the process before the end
        self._save_replay(final=True)
        # Cancelling MAVSDK's telemetry streams calls into its C library from the loop, and on
        # a loaded CPU that has been seen to block for good. SIGTERM must still end us within
        # 2 s with the zenoh session closed, so a thread holds the deadline.
        threading.Thread(target=self._hard_stop, name="hard-stop", daemon=True).start()
        raise Shutdown

    def _hard_stop(self) -> None:
        time.sleep(HARD_STOP_WALL_S)
        log.warning("shutdown stuck after %.1f s; closing zenoh and exiting", HARD_STOP_WALL_S)
        if self.network is not None:
            self.network.close()
        logging.shutdown()
        os._exit(0)

    async def _every(self, name: str, hz: float, body: Callable[[float], Awaitable[None]]) -> None:
        """Fixed-rate timer in sim time; a late tick is run once, missed ones are skipped."""
        period = 1.0 / hz
        next_t = self.clock.now()
        rate = self.loops[name] = LoopRate(period)
        due = next_t  # when this tick was due, before a late one moved the schedule on
        while True:
            self._beats[name] = time.monotonic()
            now = self.clock.now()
            rate.started(due, now)
            try:
                await body(now)
            except (AutopilotError, ValueError, KeyError) as exc:
                log.warning("%s: %s", name, exc)
            except Exception:  # a bug in one tick must not bring the aircraft's daemon down
                log.exception("%s failed", name)
            next_t += period
            due = next_t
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

    def _on_position_fix(self, tel: Telemetry) -> None:
        """Every position report of an active flight goes on the visit track, with the
        mission time it arrived at."""
        t = self.mission_time()
        self._fix_t = t
        if t is None or self.mission is None or not self.active or not tel.has_position:
            return
        p = self.mission.frame.to_local(tel.lat, tel.lon)
        self._track.add(t, (float(p[0]), float(p[1])))

    def _check_stopped(self) -> bool:
        """Whether this process was stopped for longer than the team needs to see it gone and
        the market has not yet been told (see `_coordinate`). Then what it flew for is stale —
        the team has re-auctioned it — so from the first moment it runs again it flies for
        nothing and neither rejoins nor uploads its old plan until the market has spoken."""
        if self._resume_pending:
            return True
        stopped_wall_s = self.stall.peek()
        if stopped_wall_s <= self.cfg.zenoh.lease_s:
            return False
        self._mark_stopped(stopped_wall_s)
        return True

    def _mark_stopped(self, stopped_wall_s: float) -> None:
        """The stop is said (`resumed`) by whichever loop measures it first: the market hears
        of it only at its next step, which may wait for the worker to finish what it was doing
        when the process stopped."""
        if self._resume_pending:
            return
        self._resume_pending = True
        self.event("resumed", stopped_s=round(stopped_wall_s * self.cfg.runtime.speedup, 2))
        self._rejoin = False
        self._pending = None
        if self.view.tasks:
            self.view = MarketView(coordinator=self.view.coordinator, epoch=self.view.epoch,
                                   activated=self.view.activated)
            self.event("allocation", tasks="-")

    def _set_link(self, up: bool, *, reason: str) -> None:
        self._check_stopped()
        if up == self.link_up:
            return
        self.link_up = up
        if not up:
            self.event("dropout", cause=f"no {reason}")
            self._dropout_said = True
            return
        # Every `dropout` is followed by its `link_back`, before activation too (a loaded CPU
        # starts the telemetry streams late enough for one); only a flight rejoins.
        flying = self.generator is not None and self.generator.active
        if self._dropout_said or flying:
            self.event("link_back")
        if flying:
            self._rejoin = True
            self._rejoin_until = self.clock.now() + FAILSAFE_GRACE_S
        self._command_wake.set()

    async def _autopilot_commands(self) -> None:
        while True:
            await self._command_wake.wait()
            self._command_wake.clear()
            if not self.link_up or self._check_stopped():
                continue
            if self._rejoin and self.generator is not None:
                self._rejoin = False
                pos = self.position_ne()
                mission = self.generator.rejoin(self.clock.now(), pos) if pos else None
                if mission is not None:
                    self._pending = mission
                    self._need_auto = True
                    self.event("rejoin", current=mission.current_index,
                               late_s=round(self.generator.time_shift_s - self._shift_seen, 1))
            if self._rtl_want_m is not None:
                await self._set_rtl_altitude(self._rtl_want_m)
            pending = self._pending
            try:
                if pending is not None:
                    t0 = time.monotonic()
                    # At the height the separation rule commands; its own re-upload (the same
                    # route) keeps the autopilot's active item.
                    keep, self._sep_keep = self._sep_keep, None
                    item = keep[1] if keep is not None and keep[0] is pending else 1
                    raw = [pending]  # what `_refreshed` made, before its height
                    done = await self.autopilot.upload(
                        self._at_height(pending), on_retry=self._upload_retry,
                        refresh=functools.partial(self._refreshed_at_height, pending, raw),
                        current_item=item)
                    self.upload_ms.append(1000 * (time.monotonic() - t0))
                    self.uploads += 1
                    if self._pending is pending or self._pending is raw[0]:
                        self._pending = None
                    sent = done.mission
                    if self.sep is not None:
                        self.sep.uploaded(sent, done.current_item)
                    self.event("upload", current=sent.current_index,
                               lat=round(sent.current.lat, 6),
                               lon=round(sent.current.lon, 6), alt_m=round(sent.current.alt_m, 1),
                               item=done.current_item, retries=done.retries)
                if self._need_auto and self._pending is None:
                    await self.autopilot.set_mode(FlightMode.AUTO)
                    self._need_auto = False
                    self.event("mode", mode="auto")
            except AutopilotError as exc:
                log.warning("autopilot command failed: %s", exc)
                if (isinstance(exc, AutopilotTimeout) and pending is not None
                        and self._pending is pending):
                    self._pending = self._refreshed(pending)
                await asyncio.sleep(0.5)
                self._command_wake.set()
            if self._pending is not None or self._need_auto:
                self._command_wake.set()

    async def _set_rtl_altitude(self, alt_m: float) -> None:
        """Set the autopilot's RTL altitude to `alt_m` and read it back: `rtl_altitude_set`,
        or `rtl_altitude_mismatch` and a WARNING when it reads back otherwise or the autopilot
        refuses or has no such parameter. Link down: tried again when it is back; a timeout:
        up to RTL_ALTITUDE_ATTEMPTS times."""
        try:
            r = await self.autopilot.set_rtl_altitude(alt_m)
        except NotConnected:
            return  # the link's return wakes the command loop again
        except AutopilotTimeout as exc:
            self._rtl_timeouts += 1
            if self._rtl_timeouts < RTL_ALTITUDE_ATTEMPTS:
                log.warning("RTL altitude: %s (attempt %d of %d)", exc, self._rtl_timeouts,
                            RTL_ALTITUDE_ATTEMPTS)
                self._command_wake.set()
                return
            self._rtl_failed(alt_m, str(exc))
            return
        except AutopilotError as exc:
            self._rtl_failed(alt_m, str(exc))
            return
        if self._rtl_want_m == alt_m:
            self._rtl_want_m = None
        fields = {"param": r.param, "alt_m": round(alt_m, 2),
                  "read_m": None if r.read_m is None else round(r.read_m, 2),
                  "before_m": None if r.before_m is None else round(r.before_m, 2)}
        self.rtl_altitude = {"set": True, "asked_m": fields["alt_m"], "ok": r.matches,
                             "param": r.param, "read_m": fields["read_m"],
                             "before_m": fields["before_m"], "error": None}
        if r.matches:
            self.event("rtl_altitude_set", **fields)
            return
        log.warning("the autopilot's %s reads back %s, not the altitude layer %g m: its own RTL "
                    "and failsafe returns may not keep separation", r.param,
                    "-1 (the current altitude)" if r.read_m is None else f"{r.read_m:g} m",
                    alt_m)
        self.event("rtl_altitude_mismatch", **fields, error=None)

    def _rtl_failed(self, alt_m: float, error: str) -> None:
        if self._rtl_want_m == alt_m:
            self._rtl_want_m = None
        log.warning("cannot set the autopilot's RTL altitude to the altitude layer %g m: %s; "
                    "its own RTL and failsafe returns may not keep separation", alt_m, error)
        self.rtl_altitude = {"set": True, "asked_m": round(alt_m, 2), "ok": False,
                             "param": None, "read_m": None, "before_m": None, "error": error}
        self.event("rtl_altitude_mismatch", alt_m=round(alt_m, 2), param=None, read_m=None,
                   before_m=None, error=error)

    def _at_height(self, mission: FourItemMission) -> FourItemMission:
        return mission if self.sep is None else self.sep.for_upload(mission)

    def _refreshed_at_height(self, stale: FourItemMission,
                             raw: list[FourItemMission]) -> FourItemMission:
        raw[0] = self._refreshed(stale)
        return self._at_height(raw[0])

    def _refreshed(self, stale: FourItemMission) -> FourItemMission:
        """The mission to send after an upload timed out: made again for where the vehicle is
        now, as after a dropout (`WaypointGenerator.rejoin`). At 20 % loss the attempts took
        30 s; the aircraft flew the old mission's Next and turned for Home, and the mission
        it finally got sent it back to a waypoint it had passed, while its target's planned
        time ran out (it was given up as missed 64 m from it)."""
        gen, pos = self.generator, self.position_ne()
        if gen is None or pos is None or not gen.active:
            return stale
        mission = gen.rejoin(self.clock.now(), pos)
        if mission is None:
            return stale
        self._pending = mission
        self.event("upload_refreshed", current=mission.current_index,
                   was=stale.current_index, late_s=round(gen.time_shift_s - self._shift_seen, 1))
        return mission

    def _upload_retry(self, step: str, attempt: int, error: AutopilotError) -> None:
        self.upload_retries += 1
        self.event("upload_retry", step=step, attempt=attempt, error=str(error),
                   total=self.upload_retries)

    def _send(self, mission: FourItemMission) -> None:
        self._pending = mission
        self._command_wake.set()

    # --- separation --------------------------------------------------------------------------

    def _on_peer_state(self, state: WireState) -> None:
        """A peer's state (on the loop, as it arrives): to the separation monitor."""
        if self.sep is not None and (self.roster is None or state.vehicle in self.roster):
            self.sep.peer(state, self.clock.now())

    def _on_peer_plan(self, msg: WirePlan) -> None:
        """A peer's plan (on the loop, as it arrives): its committed part to the book the
        planner keeps clear of. Mission time on both sides (the message's times are the
        peer's mission time, `mission_time()` is ours; both count from the activation).
        Refused ones are counted (`rejected`: plan/stale, plan/malformed); a newer plan that
        commits to nothing ahead (the peer's plan is flown) drops the one kept."""
        book, mission, now = self.plans, self.mission, self.mission_time()
        if (book is None or mission is None or now is None or self.roster is None
                or msg.vehicle not in self.roster):
            return  # before activation plans are not commitments; strangers are not peers
        try:
            plan = peer_plan(msg, mission.frame, mission.layer_height_m(msg.vehicle))
        except ValueError as exc:
            book.refused[PLAN_MALFORMED] += 1
            self._plan_refused(msg.vehicle, PLAN_MALFORMED, str(exc))
            return
        if plan is None:
            return
        reason = book.offer(plan, now)
        if reason in book.refused:  # (taken, or ended: a plan flown, nothing committed ahead)
            self._plan_refused(msg.vehicle, reason, f"sent at t={plan.sent_s:.1f}")

    def _plan_refused(self, vehicle: str, reason: str, why: str) -> None:
        assert self.plans is not None
        n = self.plans.refused[reason]
        if n & (n - 1) == 0:
            log.warning("ignored the plan of %r: %s: %s (%d %s so far)", vehicle[:64], reason,
                        why[:200], n, reason)

    def _peer_paths(self) -> tuple[tuple[TimedPath, ...] | None, float | None]:
        """The peers' committed plans still ahead (mission time) and the height this vehicle
        flies at, for the planner; (None, None) before activation."""
        now = self.mission_time()
        if self.plans is None or now is None or not self.active:
            return None, None
        alt = self.sep.commanded_alt_m if self.sep is not None else None
        return self.plans.paths(now), alt

    async def _separation(self, now: float) -> None:
        """Every `SEPARATION_PERIOD_S` (sim): the state out (peers' monitors need >= 2 Hz),
        then the separation rule on its own clock; a changed commanded height re-uploads the
        mission the autopilot flies (same route, same active item) at that height."""
        sep = self.sep
        if sep is not None:
            tel = self.autopilot.telemetry
            sep.own(tel, now, active=self.active)
            _actions, events = sep.tick(now)  # the actions change `sep.commanded_alt_m`
            for ev in events:
                peer = ev.data.get("peer") if ev.kind == "conflict_predicted" else None
                more = sep.describe(peer) if isinstance(peer, str) else {}
                self.event(event_kind(ev), **event_fields(ev), **more)
            item = sep.reupload_item(tel)
            if (item is not None and sep.flown is not None and self._pending is None
                    and self.link_up and not self._rejoin and not self._check_stopped()):
                self._pending = sep.flown
                self._sep_keep = (sep.flown, item)
                self._command_wake.set()
        if self.network is not None:
            self.network.publish_state(self.state())

    # --- zenoh -------------------------------------------------------------------------------

    async def _zenoh_pump(self) -> None:
        assert self.network is not None
        inbox = self.network.inbox
        while True:
            item = await inbox.get()
            self._beats["zenoh-pump"] = time.monotonic()
            if isinstance(item, MarketBytes):
                if len(self._inbox) < MAX_INBOX:
                    self._inbox.append((item.sender, item.payload))
                else:
                    self.network.guard.reject("market", "overflow", "inbox full", item.sender)
            elif isinstance(item, PeerPresence):
                self._on_presence(item)
            elif isinstance(item, MissionText):
                await self._load_text(item.scenario, f"zenoh:{item.sender}", item.frame)
            elif isinstance(item, SensorBytes):
                await self._on_sensor(item)
            elif isinstance(item, Command):
                try:
                    answer = await self._command(item.body, item.frame)
                except Exception as exc:  # the ground station gets an answer whatever happens
                    log.exception("command %s failed", item.name)
                    answer = {"vehicle": self.vid, "cmd": item.name, "ok": False,
                              "error": f"internal error: {exc}"}
                item.reply(answer)

    def _on_presence(self, item: PeerPresence) -> None:
        """A presence token came or went. Tokens cannot be signed, so a stranger can declare
        hundreds: with a mission only its vehicles are peers (the others are counted as
        `presence: stranger`); before one, at most MAX_PEERS names are kept (`overflow`);
        `peer` lines are rate-limited either way, and the ignored ones logged at powers of
        two."""
        v = item.vehicle
        if v == self.vid or item.alive == (v in self.peers):
            return
        if not VEHICLE_ID.fullmatch(v):  # never a vehicle's id (and not to be logged raw)
            self._refuse_presence("malformed", v, "not a vehicle id")
            return
        if self.roster is not None and v not in self.roster:
            self._refuse_presence("stranger", v, f"not a vehicle of mission "
                                  f"{self.mission.name if self.mission else '?'}")
            return
        if item.alive and self.roster is None and len(self.peers) >= MAX_PEERS:
            self._refuse_presence("overflow", v, f"{MAX_PEERS} peers already, and no mission "
                                  "to say who the team is")
            return
        (self.peers.add if item.alive else self.peers.discard)(v)
        if not item.alive and self.sep is not None:
            self.sep.lost(v, self.clock.now())
        self._presence_dirty = True
        self._peer_line(v, item.alive)

    def _refuse_presence(self, reason: str, vehicle: str, why: str) -> None:
        self._presence_refused[reason] += 1
        n = self._presence_refused[reason]
        if n & (n - 1) == 0:
            log.warning("ignored the presence token of %r: %s (%d %s so far)", vehicle[:64],
                        why, n, reason)

    def _peer_line(self, vehicle: str, alive: bool) -> None:
        now = time.monotonic()
        if now - self._peer_window_t0 >= PEER_LOG_WINDOW_S:
            self._flush_peer_lines()
            self._peer_window_t0, self._peer_lines = now, 0
        if self._peer_lines < PEER_LOG_MAX:
            self._peer_lines += 1
            self.event("peer", peer=vehicle, alive=alive)
        else:
            self._peer_unlogged += 1

    def _flush_peer_lines(self) -> None:
        if self._peer_unlogged:
            log.warning("%d more presence changes not logged (at most %d per %.0f s); peers "
                        "now %d", self._peer_unlogged, PEER_LOG_MAX, PEER_LOG_WINDOW_S,
                        len(self.peers))
            self._peer_unlogged = 0

    async def _load_text(self, text: str, source: str, proof: bytes = b"") -> dict[str, Any]:
        from ecops.scenario import parse_scenario  # only needed when a mission arrives

        try:
            mission = parse_scenario(text, source)
            if self.mission is not None and mission == self.mission:
                return {"ok": True, "mission": mission.name, "known": True}
            await self.load_mission(mission, text, proof=proof)
        except ValueError as exc:
            log.warning("mission rejected: %s", exc)
            return {"ok": False, "error": str(exc)}
        return {"ok": True, "mission": mission.name}

    async def _command(self, body: dict[str, Any], frame: bytes = b"") -> dict[str, Any]:
        """A ground-station command; `frame`: the signed frame it came in, relayed to the team
        with the market commands it starts (their proof)."""
        name = str(body.get("cmd", ""))
        base = {"vehicle": self.vid, "cmd": name}
        if name == "activate":
            if self.mission is None or self.market is None or self.worker is None:
                return {**base, "ok": False, "error": "no mission loaded"}
            self._activate("groundstation")
            # The answer does not wait for the worker: it may be in a market step or a
            # departure batch for seconds on a loaded machine, past the ground station's
            # timeout. The vehicle is active (and its progress saved) already; the team's
            # activation goes out on the worker's next turn.
            if self._tg is not None:
                self._spawn("market-activate", self._market_activate(frame))
            else:
                await self._market_activate(frame)
            return {**base, "ok": True, "t": self.mission_time()}
        if name == "mission_load":
            return {**base, **await self._load_text(str(body.get("scenario", "")),
                                                   "groundstation", frame)}
        if name == "status":
            return {**base, "ok": True, "state": self.state()}
        if name == "target_add":
            return {**base, **await self._add_target(body, frame)}
        if name == "ping":
            return {**base, "ok": True}
        return {**base, "ok": False, "error": f"unknown command {name!r}"}

    async def _market_activate(self, frame: bytes) -> None:
        """Tell the market node the operator activated the mission (relayed with `frame`)."""
        if self.market is None or self.worker is None:
            return
        try:
            await self.worker.run(self.market.activate, frame)
        except Exception:  # the vehicle flies on; the coordinator's activation reaches the rest
            log.exception("the market did not take the activation")

    def _activate(self, source: str) -> None:
        if self.active:
            return
        self.active = True
        self.activated_at_s = self.clock.now()
        self._activated_mono = (time.monotonic(), time.time())
        assert self.mission is not None
        self.event("activated", mission=self.mission.name, source=source)
        self._save_progress()

    async def _add_target(self, body: dict[str, Any], proof: bytes = b"") -> dict[str, Any]:
        if self.mission is None or self.market is None or self.worker is None:
            return {"ok": False, "error": "no mission loaded"}
        try:
            tid = str(body["id"])
            lat, lon = float(body["lat"]), float(body["lon"])
            reward = float(body.get("reward", 100.0))
            window = body.get("window_s")
            window_s = None if window is None else (float(window[0]), float(window[1]))
            vn, ve = body.get("velocity_mps", (0.0, 0.0))
            ne = self.mission.frame.to_local(lat, lon)
            if not Polygon(self.mission.field_ne).covers(Point(float(ne[0]), float(ne[1]))):
                raise ValueError(f"({lat:.7f}, {lon:.7f}) is outside the field")
            spec = TaskSpec(id=tid, lat=lat, lon=lon, north_m=float(ne[0]),
                            east_m=float(ne[1]), reward=reward, window_s=window_s,
                            velocity_mps=(float(vn), float(ve)))
            now = self.mission_time()
            if spec.velocity_mps != (0.0, 0.0) and now is not None and now > 0.0:
                # The operator says where a moving target is *now*; a task's position is
                # where it was at t = 0 (what `position_at` extrapolates from).
                seen = target_of(spec).observed(now, (spec.north_m, spec.east_m),
                                                spec.velocity_mps, self.mission.frame)
                spec = spec_of(seen)
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            return {"ok": False, "error": f"bad target: {exc}"}
        if tid in self.visited or any(t.id == tid and not t.is_popup
                                      for t in self.mission.targets):
            return {"ok": True, "known": True}
        if await self.worker.run(self.market.knows, tid):
            return {"ok": True, "known": True}
        await self.worker.run(self.market.add_target, spec, proof)
        self.event("target_added", target=tid, lat=round(lat, 7), lon=round(lon, 7))
        return {"ok": True}

    async def _on_sensor(self, item: SensorBytes) -> None:
        """A sensor report: update the planner's prediction of that target (SPEC 2.2, 2.4)."""
        try:
            rep = decode_report(item.payload, item.target)
        except SensorError as exc:
            self.sensor_rejected += 1
            # At most one line every 10 s (wall): a flood of junk must not flood the log.
            if time.monotonic() - self._sensor_last_warn >= 10.0:
                self._sensor_last_warn = time.monotonic()
                log.warning("sensor report on %s rejected (%d so far): %s", item.target,
                            self.sensor_rejected, exc)
            return
        mission, worker, planning = self.mission, self.worker, self.planning
        if mission is None or worker is None or planning is None or rep.target in self.visited:
            return
        ne = mission.frame.to_local(rep.lat, rep.lon)
        pos = (float(ne[0]), float(ne[1]))
        valuer = planning.valuer
        outcome = await worker.run(valuer.report_target, rep.target, rep.t_s, pos,
                                   rep.velocity_mps)
        if outcome != "updated":
            log.debug("sensor report of %s ignored: %s", rep.target, outcome)
            return
        self.sensor_reports += 1
        before = self.reported.get(rep.target)
        self.reported[rep.target] = await worker.run(valuer.planner.known_target, rep.target)
        if before is None or math.dist(before.velocity_mps, rep.velocity_mps) > 0.5:
            self.event("sensor_track", target=rep.target, t_report=round(rep.t_s, 1),
                       velocity_mps=[round(v, 2) for v in rep.velocity_mps])

    # --- behaviours --------------------------------------------------------------------------

    async def _coordinate(self, now: float) -> None:
        """10 Hz: the trading protocol (SPEC 2.1), and target visits from telemetry."""
        self._save_replay()
        market, worker, network = self.market, self.worker, self.network
        if market is None or worker is None or network is None:
            return
        # First the stop, then the time: a stop can begin anywhere, also after this tick read
        # `now`, and the market must not date its resume (and the listening that follows it)
        # before the stop ended — it would claim a term the moment it runs again.
        stopped_wall_s = self.stall.take()
        now = self.clock.now()
        if stopped_wall_s > self.cfg.zenoh.lease_s:
            self._mark_stopped(stopped_wall_s)  # what this vehicle flew for is stale
        self._check_visits()
        inbox, self._inbox = self._inbox, []
        alive = frozenset(self.peers | {self.vid}) if self._presence_dirty else None
        self._presence_dirty = False
        visited, self._visited_q = self._visited_q, []
        stopped_s = stopped_wall_s * self.cfg.runtime.speedup
        out, view = await worker.run(market.step, inbox, alive, visited, now, stopped_s)
        if self.stall.peek() > self.cfg.zenoh.lease_s:
            # Stopped while the step ran: what it decided predates the stop, so it is neither
            # sent nor flown (a lost burst to the team); the next step tells the market.
            self._check_stopped()
            return
        self._resume_pending = False  # the market knows now
        if market is not self.market:
            return  # a new mission replaced this one meanwhile
        for payload in out:
            network.publish_market(payload)
        old, self.view = self.view, view
        if view.tasks != old.tasks:
            self.event("allocation", tasks=",".join(view.tasks) or "-")
            self._saved_claims = {t: view.versions[t] for t in view.tasks if t in view.versions}
            self._save_progress()
        if view.coordinator != old.coordinator:
            self.event("coordinator", coordinator=view.coordinator, epoch=view.epoch,
                       me=view.is_coordinator)
        for ev in view.events:
            if ev.kind == "round" and not ev.data.get("trades"):
                continue  # a quiet trading round every second or two: not worth a line
            # The worker may have run a long step (a lone coordinator's whole auction): the
            # market's own time of the event is kept too, as mission time.
            at = {} if self.activated_at_s is None else {
                "t_market": round(ev.t_s - self.activated_at_s, 2)}
            # `node`: this daemon (the event's own `vehicle`, if any, overrides the sender's)
            self.event(f"market_{ev.kind}", **at, node=self.vid,
                       **{k: _plain(v) for k, v in ev.data.items()})
        for ack in view.acks:
            log.info("operator command taken: %s (ok=%s)", ack.detail, ack.ok)
        if view.activated and not self.active:
            self._activate("team")

    def _check_visits(self) -> None:
        """A target counts as visited when the track since the last check passes within the
        visit radius: every position report is judged (`VisitTrack`), however long the
        checks are apart."""
        pos = self.position_ne()
        t = self.mission_time()
        if pos is None or self.mission is None or t is None or not self.active:
            self._track.reset()
            return
        if self._track.pending == 0:
            self._track.add(t, pos)  # no report since the last check: where it is now
        mission = self.mission

        def position_at(tid: str, t_s: float) -> tuple[float, float] | None:
            spec = self.view.specs.get(tid)
            if tid in self.reported:
                target = self.reported[tid]
            elif spec is not None:
                target = target_of(spec)
            else:
                try:
                    target = mission.target(tid)
                except KeyError:
                    return None
            return target.position_at(t_s)

        todo = [tid for tid in self.view.tasks if tid not in self.visited]
        visits = self._track.judge(todo, position_at, mission.visit_radius_m)
        for visit in visits:
            self.visited[visit.target] = visit.t_s
            if self.generator is not None:
                self.generator.note_visit(position_at(visit.target, visit.t_s) or pos)
            self._visited_q.append(visit.target)
            self.event("visited", target=visit.target, t_visit=round(visit.t_s, 2))
        if visits:
            self._save_progress()  # before the team hears of it: never flown twice

    def _vehicle_state(self, t_s: float) -> VehicleState | None:
        pos = self.position_ne()
        if pos is None or self.spec is None:
            return None
        hdg = self.autopilot.telemetry.heading_deg
        heading = math.radians(hdg) % (2 * math.pi) if math.isfinite(hdg) else 0.0
        return VehicleState(pos[0], pos[1], heading, t_s, fuel_left(t_s, self.spec.endurance_s))

    async def _offline(self, now: float) -> None:
        """5 Hz before activation: plan from where the vehicle holds, as if starting now."""
        if self.active or self.planning is None:
            return
        start = self._vehicle_state(0.0)
        if start is None:
            return
        # Plan from one point of the holding pattern: re-rooting at every tick would re-lay the
        # whole population from a new heading 5 times a second and it would never converge.
        root = self.planning.state_of_root()
        far = math.hypot(start.north_m - root.north_m, start.east_m - root.east_m) > 250.0
        reroot = start if far or not self._offline_rooted else None
        self._offline_rooted = True
        await self.planning.tick(1.0 / self.cfg.timing.offline_planning_hz, reroot=reroot)

    async def _waypoints(self, now: float) -> None:
        """1 Hz: the waypoint behaviour (SPEC 2.2), then on-line planning from the commit point."""
        if time.monotonic() - self._peer_window_t0 >= PEER_LOG_WINDOW_S:
            self._flush_peer_lines()
        if self.network is not None and time.monotonic() - self._last_save >= STATE_SAVE_WALL_S:
            self._last_save = time.monotonic()
            self.state_dir.save_state(self.state())
        gen, planning = self.generator, self.planning
        if gen is None or planning is None or self.spec is None or self._check_stopped():
            return
        if not self.active or self.activated_at_s is None:
            if planning.best is not None and self.network is not None:
                self._publish_plan(planning.best.trajectory, "offline", planning.best)
            return
        t0 = self.activated_at_s
        period = 1.0 / self.cfg.timing.waypoint_hz
        if not gen.active:
            # Activation: the first plan starts where the vehicle is now, once the team has
            # given this vehicle a task (or has had a while to: a vehicle may get none).
            hold_from = t0 if self._restored_at is None else self._restored_at
            if not self.view.tasks and now - hold_from < ALLOCATION_WAIT_S:
                return
            start = self._vehicle_state(now - t0)
            if start is None or planning.busy:  # (a busy planner would hand back an old plan)
                return
            peers, own_alt = self._peer_paths()
            result = await planning.tick(period, depart=start, peers=peers, own_alt_m=own_alt)
            pos = self.position_ne()
            if result is None or pos is None or not self.link_up:
                return
            self._apply(gen.tick(self.clock.now(), pos, result.trajectory.shifted(t0)), result)
            self._need_auto = True
            self._command_wake.set()
        elif self.link_up:
            self._failsafe_check(now)
            self._ran_out_check(now)
            self._check_visits()  # the generator hears of a visit before it moves Current
            pos = self.position_ne()
            best = planning.best
            if pos is not None:
                evolving = best.trajectory.shifted(t0) if best is not None else None
                self._apply(gen.tick(now, pos, evolving), best)
        self._plan_wake.set()

    async def _online_planning(self) -> None:
        """On-line planning from the commit point, woken by each waypoint tick. It runs on the
        worker behind the market's steps, so it has a task of its own: a waypoint tick that
        waited for it would come tens of seconds (sim) late on a busy CPU, and between two
        such ticks the aircraft flies Current, Next and turns for Home."""
        while True:
            await self._plan_wake.wait()
            self._plan_wake.clear()
            try:
                await self._plan_online()
            except (ValueError, KeyError) as exc:
                log.warning("online-planning: %s", exc)
            except Exception:  # a bug in one step must not bring the aircraft's daemon down
                log.exception("online-planning failed")

    async def _plan_online(self) -> None:
        """One on-line planning step: the missed rule, then the planner re-timed and re-rooted
        as the waypoint generator now stands, then evolved for one tick's budget."""
        gen, planning = self.generator, self.planning
        t0 = self.activated_at_s
        if (gen is None or planning is None or self.spec is None or t0 is None
                or not self.active or not gen.active or planning.busy
                or self._check_stopped()):
            return  # (a busy planner would skip the tick and lose its re-rooting)
        now = self.clock.now()
        period = 1.0 / self.cfg.timing.waypoint_hz
        # The planner follows the committed trajectory: re-timed when the vehicle ran late,
        # re-rooted at the commit point when it moved.
        retime = None
        shift = gen.time_shift_s - self._shift_seen
        if shift != 0.0:
            self._shift_seen = gen.time_shift_s
            retime = planning.state_of_root().t_s + shift
            self._plan_visits = {t: v + shift for t, v in self._plan_visits.items()}
        cp = gen.commit_point()
        reroot = None
        if cp is not None and cp != self._rooted_cp:
            self._rooted_cp = cp
            t_cp = cp.t_s - t0
            reroot = VehicleState(cp.ne[0], cp.ne[1], cp.heading_rad, t_cp,
                                  fuel_left(t_cp, self.spec.endurance_s))
        if self.worker is not None:
            # Late by the plan's own measure (the waypoint generator re-times the plan only at
            # a re-commit or a rejoin): a vehicle still on its way is not given up on for being
            # late. A re-timing the planner has not followed yet (below) counts too: a rejoin
            # had just shifted the plan by 17 s, and the target was called missed 0.4 s later.
            # Not once its plan is flown (Current is home: the lag would grow for ever) and not
            # beyond `MISSED_LAG_MAX_S`.
            here = self.position_ne()
            lag = 0.0
            flown = gen.waypoints
            if here is not None and flown is not None and gen.current_index < len(flown) - 1:
                lag = min(MISSED_LAG_MAX_S, max(0.0, gen.lag_s(now, here)))
            missed = await self.worker.run(planning.valuer.take_back_overdue,
                                           now - t0 - lag - shift, MISSED_VISIT_S,
                                           frozenset(self.visited))
            for tid in missed:
                self.event("visit_missed", target=tid)
        peers, own_alt = self._peer_paths()
        await planning.tick(period, reroot=reroot, retime_s=retime,
                            visits=self._plan_visits if reroot is not None else None,
                            peers=peers, own_alt_m=own_alt)

    def _failsafe_check(self, now: float) -> None:
        """The autopilot's link-loss failsafe may fire late, after the link is back (it counts
        our heartbeats, 1 Hz wall = 10 s sim at speed-up 10): an RTL/LOITER the daemon did not
        ask for, seen within `FAILSAFE_GRACE_S` of a link_back (or of the autopilot's failsafe
        text), is taken back (rejoin again) as soon as no upload is in flight. Mode changes
        first seen later are someone else's (the pilot's) and are left alone."""
        tel = self.autopilot.telemetry
        if tel.failsafe_texts != self._failsafe_texts:
            # The autopilot says its failsafe fired although our link looked up (it missed our
            # heartbeats on a lossy link): the same grace as after a link_back.
            self._failsafe_texts = tel.failsafe_texts
            self._rejoin_until = max(self._rejoin_until, now + FAILSAFE_GRACE_S)
            self.event("autopilot_failsafe", text=tel.last_failsafe_text)
        mode = tel.mode
        off = mode in (FlightMode.RTL, FlightMode.LOITER)
        self._off_auto_ticks = self._off_auto_ticks + 1 if off else 0
        if not off:
            self._failsafe_owed = False
        elif now < self._rejoin_until and self._off_auto_ticks >= 2:
            # Seen within the grace: the failsafe's doing, taken back however long an upload
            # in flight holds the take-back up (on a lossy link one can take past the grace,
            # and the aircraft then circled home with its task for five minutes).
            self._failsafe_owed = True
        if (self._failsafe_owed and not self._rejoin and not self._need_auto
                and self._pending is None):
            self._failsafe_owed = False
            self._off_auto_ticks = 0
            self.event("failsafe_mode", mode=mode.value)
            self._rejoin = True
            self._command_wake.set()

    def _ran_out_check(self, now: float) -> None:
        """A vehicle never circles home with its plan unflown (`RanOutWatch`): the mission is
        made again from where it is (a rejoin)."""
        gen, tel = self.generator, self.autopilot.telemetry
        if gen is None or gen.waypoints is None or self._pending is not None or self._rejoin:
            self._ran_out.since_s = None
            return
        plan_left = gen.current_index < len(gen.waypoints) - 1 and any(
            t not in self.visited for t in self.view.tasks)
        on_final_home = tel.mode is FlightMode.AUTO and tel.mission_current == 3
        if self._ran_out.update(now, on_final_home=on_final_home, plan_left=plan_left):
            self.event("mission_ran_out", current=gen.current_index)
            self._rejoin = True
            self._command_wake.set()

    def _apply(self, out: Any, best: PlanResult | None) -> None:
        if out.rejected_evolving:
            log.info("evolving path did not start at the commit point; kept the old plan")
        elif out.recommitted and best is not None:
            # The committed part now runs along this plan: at the next re-rooting, the tasks
            # it visits by the commit point are the committed ones (not those of whatever the
            # best is by then: a task bought meanwhile counted as committed, never flown).
            self._plan_visits = dict(best.visit_times_s)
        if out.upload is not None:
            self._send(out.upload)
        if out.display is not None and best is not None:
            self._publish_plan(out.display, "online", best)
            self.event("recommit", waypoints=len(out.display),
                       current=self.generator.current_index if self.generator else None,
                       order=",".join(best.task_order) or "-", J=round(best.J, 1))

    def _publish_plan(self, traj: Trajectory, phase: str, best: PlanResult) -> None:
        if self.network is None or self.mission is None:
            return
        geo = self.mission.frame.to_geo(traj.ne)
        t0 = self.activated_at_s or 0.0
        online = phase == "online"
        times = traj.times_s - t0 if online else traj.times_s  # mission time
        gen = self.generator
        # The peers' planners keep clear of the committed part, at the height flown now.
        committed = gen.committed if online and gen is not None else None
        alt = self.sep.commanded_alt_m if self.sep is not None else None
        self.network.publish_plan({
            "vehicle": self.vid, "t": self.mission_time(), "phase": phase,
            "waypoints": np.round(geo, 7).tolist(), "times_s": np.round(times, 2).tolist(),
            "current": gen.current_index if gen is not None and gen.active else None,
            "marks_s": [round(m - (t0 if phase == "online" else 0.0), 2) for m in traj.marks_s],
            "order": list(best.task_order), "J": round(best.J, 2), "feasible": best.feasible,
            "committed_s": None if committed is None else round(committed.end_s - t0, 2),
            "alt_m": None if alt is None else round(alt, 2)})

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


def _same_mission(a: Mission, b: Mission) -> bool:
    """The same mission, wherever each was read from."""
    return replace(a, source="") == replace(b, source="")


def _plain(value: object) -> object:
    """Market event data as JSON-friendly values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        items = sorted(value) if isinstance(value, set | frozenset) else value
        return [_plain(v) for v in items]
    if isinstance(value, float):
        return round(value, 3)
    return value
