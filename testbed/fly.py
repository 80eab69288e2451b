"""`ecops-sitl fly SCENARIO --speedup S --out RUN_DIR`: the whole system on one machine.

Per vehicle one `ecops-sitl run` process (the aircraft), one `ecops-companion` process (the
daemon) and, between them, a UDP relay in this process that plays the command link
(`testbed.relay`). Ports are free local ports, never the well-known MAVLink ones. This process is
also the environment and the ground station.

With a `partition` event (or `--netns`) every vehicle lives in a network namespace of its own
(`testbed.netpart`): its SITL, its companion and its relay's sockets are inside, so the MAVLink
link stays on the namespace's loopback; the companions talk zenoh over a bridge between the
namespaces, which a `partition` splits into groups for `duration_s` and then heals; this
process (the ground station) reaches each vehicle over an observer link of its own that no
partition touches, so the record sees both sides. Without a partition event nothing needs
namespaces (or root).


1. start every SITL, relay and companion, wait until every daemon has its autopilot;
2. `mission load` (pop-up targets left out: the team learns of them when they appear), hold
   a little for off-line planning, `activate` (every vehicle must acknowledge);
3. mission time t = 0 at activation: reveal pop-up targets at `appears_at_s` (`target add`),
   publish moving targets' positions (`ecops/<team>/sensor/<target>`), play the scenario's
   `[[events]]` (link dropouts on the relay; kill / stop / restart of a daemon by signal);
4. stop when every vehicle is back home with nothing left to do, or at `time_limit_s`;
5. stop every child (SIGTERM to its process group, SIGKILL after a grace period) also on
   Ctrl-C or SIGTERM, and write the run record (SPEC 5.4, docs/run-record.md): the SITLs' tlogs,
   events.jsonl, plans.jsonl, summary.json (judged from the tlogs), snapshots.png, final.png.

Exit codes: 0 the run finished and the judge is content (every target visited, no incursion,
never outside the field, everyone home); 1 the run finished but one of those failed;
2 bad command line or scenario, or a RUN_DIR it may not write (`testbed.rundir`: new or empty,
or a run record with --overwrite); 70 the system could not be brought up (a child died, no
autopilot, the team refused the mission); 130 interrupted (the record is still written).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import shutil
import signal
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import tomli_w

from ecops.mission import Event, Mission, Target, VehicleSpec
from ecops.truth import true_positions, true_state
from groundstation.record import HOME_RADIUS_M
from shared.argparsing import write_error
from testbed import rundir
from testbed.children import RESERVED_PORTS, Child, JsonLines, free_ports
from testbed.relay import Fix, Relay

__all__ = ["RESERVED_PORTS", "Fly", "FlyOptions", "fly", "fly_main", "free_ports"]

log = logging.getLogger("testbed.fly")

EXIT_OK = 0
EXIT_INCOMPLETE = 1
EXIT_USAGE = 2
EXIT_SOFTWARE = 70
EXIT_INTERRUPTED = 130

COMPANION_COMPONENT_ID = 191  # `[mavlink] component_id` of the configs written below (default)
SUPPORTED_EVENTS = ("link_dropout", "kill_companion", "restart_companion", "stop_companion",
                    "target_turn", "partition")
# The orchestrator ends the run on its live fixes, the record judges "ended home" from the tlog's
# last sample before that moment, which trails the live fix by up to a telemetry period (and
# the two clocks' offset): an aircraft coming in at 22 m/s is decided home this far inside the
# record's radius, so the two never disagree (a run once ended "all_home" at 199 m live and
# was judged not home at 202.5 m).
HOME_ARRIVED_M = HOME_RADIUS_M - 50.0
HOME_SETTLE_S = 40.0  # sim s: many planning ticks (1 Hz) for a plan to take up a new task
# Home means settled there: a fixed wing arriving at its loiter point swings out past the circle
# before it holds (one ended a run inside the radius live and was judged 228 m out 0.1 s
# later), so every vehicle stays inside for this long (sim s) before the run ends.
HOME_HOLD_S = 20.0
DEPARTED_M = 400.0  # a vehicle must have been this far from home before it counts as back
LOOP_ASK_S = 1.0  # wall seconds an in-flight command may hold up the orchestrator's loop
IDLE_AFTER_S = 60.0  # mission seconds before "nobody has a task" can mean "all done"



def checked_payload(kind: str, payload: bytes, refused: Counter[str]) -> dict[str, Any] | None:
    """`payload` as the JSON object it is (every key kept), once it has passed the ground
    station's typed, bounded decoding of its `kind` (`companion.wire`: "state", "plan",
    "events"); else None, counted in `refused[kind]`."""
    from companion import wire

    cls, limit = {"state": (wire.State, wire.MAX_STATE_BYTES),
                  "plan": (wire.Plan, wire.MAX_PLAN_BYTES),
                  "events": (wire.Event, wire.MAX_EVENT_BYTES)}[kind]
    try:
        return wire.decode_object(cls, payload, limit)
    except wire.WireError:
        refused[kind] += 1
        return None


class Interrupted(Exception):
    """SIGINT or SIGTERM reached the orchestrator."""


class FlyError(Exception):
    """The system could not be brought up; one line, exit 70."""


@dataclass
class Vehicle:
    spec: VehicleSpec
    relay_port: int
    mav_port: int
    zenoh_port: int
    config: Path
    sitl: Child | None = None
    companion: Child | None = None
    relay: Relay | None = None
    departed: bool = False
    activation_sim_s: float | None = None
    state: dict[str, Any] = field(default_factory=dict)

    @property
    def id(self) -> str:
        return self.spec.id


@dataclass(frozen=True)
class FlyOptions:
    speedup: float = 5.0
    autopilot: str = "ardupilot"
    team: str = "fly"
    hold_s: float = 10.0  # sim seconds of off-line planning between mission load and activate
    time_limit_s: float | None = None  # default: the scenario's
    startup_timeout_s: float = 120.0  # wall seconds for every daemon to find its autopilot
    progress: bool = True
    pictures: bool = True
    authenticate: bool = True  # a per-run team key signs every market message and command
    netns: bool = False  # namespaces even without a partition event
    # Random loss on the companion<->autopilot link, percent per packet and direction, given
    # to the vehicle's `ecops-sitl run --loss-pct`; key "*" is every vehicle without its own.
    loss_pct: dict[str, float] = field(default_factory=dict)
    # RUN_DIR may hold an earlier run record, which is removed first (testbed.rundir).
    overwrite: bool = False
    # Heights above home that replace vehicles' altitude layers (their companions' `[vehicle]
    # altitude_m`, so also the RTL altitude the daemon sets; their SITLs' holding): aircraft
    # at one height, for testing the in-flight separation rule. Layers assure separation;
    # these do not.
    altitude_m: dict[str, float] = field(default_factory=dict)
    # Start every SITL with its own default RTL altitude (100 m), not the layer: the daemons'
    # setting of the autopilot's parameter is then all that makes an RTL fly the layer.
    sitl_default_rtl: bool = False


class Fly:
    def __init__(self, mission: Mission, scenario_text: str, run_dir: Path,
                 opts: FlyOptions) -> None:
        self.mission = mission
        self.scenario_text = scenario_text
        self.run_dir = run_dir
        self.opts = opts
        self.speedup = opts.speedup
        self.time_limit_s = opts.time_limit_s or mission.time_limit_s
        self.vehicles: dict[str, Vehicle] = {}
        self.team: Any = None
        self.events: JsonLines | None = None
        self.plans: JsonLines | None = None
        self.activated_wall: float | None = None
        self.activated_utc: str | None = None
        self.started_wall = time.monotonic()
        self.started_utc = datetime.now(UTC).isoformat(timespec="seconds")
        self.revealed: set[str] = set()
        self.visited: dict[str, str] = {}
        # Payloads heard on the team's keys that are not what a daemon publishes, by key:
        # dropped (never recorded, never judged), and counted in the record.
        self.refused_payloads: Counter[str] = Counter()
        self._home_since: float | None = None  # mission time all were first back, this time
        self._held: set[tuple[str, str]] = set()  # (vehicle, task) the running daemons hold
        self._handover_at: float | None = None  # a task last let go of unvisited
        self.pending_events = sorted(mission.events, key=lambda e: e.at_s)
        self.timers: list[tuple[float, str, str]] = []  # (mission t, action, vehicle)
        self.ended = "not started"
        self.end_t: float | None = None  # mission time when the run ended
        self._subs: list[Any] = []
        self._last_progress = 0.0
        self._last_sensor_t = -math.inf
        # Targets whose truth moves at some time: their sensor reports are published.
        self._moving = {tgt.id for tgt in mission.targets if tgt.velocity_mps != (0.0, 0.0)} | {
            str(e.params.get("target")) for e in mission.events if e.kind == "target_turn"}
        self._tty = sys.stdout.isatty()
        self.use_netns = opts.netns or any(e.kind == "partition" for e in mission.events)
        self.topo: Any = None  # testbed.netpart.Topology when use_netns
        self.partitioned: list[list[str]] | None = None

    # --- time --------------------------------------------------------------------------------

    def t(self) -> float | None:
        if self.activated_wall is None:
            return None
        return (time.monotonic() - self.activated_wall) * self.speedup

    def event(self, kind: str, *, at: float | None = None, **fields: Any) -> None:
        """One run-record line; `at`: the mission time it happened, if not now."""
        t = self.t() if at is None else at
        ev = {"t": None if t is None else round(t, 2), "kind": kind, "source": "fly", **fields}
        if self.events is not None:
            self.events.write(ev)
        log.info("%s %s", kind, " ".join(f"{k}={v}" for k, v in fields.items()))

    # --- bring-up ----------------------------------------------------------------------------

    def prepare(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for name in ("logs", "config", "state"):
            (self.run_dir / name).mkdir(exist_ok=True)
        if self.opts.authenticate:
            self._write_key()
        (self.run_dir / "scenario.toml").write_text(self.scenario_text, encoding="utf-8")
        self.events = JsonLines(self.run_dir / "events.jsonl")
        self.plans = JsonLines(self.run_dir / "plans.jsonl")
        n = len(self.mission.vehicles)
        if self.use_netns:
            self._open_topology()
        ports = free_ports(3 * n)
        zenoh_ports = ports[2 * n:]
        for i, spec in enumerate(self.mission.vehicles):
            v = Vehicle(spec, ports[2 * i], ports[2 * i + 1], zenoh_ports[i],
                        self.run_dir / "config" / f"{spec.id}.toml")
            v.config.write_text(self._companion_config(v, zenoh_ports[:i]), encoding="utf-8")
            (self.run_dir / "state" / spec.id).mkdir(exist_ok=True)
            self.vehicles[spec.id] = v

    @property
    def key_path(self) -> Path:
        return self.run_dir / "config" / "team.key"

    def _write_key(self) -> None:
        """A fresh team key for this run (0600), read by every daemon and the ground station."""
        import os
        import secrets

        self.key_path.unlink(missing_ok=True)
        fd = os.open(self.key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")

    def _open_topology(self) -> None:
        from testbed import netpart

        reason = netpart.unavailable_reason()
        if reason is not None:
            raise FlyError(f"{self.mission.source}: partition events need network "
                           f"namespaces: {reason}")
        netpart.sweep_stale()  # leftovers of an orchestrator that was SIGKILLed
        self.topo = netpart.Topology([v.id for v in self.mission.vehicles],
                                     host_address=False, observer=True)
        try:
            self.topo.open()
        except netpart.NetpartError as exc:
            self.topo.close()
            raise FlyError(f"network namespaces: {exc}") from None

    def _zenoh_host(self, vid: str) -> str:
        """Where vehicle `vid`'s team peers dial it."""
        return self.topo.address(vid) if self.topo is not None else "127.0.0.1"

    def _gs_endpoint(self, v: Vehicle) -> str:
        """Where the ground station (this process) dials vehicle `v`."""
        host = self.topo.observer_address(v.id) if self.topo is not None else "127.0.0.1"
        return f"tcp/{host}:{v.zenoh_port}"

    def _companion_config(self, v: Vehicle, connect: list[int]) -> str:
        # Each vehicle dials only the ones before it (`connect`), gossip off: one TCP link per
        # pair, so a cut-off peer is seen gone after one lease on both sides; bounded open and
        # retry times bring a healed link back within about a second (docs/reliability.md).
        earlier = [u.id for u in self.mission.vehicles[:len(connect)]]
        peers = [f"tcp/{self._zenoh_host(u)}:{p}" for u, p in zip(earlier, connect, strict=True)]
        listen = [f"tcp/{self._zenoh_host(v.id)}:{v.zenoh_port}"]
        if self.topo is not None:
            listen.append(self._gs_endpoint(v))
        security: dict[str, Any] = ({"key_file": str(self.key_path.resolve())}
                                    if self.opts.authenticate else {"authenticate": False})
        height = self.opts.altitude_m.get(v.id)
        doc = {
            "vehicle": {"id": v.id, "team": self.opts.team,
                        **({} if height is None else {"altitude_m": height})},
            "mavlink": {"url": f"udpin://127.0.0.1:{v.mav_port}",
                        "system_id": v.spec.system_id, "connect_timeout_s": 5.0},
            "zenoh": {"listen": listen, "connect": peers, "lease_s": 1.0, "gossip": False,
                      "open_timeout_ms": 1000, "connect_retry_ms": 250},
            "security": security,
            # Absolute: the daemon reads a relative state_dir from its config file's directory.
            "runtime": {"speedup": self.speedup, "log_level": "info",
                        "state_dir": str((self.run_dir / "state" / v.id).resolve())},
        }
        # Written by a TOML writer, never by pasting strings: a run directory may hold any
        # character TOML must escape.
        return "# written by ecops-sitl fly\n" + tomli_w.dumps(doc)

    def _sitl_args(self, v: Vehicle) -> list[str]:
        home = self.mission.home
        start = v.spec.start
        # Each SITL holds at its vehicle's altitude layer (height above home, which the SITL
        # takes), and its RTL altitude starts there too, as on an aircraft set up for its
        # layer: a link-loss failsafe can come before the daemon has loaded the mission and
        # set RTL_ALTITUDE / RTL_RETURN_ALT itself (seen under load: an RTL at the SITL's
        # default 100 m took one aircraft down through its neighbours' layers). With
        # `sitl_default_rtl` the SITL keeps its default and only the daemon sets it.
        height = self.opts.altitude_m.get(v.id, self.mission.layer_height_m(v.id))
        # OPTION=VALUE for values that may start with a minus (southern latitudes, western
        # longitudes): never read as an option, by whatever parser the child has.
        return [sys.executable, "-m", "sitl.cli", "run",
                f"--home={home.lat!r},{home.lon!r},{home.alt_m!r},0",
                f"--start={start.lat!r},{start.lon!r},{height!r}",
                "--instance", str(v.spec.system_id), "--speedup", f"{self.speedup:g}",
                "--autopilot", self.opts.autopilot,
                "--out", f"udpout:127.0.0.1:{v.relay_port}",
                "--tlog", str(self.run_dir / f"{v.id}.tlog"),
                "--cruise-speed", f"{v.spec.cruise_speed_mps:g}",
                "--endurance", f"{v.spec.endurance_s:g}",
                *([] if self.opts.sitl_default_rtl else [f"--rtl-alt={height!r}"]),
                *self._loss_args(v),
                # The failsafe watches the companion from its first heartbeat (ArduPilot's
                # SYSID_MYGCS), not only once it commanded something: a daemon that dies before
                # its first upload still sends its aircraft home.
                "--controller", f"{v.spec.system_id}:{COMPANION_COMPONENT_ID}"]

    def _loss_args(self, v: Vehicle) -> list[str]:
        pct = self.opts.loss_pct.get(v.id, self.opts.loss_pct.get("*", 0.0))
        if pct <= 0.0:
            return []
        return ["--loss-pct", f"{pct:g}", "--seed", str(v.spec.system_id)]

    def _inside(self, v: Vehicle, argv: list[str]) -> list[str]:
        return self.topo.command(v.id, argv) if self.topo is not None else argv

    def _start_companion(self, v: Vehicle) -> None:
        v.companion = Child(f"{v.id} companion", self._inside(
                            v, [sys.executable, "-m", "companion.cli", "--config",
                                str(v.config)]),
                            self.run_dir / "logs" / f"{v.id}-companion.log")

    def bring_up(self) -> None:
        from companion.config import ZenohConfig
        from companion.security import read_key
        from groundstation.team import Team

        for v in self.vehicles.values():
            # The relay's sockets are made inside the vehicle's namespace (its loopback).
            with (self.topo.inside(v.id) if self.topo is not None
                  else contextlib.nullcontext()):
                relay = Relay(v.relay_port, v.mav_port, v.id)
            v.relay = relay.start()
            v.sitl = Child(f"{v.id} sitl", self._inside(v, self._sitl_args(v)),
                           self.run_dir / "logs" / f"{v.id}-sitl.log")
        for v in self.vehicles.values():
            self._start_companion(v)
        endpoints = tuple(self._gs_endpoint(v) for v in self.vehicles.values())
        self.team = Team(self.opts.team, endpoints, lease_s=1.0, timeout_s=5.0,
                         key=read_key(self.key_path) if self.opts.authenticate else None,
                         zenoh=ZenohConfig(connect=endpoints, lease_s=1.0, gossip=False,
                                           open_timeout_ms=1000, connect_retry_ms=250))
        self.team.open()
        self._subscribe()
        # How an operator (or a test) reaches this team while it flies.
        from groundstation.record import write_json

        connect = list(self.team.connect)
        key_note = f" --key-file {self.key_path}" if self.opts.authenticate else ""
        pids = {vid: {"sitl": v.sitl.p.pid if v.sitl else None,
                      "companion": v.companion.p.pid if v.companion else None}
                for vid, v in self.vehicles.items()}
        netns = None if self.topo is None else {
            "run": self.topo.run_id,
            "vehicles": {vid: {"netns": self.topo.netns(vid), "address": self.topo.address(vid),
                               "observer": self.topo.observer_address(vid)}
                         for vid in self.vehicles}}
        write_json(self.run_dir / "network.json", {
            "team": self.opts.team, "connect": connect, "pids": pids,
            "key_file": str(self.key_path) if self.opts.authenticate else None, "netns": netns})
        if self.opts.progress:
            sys.stdout.write("watch it: groundstation watch --team "
                             f"{self.opts.team} --connect {' --connect '.join(connect)} "
                             f"--scenario {self.run_dir / 'scenario.toml'}{key_note}\n")
            sys.stdout.flush()
        self.event("started", vehicles=",".join(self.vehicles), speedup=self.speedup,
                   autopilot=self.opts.autopilot)
        self._wait_for_autopilots()

    def _subscribe(self) -> None:
        from companion.network import subscribe

        def valid(kind: str, payload: bytes) -> dict[str, Any] | None:
            return checked_payload(kind, payload, self.refused_payloads)

        def on_event(vehicle: str, payload: bytes) -> None:
            ev = valid("events", payload)
            if ev is not None and self.events is not None:
                ev.setdefault("vehicle", vehicle)
                ev.setdefault("source", "companion")
                # One clock for every vehicle's events: each daemon's `t` starts at its own
                # receipt of `activate`, which a loaded CPU can delay by seconds.
                t = self.t()
                ev.setdefault("t_fly", None if t is None else round(t, 2))
                self.events.write(ev)

        def on_plan(vehicle: str, payload: bytes) -> None:
            plan = valid("plan", payload)
            if plan is not None and self.plans is not None:
                self.plans.write(plan)

        def on_state(vehicle: str, payload: bytes) -> None:
            v = self.vehicles.get(vehicle)
            if v is None:
                return
            st = valid("state", payload)
            if st is not None:
                v.state = st

        self._subs = [subscribe(self.team.session, self.opts.team, "events", on_event),
                      subscribe(self.team.session, self.opts.team, "plan", on_plan),
                      subscribe(self.team.session, self.opts.team, "state", on_state)]

    def _check_children(self) -> None:
        for v in self.vehicles.values():
            if v.sitl is not None and not v.sitl.alive():
                raise FlyError(f"{v.id}: ecops-sitl exited with {v.sitl.p.returncode}: "
                               f"{v.sitl.tail()}")

    def _wait_for_autopilots(self) -> None:
        deadline = time.monotonic() + self.opts.startup_timeout_s
        want = set(self.vehicles)
        while True:
            self._check_children()
            for v in self.vehicles.values():
                if v.companion is not None and not v.companion.alive():
                    raise FlyError(f"{v.id}: ecops-companion exited with "
                                   f"{v.companion.p.returncode}: {v.companion.tail()}")
            ready = {vid for vid, v in self.vehicles.items() if v.state.get("link") == "up"}
            if ready >= want:
                return
            if time.monotonic() > deadline:
                raise FlyError("no autopilot link after "
                               f"{self.opts.startup_timeout_s:g} s on "
                               + ", ".join(sorted(want - ready)))
            self._progress(f"starting: autopilot link up on {len(ready)}/{len(want)}")
            time.sleep(0.2)

    def load_and_activate(self) -> None:
        from groundstation.cli import without_popups
        from groundstation.team import TeamError

        popups = any(t.is_popup for t in self.mission.targets)
        text = without_popups(self.mission) if popups else self.scenario_text
        vids = sorted(self.vehicles)
        try:
            answers = self.team.load_mission(text, vids)
        except TeamError as exc:
            raise FlyError(f"mission load: {exc}") from None
        if answers.missing or answers.refused():
            raise FlyError(f"mission load: refused {answers.refused()} missing "
                           f"{answers.missing}")
        self.event("mission_load", mission=self.mission.name, popups_held_back=popups,
                   layers_m={v.id: self.mission.layer_height_m(v.id)
                             for v in self.mission.vehicles})
        hold_end = time.monotonic() + self.opts.hold_s / self.speedup
        while time.monotonic() < hold_end:
            self._check_children()
            self._progress(f"holding for off-line planning ({self.opts.hold_s:g} s)")
            time.sleep(0.1)
        self._progress("waiting for the team to form and its market to converge")
        try:
            answers = self.team.activate(vids)
        except TeamError as exc:
            raise FlyError(f"activate: {exc}") from None
        for line in self.team.notes:
            sys.stderr.write(f"ecops-sitl fly: note: {line}\n")
        # Mission time starts when the command went out (the daemons start their clocks on
        # receipt, a few ms later), not when the last acknowledgement came back.
        now = self.team.activate_sent_at or time.monotonic()
        self.activated_wall = now
        self.activated_utc = datetime.now(UTC).isoformat(timespec="milliseconds")
        if answers.missing or answers.refused():
            raise FlyError(f"activate: refused {answers.refused()} missing {answers.missing}")
        for v in self.vehicles.values():
            fix = v.relay.fix if v.relay else None
            if fix is not None:
                v.activation_sim_s = round(fix.boot_s + (now - fix.wall_s) * self.speedup, 3)
        ready = self.team.readiness
        self.event("activated", vehicles=",".join(vids),
                   converged=ready is not None and ready.converged)

    # --- the mission -------------------------------------------------------------------------

    def fly(self) -> str:
        while True:
            t = self.t()
            assert t is not None
            self._check_children()
            self._reveal(t)
            self._sensors(t)
            self._play_events(t)
            self._judge_live(t)
            if t >= self.time_limit_s:
                return "time_limit"
            if self._all_home(t):
                return "all_home"
            self._progress(self._progress_line(t))
            time.sleep(0.1)

    def _target_body(self, tgt: Target, t: float) -> dict[str, Any]:
        """Where `tgt` really is at mission time `t` (`ecops.truth`), as the wire says it."""
        ne, vel = true_state(self.mission, tgt, t)
        lat, lon = self.mission.frame.to_geo(ne)
        body: dict[str, Any] = {"id": tgt.id, "lat": round(float(lat), 7),
                                "lon": round(float(lon), 7), "reward": tgt.reward}
        if tgt.window_s is not None:
            body["window_s"] = list(tgt.window_s)
        if vel != (0.0, 0.0):
            body["velocity_mps"] = list(vel)
        return body

    def _reachable(self) -> list[str]:
        return sorted(vid for vid, v in self.vehicles.items()
                      if v.companion is not None and v.companion.alive()
                      and not v.companion.stopped and not v.companion.terminating)

    def _reveal(self, t: float) -> None:
        from groundstation.team import TeamError

        for tgt in self.mission.targets:
            if tgt.is_popup and tgt.id not in self.revealed and t >= tgt.appears_at_s:
                self.revealed.add(tgt.id)
                body = self._target_body(tgt, t)
                try:
                    answers = self.team.ask_each(self._reachable(), {"cmd": "target_add",
                                                                     **body},
                                                 timeout_s=LOOP_ASK_S)
                    self.event("popup", target=tgt.id, lat=body["lat"], lon=body["lon"],
                               acked=",".join(sorted(answers.replies)),
                               missing=",".join(answers.missing))
                except TeamError as exc:
                    self.event("popup_failed", target=tgt.id, error=str(exc))

    def _sensors(self, t: float) -> None:
        if t - self._last_sensor_t < 1.0:
            return
        self._last_sensor_t = t
        for tgt in self.mission.targets:
            if tgt.id not in self._moving or t < tgt.appears_at_s:
                continue
            body = self._target_body(tgt, t)
            self.team.publish("sensor", tgt.id, {"t": round(t, 2), "target": tgt.id,
                                                 **body})

    def _waits_for_upload(self, ev: Event) -> bool:
        """A fault with `after_first_upload` holds (and every event after it) until its
        vehicle's daemon has uploaded a mission (its state's `uploads`)."""
        if not ev.params.get("after_first_upload"):
            return False
        v = self.vehicles.get(ev.vehicle or "")
        if v is None or v.companion is None:
            return False
        uploads = v.state.get("uploads") if isinstance(v.state, dict) else None
        return not (isinstance(uploads, int) and uploads > 0)

    def _play_events(self, t: float) -> None:
        while self.pending_events and self.pending_events[0].at_s <= t:
            if self._waits_for_upload(self.pending_events[0]):
                break
            ev = self.pending_events.pop(0)
            if ev.kind == "target_turn":  # the truth changes; the team hears of it by sensor
                self.event("target_turn", target=ev.params["target"],
                           velocity_mps=ev.params["velocity_mps"])
                continue
            if ev.kind == "partition":
                self._partition(ev, t)
                continue
            v = self.vehicles.get(ev.vehicle or "")
            if v is None:
                continue
            dur = ev.duration_s
            # A fault's time is read before it is done: on a loaded machine this process may
            # run again only after the team has reacted to it (a peer elected 0.2 s "before" a
            # kill that was stamped after the signal).
            at = self.t()
            if ev.kind == "link_dropout" and v.relay is not None and dur:
                v.relay.blackout(dur / self.speedup)
                self.event("fault", at=at, fault=ev.kind, vehicle=v.id, duration_s=dur)
                self.timers.append((t + dur, "link_back", v.id))
            elif ev.kind == "kill_companion" and v.companion is not None:
                v.companion.signal(signal.SIGKILL)
                self.event("fault", at=at, fault=ev.kind, vehicle=v.id)
            elif ev.kind == "stop_companion" and v.companion is not None:
                v.companion.signal(signal.SIGSTOP)
                v.companion.stopped = True
                self.event("fault", at=at, fault=ev.kind, vehicle=v.id, duration_s=dur)
                if dur:
                    self.timers.append((t + dur, "continue", v.id))
            elif ev.kind == "restart_companion" and v.companion is not None:
                v.companion.terminate()
                self.event("fault", at=at, fault=ev.kind, vehicle=v.id, duration_s=dur or 0.0)
                self.timers.append((t + (dur or 0.0), "restart", v.id))
        due = [x for x in self.timers if x[0] <= t]
        self.timers = [x for x in self.timers if x[0] > t]
        for _, action, vid in due:
            if action == "heal":
                begin = self.t()
                self._netpart(self.topo.heal)
                # `t` is when the heal was complete, `t_begin` when it began (the `ip` calls
                # take a few tenths of a wall second: seconds of sim time at a high speed-up).
                self.event("fault_end", fault="partition", t_begin=_round(begin),
                           groups=[",".join(g) for g in self.partitioned or []])
                self.partitioned = None
                continue
            v = self.vehicles[vid]
            if action == "link_back":
                self.event("fault_end", fault="link_dropout", vehicle=vid)
            elif action == "continue" and v.companion is not None:
                at = self.t()  # (read first, as for the fault)
                v.companion.signal(signal.SIGCONT)
                v.companion.stopped = False
                self.event("fault_end", at=at, fault="stop_companion", vehicle=vid)
            elif action == "restart":
                if v.companion is not None and not v.companion.reap():
                    self.timers.append((t + 0.2 * self.speedup, "restart", vid))  # not gone yet
                    continue
                self._start_companion(v)
                self.event("fault_end", fault="restart_companion", vehicle=vid)
                self.timers.append((t, "rejoin", vid))
            elif action == "rejoin":
                self._rejoin(v, t)

    @staticmethod
    def _netpart(action: Any, *args: Any) -> None:
        from testbed.netpart import NetpartError

        try:
            action(*args)
        except NetpartError as exc:  # an `ip`/`tc` call failed: one line, exit 70
            raise FlyError(f"network namespaces: {exc}") from None

    def _partition(self, ev: Any, t: float) -> None:
        groups = partition_groups(self.mission, ev)
        begin = self.t()
        self._netpart(self.topo.partition, groups)
        self.partitioned = groups
        # `t`: the cut is complete; `t_begin`: the first port moved.
        self.event("fault", fault="partition", groups=[",".join(g) for g in groups],
                   duration_s=ev.duration_s, t_begin=_round(begin))
        self.timers.append((t + float(ev.duration_s), "heal", ""))

    def _rejoin(self, v: Vehicle, t: float) -> None:
        """A restarted daemon that did not carry on from its state directory knows nothing:
        give it the mission, revealed pop-ups, activate."""
        from groundstation.cli import without_popups

        replies = self.team.ask_each([v.id], {"cmd": "status"}, timeout_s=LOOP_ASK_S)
        if v.id in replies.missing:
            self.timers.append((t + self.speedup, "rejoin", v.id))  # again in a second
            return
        state = replies.replies[v.id].get("state") or {}
        if state.get("active") and state.get("mission") == self.mission.name:
            self.event("rejoined", vehicle=v.id, ok=True, restored=True)
            return
        text = without_popups(self.mission) if any(
            x.is_popup for x in self.mission.targets) else self.scenario_text
        self.team.ask_each([v.id], {"cmd": "mission_load", "scenario": text})
        for tid in sorted(self.revealed):
            self.team.ask_each([v.id], {"cmd": "target_add",
                                        **self._target_body(self.mission.target(tid), t)})
        answers = self.team.ask_each([v.id], {"cmd": "activate"})
        self.event("rejoined", vehicle=v.id, ok=not answers.refused() and not answers.missing)

    def _position_ne(self, v: Vehicle) -> tuple[float, float] | None:
        fix = v.relay.fix if v.relay else None
        if fix is None:
            return None
        ne = self.mission.frame.to_local(fix.lat, fix.lon)
        return float(ne[0]), float(ne[1])

    def _judge_live(self, t: float) -> None:
        for v in self.vehicles.values():
            p = self._position_ne(v)
            if p is None:
                continue
            if math.hypot(*p) > DEPARTED_M:
                v.departed = True
            for tgt in self.mission.targets:
                if tgt.id in self.visited or t < tgt.appears_at_s:
                    continue
                q = true_positions(self.mission, tgt, [t])[0]
                if math.hypot(p[0] - q[0], p[1] - q[1]) <= self.mission.visit_radius_m:
                    self.visited[tgt.id] = v.id

    def _tasks(self, v: Vehicle) -> list[str]:
        """What the vehicle's daemon last said it flies for; nothing once it is dead (its last
        state is stale: the team has re-auctioned those tasks)."""
        if v.companion is None or not v.companion.alive():
            return []
        return list(v.state.get("tasks") or [])

    def _note_handovers(self, t: float) -> None:
        """A task a daemon let go of that no daemon visited is on its way to another owner (or
        back to the market): the other's state can say so a second later, and a run once
        ended in that second with every target seen visited (a dead daemon's aircraft had
        flown over this one) and nobody holding it."""
        held = {(v.id, task) for v in self.vehicles.values() for task in self._tasks(v)}
        flown = {task for v in self.vehicles.values() for task in v.state.get("visited") or []}
        if any(task not in flown for _, task in self._held - held):
            self._handover_at = t
        self._held = held

    def _all_home(self, t: float) -> bool:
        self._note_handovers(t)
        if any(tgt.is_popup and tgt.id not in self.revealed for tgt in self.mission.targets):
            return False
        if self.pending_events or self.timers:
            return False
        everything = len(self.visited) == len(self.mission.targets)
        busy = any(self._tasks(v) for v in self.vehicles.values())
        # Every target may be seen visited while a running daemon still flies for one: another
        # aircraft passed over it, or a dead daemon's aircraft did on its last mission. One whose
        # plan goes there is not done, wherever it is (it may be crossing home on its way).
        working = any(self._planned(v) for v in self.vehicles.values())
        idle = t >= IDLE_AFTER_S and not busy
        if working or not (everything or idle) or not self._all_near_home():
            self._home_since = None
            return False
        if self._home_since is None:
            self._home_since = t
        # One that holds a task its plan skips has given up on it, unless the task is new to
        # it and its plan has not caught up yet: done once all have stayed home a while.
        if t - self._home_since < (HOME_SETTLE_S if busy else HOME_HOLD_S):
            return False
        if self._handover_at is not None and t - self._handover_at < HOME_SETTLE_S:
            return False
        return any(v.departed for v in self.vehicles.values())

    def _planned(self, v: Vehicle) -> list[str]:
        """The tasks the vehicle's daemon flies for that its plan visits: the committed part
        (already uploaded, a task there has left the evolving plan's order) or the rest."""
        plan = v.state.get("plan")
        if not isinstance(plan, dict):
            return []
        going = set(plan.get("order") or []) | set(plan.get("committed") or [])
        return [t for t in self._tasks(v) if t in going]

    def _all_near_home(self) -> bool:
        for v in self.vehicles.values():
            p = self._position_ne(v)
            if p is None or math.hypot(*p) > HOME_ARRIVED_M:
                return False
            # A vehicle that was given nothing to do may never have left its holding pattern.
            if not v.departed and self._tasks(v):
                return False
        return True

    # --- output ------------------------------------------------------------------------------

    def _progress_line(self, t: float) -> str:
        parts = [f"{self.mission.name} t {t:5.0f}/{self.time_limit_s:.0f} s",
                 f"visited {len(self.visited)}/{len(self.mission.targets)}"]
        for v in self.vehicles.values():
            p = self._position_ne(v)
            fix: Fix | None = v.relay.fix if v.relay else None
            where = "?" if p is None else f"{math.hypot(*p) / 1000:4.1f} km"
            alt = "" if fix is None else f" {fix.rel_alt_m:3.0f} m"
            link = " DROPOUT" if v.relay is not None and v.relay.blacked_out else ""
            tasks = ",".join(v.state.get("tasks") or []) or "-"
            parts.append(f"{v.id} {where}{alt} [{tasks}]{link}")
        coords = {v.state.get("coordinator") for v in self.vehicles.values()} - {None}
        if coords:
            parts.append("coord " + "/".join(sorted(map(str, coords))))
        return " | ".join(parts)

    def _progress(self, line: str) -> None:
        if not self.opts.progress:
            return
        now = time.monotonic()
        if self._tty:
            if now - self._last_progress >= 0.25:
                self._last_progress = now
                cols = shutil.get_terminal_size((120, 20)).columns
                sys.stdout.write("\r" + line[: cols - 1].ljust(cols - 1))
                sys.stdout.flush()
        elif now - self._last_progress >= 10.0:
            self._last_progress = now
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    def _end_progress(self) -> None:
        if self.opts.progress and self._tty:
            sys.stdout.write("\n")
            sys.stdout.flush()

    # --- shutdown and the record -------------------------------------------------------------

    def shut_down(self) -> None:
        for v in self.vehicles.values():  # daemons first, so they do not see their autopilot go
            if v.companion is not None:
                v.companion.stop()
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs = []
        if self.team is not None:
            self.team.close()
            self.team = None
        for v in self.vehicles.values():
            if v.sitl is not None:
                v.sitl.stop()
            if v.relay is not None:
                v.relay.close()
        if self.topo is not None:
            self.topo.close()  # also kills whatever is still inside
            self.topo = None
        if self.events is not None:
            self.events.close()
        if self.plans is not None:
            self.plans.close()

    def run_metadata(self) -> dict[str, Any]:
        return {
            "scenario": self.mission.name,
            "scenario_source": self.mission.source,
            "speedup": self.speedup,
            "autopilot": self.opts.autopilot,
            "team": self.opts.team,
            "started_utc": self.started_utc,
            "activated_utc": self.activated_utc,
            "ended": self.ended,
            "time_limit_s": self.time_limit_s,
            "mission_time_s": None if self.end_t is None else round(self.end_t, 1),
            "wall_s": round(time.monotonic() - self.started_wall, 1),
            "vehicles": {
                vid: {"system_id": v.spec.system_id, "activation_sim_s": v.activation_sim_s,
                      "ports": {"relay": v.relay_port, "mavlink": v.mav_port,
                                "zenoh": v.zenoh_port},
                      "relay_dropped": v.relay.dropped if v.relay else 0}
                for vid, v in self.vehicles.items()
            },
            "netns": self.use_netns,
            "live_visited": dict(self.visited),
            "refused_payloads": dict(self.refused_payloads),
        }

    def write_record(self, run: dict[str, Any]) -> dict[str, Any]:
        from groundstation.record import (
            PLANS_FILE,
            SUMMARY_FILE,
            analyse,
            read_jsonl,
            write_json,
            write_pictures,
        )

        activation = {vid: v.activation_sim_s for vid, v in self.vehicles.items()}
        summary, flights = analyse(self.run_dir, self.mission, activation, self.end_t)
        summary["run"] = run
        write_json(self.run_dir / SUMMARY_FILE, summary)
        if self.opts.pictures and flights:
            summary["pictures"] = [str(p) for p in write_pictures(
                self.run_dir, self.mission, flights, summary,
                read_jsonl(self.run_dir / PLANS_FILE), self.events.items if self.events
                else [])]
            write_json(self.run_dir / SUMMARY_FILE, summary)  # now with the pictures' paths
        return summary


@contextlib.contextmanager
def _signals_raise() -> Iterator[None]:
    def handler(signum: int, _frame: object) -> None:
        raise Interrupted(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def fly(mission: Mission, scenario_text: str, run_dir: Path, opts: FlyOptions
        ) -> tuple[int, dict[str, Any] | None]:
    """Fly one scenario; returns (exit code, summary or None)."""
    unsupported = sorted({e.kind for e in mission.events} - set(SUPPORTED_EVENTS))
    if unsupported:
        write_error("ecops-sitl fly", f"{mission.source}: events kind "
                    f"{', '.join(unsupported)} not supported by fly yet (supported: "
                    f"{', '.join(SUPPORTED_EVENTS)})")
        return EXIT_USAGE, None
    problem = check_partitions(mission)
    if problem:
        write_error("ecops-sitl fly", f"{mission.source}: {problem}")
        return EXIT_USAGE, None
    # Last of the checks, as it may remove an earlier record: a new run starts clean.
    try:
        rundir.check(run_dir, opts.overwrite)
        if opts.overwrite:
            rundir.clear(run_dir)
    except rundir.RunDirError as exc:
        write_error("ecops-sitl fly", str(exc))
        return EXIT_USAGE, None
    f = Fly(mission, scenario_text, run_dir, opts)
    code = EXIT_OK
    error: str | None = None
    with _signals_raise():
        try:
            f.prepare()
            f.bring_up()
            f.load_and_activate()
            f.ended = f.fly()
            f.end_t = f.t()
        except Interrupted as exc:
            f.end_t = f.t()
            f.ended = f"interrupted ({exc})"
            code = EXIT_INTERRUPTED
        except FlyError as exc:
            f.ended = "failed"
            error = str(exc)
            code = EXIT_SOFTWARE
        finally:
            f._end_progress()
            # A second Ctrl-C must not leave children behind: ignore it while cleaning up.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            f.event("stopped", ended=f.ended)
            f.shut_down()
    if error:
        write_error("ecops-sitl fly", str(error))
    run = f.run_metadata()
    if error:
        run["error"] = error
    summary = None
    if any((run_dir / f"{v.id}.tlog").exists() for v in mission.vehicles):
        summary = f.write_record(run)
        if code == EXIT_OK and not mission_ok(summary):
            code = EXIT_INCOMPLETE
    return code, summary


def _round(t: float | None) -> float | None:
    return None if t is None else round(t, 2)


def partition_groups(mission: Mission, ev: Any) -> list[list[str]]:
    """The groups of a `partition` event: its `groups`, or `vehicle` alone against the rest.
    Vehicles named in no group form one more group (they are cut off from every group)."""
    if ev.vehicle is not None:
        groups = [[ev.vehicle], [v.id for v in mission.vehicles if v.id != ev.vehicle]]
    else:
        groups = [list(g) for g in ev.params["groups"]]
        named = {vid for g in groups for vid in g}
        rest = [v.id for v in mission.vehicles if v.id not in named]
        if rest:
            groups.append(rest)
    return [g for g in groups if g]


def check_partitions(mission: Mission) -> str | None:
    """What the scenario checks cannot: a partition must split someone off, and partitions
    must not overlap in time (each heal would end the other). One line, or None."""
    spans: list[tuple[float, float, int]] = []
    for i, ev in enumerate(mission.events):
        if ev.kind != "partition":
            continue
        if len(partition_groups(mission, ev)) < 2:
            return (f"events[{i}]: a partition needs two groups of vehicles (the scenario has "
                    f"{len(mission.vehicles)} vehicle(s))")
        spans.append((ev.at_s, ev.at_s + float(ev.duration_s or 0.0), i))
    spans.sort()
    for (_, a1, i), (b0, _, j) in itertools.pairwise(spans):
        if b0 < a1:
            return (f"events[{j}].at_s = {b0:g}: partition starts before events[{i}]'s "
                    f"heal at {a1:g} s (partitions must not overlap)")
    return None


def mission_ok(summary: dict[str, Any]) -> bool:
    """The judge's verdict (groundstation.record.verdict_problems, docs/run-record.md): every
    target visited, no incursion, inside the field, all home, and evidence of it: a track
    and only 4-item uploads (at least one) from every vehicle."""
    return bool(summary["team"]["verdict"] == "ok")


def add_fly_arguments(p: Any) -> None:
    from sitl.cli import SIM_TIME, bounded, positive

    p.add_argument("scenario", type=Path, metavar="SCENARIO", help="scenario TOML (SPEC 5.2)")
    p.add_argument("--speedup", type=positive, default=5.0, metavar="S",
                   help="simulation speed-up for every SITL and daemon (default 5)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR",
                   help="run record directory (SPEC 5.4)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run record RUN_DIR holds (its files are removed first; "
                        "other files stay); without it RUN_DIR must be new or empty")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    p.add_argument("--team", default="fly", help="zenoh team name (default fly)")
    p.add_argument("--hold", type=bounded("hold", SIM_TIME), default=10.0, metavar="S",
                   help="simulation seconds of off-line planning before activation (default 10)")
    p.add_argument("--time-limit", type=bounded("time limit", SIM_TIME), default=None,
                   metavar="S",
                   help="stop at this mission time (default: the scenario's time_limit_s)")
    p.add_argument("--no-pictures", action="store_true")
    p.add_argument("--netns", action="store_true",
                   help="run every vehicle in a network namespace of its own (root; implied by "
                        "a partition event)")
    p.add_argument("--loss-pct", type=_loss, action="append", default=[],
                   metavar="[VEHICLE=]PCT",
                   help="random packet loss on a vehicle's companion<->autopilot link "
                        "(ecops-sitl run --loss-pct), percent; without VEHICLE= every "
                        "vehicle's; repeatable")
    p.add_argument("--altitude", type=_altitude, action="append", default=[],
                   metavar="VEHICLE=M",
                   help="fly VEHICLE at M metres above home instead of its altitude layer "
                        "(holding, missions, RTL): aircraft at one height, to test the "
                        "in-flight separation rule; repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--sitl-default-rtl", action="store_true",
                   help="start each SITL with its default RTL altitude (100 m) instead of its "
                        "layer: only the daemon's setting of the parameter makes an RTL fly "
                        "the layer (tests that it does)")
    p.add_argument("--unauthenticated", action="store_true",
                   help="run the team without a key (default: a fresh key per run in "
                        "RUN_DIR/config/team.key signs every market message and command)")


def _vehicle_value(text: str) -> tuple[str, float]:
    """`VEHICLE=X` (or `X`) as (vehicle, X); X is NaN when it is no number."""
    vid, _, number = text.rpartition("=")
    try:
        return vid, float(number)
    except ValueError:
        return vid, math.nan


def _altitude(text: str) -> tuple[str, float]:
    import argparse

    vid, value = _vehicle_value(text)
    if not vid or not 10.0 <= value <= 10_000.0:
        raise argparse.ArgumentTypeError(f"expected VEHICLE=M with M in [10, 10000] metres "
                                         f"above home, got {text!r}")
    return vid, value


def _loss(text: str) -> tuple[str, float]:
    import argparse

    vid, value = _vehicle_value(text)
    if not 0.0 <= value < 100.0:
        raise argparse.ArgumentTypeError(f"expected [VEHICLE=]PCT with PCT in [0, 100), got "
                                         f"{text!r}")
    return vid or "*", value


def fly_main(ns: Any) -> int:
    from ecops.scenario import ScenarioError
    from shared.files import read_scenario

    def fail(message: str) -> int:
        write_error("ecops-sitl fly", message)
        return EXIT_USAGE

    try:
        mission, scenario_text = read_scenario(ns.scenario)
    except ScenarioError as exc:
        return fail(str(exc))
    run_dir: Path = ns.out  # fly() checks it, last
    if ns.speedup > 50:
        return fail(f"--speedup {ns.speedup:g}: at most 50 (the daemons' timers would starve)")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="ecops-sitl fly: %(message)s")
    unknown = sorted({vid for vid, _ in ns.loss_pct} - {"*"}
                     - {v.id for v in mission.vehicles})
    if unknown:
        return fail(f"--loss-pct {unknown[0]}=...: no vehicle {unknown[0]!r} in "
                    f"{ns.scenario}")
    altitudes = dict(getattr(ns, "altitude", []))
    unknown = sorted(set(altitudes) - {v.id for v in mission.vehicles})
    if unknown:
        return fail(f"--altitude {unknown[0]}=...: no vehicle {unknown[0]!r} in "
                    f"{ns.scenario}")
    opts = FlyOptions(speedup=ns.speedup, autopilot=ns.autopilot, team=ns.team,
                      loss_pct=dict(ns.loss_pct),
                      hold_s=ns.hold, time_limit_s=ns.time_limit, progress=not ns.quiet,
                      pictures=not ns.no_pictures, netns=ns.netns, overwrite=ns.overwrite,
                      authenticate=not getattr(ns, "unauthenticated", False),
                      altitude_m=altitudes,
                      sitl_default_rtl=bool(getattr(ns, "sitl_default_rtl", False)))
    from ecops.scenario import layer_notes

    for note in layer_notes(mission):
        sys.stderr.write(f"ecops-sitl fly: note: {note}\n")
    t0 = time.monotonic()
    code, summary = fly(mission, scenario_text, run_dir, opts)
    if summary is not None:
        print_summary(summary, run_dir, time.monotonic() - t0)
    return code


def print_summary(summary: dict[str, Any], run_dir: Path, wall_s: float) -> None:
    from rich.console import Console

    from groundstation.report import detail_table, summary_table, vehicle_table

    con = Console(width=None if sys.stdout.isatty() else 160)
    run = summary.get("run", {})
    con.print(summary_table([summary], title=f"{summary['scenario']}: {run.get('ended')} "
                            f"after {wall_s:.0f} s wall"))
    con.print(detail_table(summary))
    con.print(vehicle_table(summary))
    from groundstation.record import separation_text

    lost = separation_text(summary["team"])
    if lost is not None:
        sys.stdout.write(f"{lost}\n")
        write_error("ecops-sitl fly", lost)
    sys.stdout.write(f"run record: {run_dir}\n")
    for p in summary.get("pictures", []):
        sys.stdout.write(f"picture: {p}\n")
