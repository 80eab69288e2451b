"""The daemon's side of the in-flight separation rule (`ecops.separation.SeparationMonitor`).

`SeparationFeed` turns what the daemon has into the monitor's inputs and its actions into
heights to fly; it does no I/O itself (the daemon routes telemetry, peers' states and presence
in, and uploads what `at_height` makes):

* own state: the autopilot's telemetry (position, velocity, height above home), with the
  circle it holds on when it holds (before activation at its start, circling home);
* peers: their published states (`state/<vehicle>`, 2 Hz sim, field `separation`:
  velocity, commanded height, layer, hold, the 4-item mission their autopilot holds),
  stamped with this daemon's clock at receipt (the daemons' clocks are not shared); a peer
  whose presence token is gone is `lost`: its autopilot is then predicted flying its last
  mission alone;
* what goes out in this vehicle's own state (`published`), for the peers' monitors;
* peers' published plans (`plan/<vehicle>`) as the planner's moving obstacles (`peer_plan`:
  the typed message to an `ecops.separation.PeerPlan` in local metres and mission time).

Heights: the mission the autopilot flies has Current and Next at the commanded height (the
layer, or the layer plus the monitor's offset); the final Home stays at the layer (a vehicle
whose companion dies mid-offset returns and circles home at its own layer, not a neighbour's)
unless the autopilot is already on it, then it takes the commanded height too.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import replace
from typing import Any

import numpy as np

from companion import wire
from companion.autopilot import FlightMode, Telemetry
from ecops.geo import LocalFrame
from ecops.mission import Mission
from ecops.separation import (
    Action,
    Hold,
    LastMission,
    MonitorConfig,
    PeerTrack,
    SeparationEvent,
    SeparationMonitor,
)
from ecops.separation.plans import PeerPlan
from ecops.waypoints import FourItemMission

FINAL_HOME_ITEM = 3
HEIGHT_KEEPING_TOLERANCE_M = 3.0  # at most a tenth of the vertical minimum (as the judge's)
# A peer's report beyond these is not an aircraft's (and would overflow the predictions): it
# is dropped, never given to the monitor.
MAX_SPEED_MPS = 400.0
MAX_HEIGHT_M = 50_000.0
MAX_RANGE_M = 500_000.0  # from home
HOME_ZONE_FACTOR = 2.0  # within this many loiter radii of home on its final item: circling


def peer_plan(msg: wire.Plan, frame: LocalFrame, layer_alt_m: float) -> PeerPlan | None:
    """A peer's `plan/<vehicle>` as the committed plan its planner flies: waypoints in local
    metres, times in mission time (what the message carries after activation: seconds since
    the team's activation, one clock for the whole team), at the height it says it flies
    (else its layer), committed up to its `committed_s` (else all of it). None for a plan
    made before activation (`offline`: no commitment). Raises `ValueError` (one line) for
    one that cannot be a flown plan: no send time, a null time, as many times as waypoints
    not, times not increasing, outside `MAX_RANGE_M`."""
    if msg.phase != "online":
        return None
    if msg.t is None:
        raise ValueError("an online plan without its send time `t`")
    if len(msg.waypoints) != len(msg.times_s):
        raise ValueError(f"{len(msg.waypoints)} waypoints, {len(msg.times_s)} times")
    if any(t is None for t in msg.times_s):
        raise ValueError("a waypoint without its time")
    ne = frame.to_local(np.array([w[0] for w in msg.waypoints], dtype=float),
                        np.array([w[1] for w in msg.waypoints], dtype=float))
    ne = np.asarray(ne, dtype=float).reshape(-1, 2)
    if ne.size and float(np.max(np.hypot(ne[:, 0], ne[:, 1]))) > MAX_RANGE_M:
        raise ValueError(f"a waypoint over {MAX_RANGE_M / 1000:.0f} km from home")
    alt = msg.alt_m if msg.alt_m is not None else layer_alt_m
    if not (math.isfinite(alt) and abs(alt) <= MAX_HEIGHT_M):
        raise ValueError(f"height {alt!r} is not an aircraft's")
    plan = PeerPlan(msg.vehicle, float(msg.t),
                    np.array([float(t) for t in msg.times_s if t is not None]), ne, float(alt),
                    math.inf if msg.committed_s is None else float(msg.committed_s))
    problem = plan.problem()
    if problem is not None:
        raise ValueError(problem)
    return plan


def at_height(mission: FourItemMission, alt_m: float, layer_alt_m: float) -> FourItemMission:
    """`mission` with Current, Next and the final Home at `alt_m` (the item 0 Home, never
    flown, at the layer). The final Home follows the commanded height too: near home the
    autopilot runs through Current and Next within seconds, and a final Home at the layer
    took an aircraft moved out of a conflict straight back down into it. A companion that
    dies mid-offset leaves its aircraft circling home at that height, which its peers know
    (its last 4-item mission, heights included, is what they predict it flies)."""
    return replace(mission, home=replace(mission.home, alt_m=layer_alt_m),
                   current=replace(mission.current, alt_m=alt_m),
                   next=replace(mission.next, alt_m=alt_m),
                   final_home=replace(mission.final_home, alt_m=alt_m))


def _fin(x: float, default: float = 0.0) -> float:
    return x if math.isfinite(x) else default


def level(alt_m: float, target_alt_m: float | None, tolerance_m: float) -> float:
    """The height the monitor is given: an aircraft within the height-keeping tolerance of its
    commanded height is at that height (as air traffic control counts an aircraft at its
    assigned level). Two aircraft at heights the vertical minimum apart, each keeping its
    height to +-0.5 m, would otherwise be predicted in conflict whenever they are near, and
    move for nothing."""
    if target_alt_m is not None and abs(alt_m - target_alt_m) <= tolerance_m:
        return target_alt_m
    return alt_m


class SeparationFeed:
    """One vehicle's separation monitor and the inputs it is fed (see the module docstring).
    Times are the daemon's clock (`SimClock.now()`)."""

    def __init__(self, mission: Mission, vehicle_id: str, layer_alt_m: float, *,
                 loiter_radius_m: float, config: MonitorConfig | None = None,
                 lookahead_s: float = 60.0) -> None:
        self.mission = mission
        self.vid = vehicle_id
        self.spec = mission.vehicle(vehicle_id)
        self.layer_alt_m = float(layer_alt_m)
        self.loiter_radius_m = loiter_radius_m  # of the final Home item (NAV_LOITER_UNLIM)
        self.hold_radius_m = (config or MonitorConfig()).rtl_radius_m  # the autopilot's own
        self.system_ids = {v.id: v.system_id for v in mission.vehicles}
        self.tolerance_m = min(HEIGHT_KEEPING_TOLERANCE_M,
                               0.1 * mission.safety.min_vertical_m)
        # Both sides of a pair must agree who moves: system ids from the mission (index + 1),
        # never from a config.
        self.monitor = SeparationMonitor(
            vehicle_id, self.spec.system_id, mission.safety, lookahead_s,
            layer_alt_m=layer_alt_m, floor_m=min(mission.min_height_m, layer_alt_m),
            ceiling_m=max(mission.max_height_m, layer_alt_m), config=config,
            peer_layers_m={v.id: mission.layer_height_m(v.id) for v in mission.vehicles
                           if v.id != vehicle_id})
        self.flown: FourItemMission | None = None  # the last mission the autopilot took
        self.flown_item = 1

    @property
    def commanded_alt_m(self) -> float:
        return self.monitor.commanded_alt_m

    # --- own state ---------------------------------------------------------------------------

    def _hold(self, tel: Telemetry, ne: tuple[float, float], active: bool) -> Hold | None:
        """The circle it holds on: before activation at its start (the SITL and the operator
        hold it there), circling home on the final item or in RTL/LOITER near home."""
        if not active:
            return Hold(self.spec.start_ne, self.hold_radius_m)
        home = self.mission.home_ne
        near = math.dist(ne, home)
        on_final = tel.mode is FlightMode.AUTO and tel.mission_current == FINAL_HOME_ITEM
        if on_final and near <= HOME_ZONE_FACTOR * self.loiter_radius_m:
            return Hold(home, self.loiter_radius_m)
        returning = tel.mode in (FlightMode.RTL, FlightMode.LOITER)
        if returning and near <= HOME_ZONE_FACTOR * self.hold_radius_m:
            return Hold(home, self.hold_radius_m)
        return None

    def own_track(self, tel: Telemetry, now: float, *, active: bool) -> PeerTrack | None:
        if not (tel.has_position and math.isfinite(tel.alt_rel_m)):
            return None
        p = self.mission.frame.to_local(tel.lat, tel.lon)
        ne = (float(p[0]), float(p[1]))
        vel = (_fin(tel.velocity_ne_mps[0]), _fin(tel.velocity_ne_mps[1]))
        target = self.commanded_alt_m
        return PeerTrack(self.vid, self.spec.system_id, now, ne,
                         level(float(tel.alt_rel_m), target, self.tolerance_m), vel,
                         target_alt_m=target, hold=self._hold(tel, ne, active))

    def own(self, tel: Telemetry, now: float, *, active: bool) -> None:
        track = self.own_track(tel, now, active=active)
        if track is not None:
            self.monitor.own_state(track, now)

    def published(self, tel: Telemetry, now: float, *, active: bool) -> dict[str, Any]:
        """The `separation` field of this vehicle's state (finite numbers only)."""
        out: dict[str, Any] = {
            "vel_ne_mps": [round(_fin(v), 2) for v in tel.velocity_ne_mps],
            "target_alt_m": round(self.commanded_alt_m, 2),
            "layer_alt_m": round(self.layer_alt_m, 2),
            "offset_m": round(self.monitor.offset_m, 2), "hold": None, "mission": None}
        track = self.own_track(tel, now, active=active)
        if track is not None and track.hold is not None:
            c = self.mission.frame.to_geo(track.hold.centre_ne_m)
            out["hold"] = {"lat": round(float(c[0]), 7), "lon": round(float(c[1]), 7),
                           "radius_m": track.hold.radius_m}
        m = self.flown
        if m is not None:
            item = tel.mission_current if tel.mission_current in (1, 2, 3) else self.flown_item
            out["mission"] = {
                "current": [m.current.lat, m.current.lon], "next": [m.next.lat, m.next.lon],
                "home": [m.final_home.lat, m.final_home.lon], "alt_m": m.current.alt_m,
                "home_alt_m": m.final_home.alt_m, "active_item": item,
                "loiter_radius_m": self.loiter_radius_m}
        return out

    # --- peers ---------------------------------------------------------------------------

    def peer(self, st: wire.State, now: float) -> bool:
        """A peer's state; False when it is not one the monitor can use (not of this team's
        mission, no position yet, values no aircraft has). States are unsigned: whatever one
        says, the monitor is never given a value its predictions cannot take."""
        vid = st.vehicle
        sysid = self.system_ids.get(vid)
        if vid == self.vid or sysid is None or st.lat is None or st.lon is None \
                or st.alt_m is None or not _sane(st):
            return False
        frame = self.mission.frame
        p = frame.to_local(st.lat, st.lon)
        sep = st.separation
        vel: tuple[float, float] = (0.0, 0.0)
        hold = None
        target = None
        if sep is not None:
            vel = sep.vel_ne_mps
            target = sep.target_alt_m
            if sep.hold is not None:
                c = frame.to_local(sep.hold.lat, sep.hold.lon)
                if not _near((float(c[0]), float(c[1]))):
                    return False
                hold = Hold((float(c[0]), float(c[1])), sep.hold.radius_m)
            if sep.layer_alt_m is not None:
                self.monitor.peer_layers_m[vid] = sep.layer_alt_m
        elif st.ground_speed_mps is not None and st.heading_deg is not None:
            h = math.radians(st.heading_deg)  # an older daemon: its nose for its track
            vel = (st.ground_speed_mps * math.cos(h), st.ground_speed_mps * math.sin(h))
        if not _near((float(p[0]), float(p[1]))):
            return False
        try:
            track = PeerTrack(vid, sysid, now, (float(p[0]), float(p[1])),
                              level(st.alt_m, target, self.tolerance_m), vel,
                              target_alt_m=target, hold=hold)
        except ValueError:
            return False
        self.monitor.peer_state(track, now)
        if sep is not None and sep.mission is not None:
            m = sep.mission

            def ne(q: tuple[float, float]) -> tuple[float, float]:
                x = frame.to_local(q[0], q[1])
                return (float(x[0]), float(x[1]))

            points = (ne(m.current), ne(m.next), ne(m.home))
            if all(_near(p) for p in points) and _height(m.alt_m) and _height(m.home_alt_m):
                with contextlib.suppress(ValueError):  # no mission to predict from
                    self.monitor.peer_mission(vid, LastMission(
                        *points, m.alt_m, active_item=m.active_item,
                        loiter_radius_m=m.loiter_radius_m, home_alt_m=m.home_alt_m), now)
        return True

    def describe(self, vehicle: str) -> dict[str, Any]:
        """What the monitor last heard of a peer, for the journal's conflict events."""
        t = self.monitor.peer_track(vehicle)
        if t is None:
            return {}
        return {"peer_alt_m": round(t.alt_m, 2), "peer_target_alt_m": t.target_alt_m,
                "peer_vel_ne_mps": [round(v, 1) for v in t.vel_ne_mps],
                "peer_hold": t.hold is not None}

    def lost(self, vehicle: str, now: float) -> None:
        """Its presence token is gone: its companion stopped."""
        self.monitor.peer_lost(vehicle, now)

    # --- the timer and its outputs ----------------------------------------------------------

    def tick(self, now: float) -> tuple[list[Action], list[SeparationEvent]]:
        self.monitor.handle_timer(now)
        return self.monitor.actions(), self.monitor.drain_events()

    def for_upload(self, mission: FourItemMission) -> FourItemMission:
        """`mission` at the commanded height: every item ahead flies it, whichever is active."""
        return at_height(mission, self.commanded_alt_m, self.layer_alt_m)

    def uploaded(self, mission: FourItemMission, active_item: int) -> None:
        self.flown, self.flown_item = mission, active_item

    def reupload_item(self, tel: Telemetry) -> int | None:
        """The autopilot's active item when the mission it flies has other heights than the
        commanded ones for the items still ahead (re-upload it, keeping that item); else
        None."""
        m = self.flown
        if m is None or tel.mode is not FlightMode.AUTO:
            return None
        item = tel.mission_current if tel.mission_current in (1, 2, 3) else self.flown_item
        want = self.for_upload(m)
        ahead = range(max(item, 1), 4)
        if all(abs(want.items[i].alt_m - m.items[i].alt_m) <= 0.5 for i in ahead):
            return None
        return item


def _height(x: float | None) -> bool:
    return x is None or (math.isfinite(x) and abs(x) <= MAX_HEIGHT_M)


def _near(ne: tuple[float, float]) -> bool:
    return all(math.isfinite(x) for x in ne) and math.hypot(*ne) <= MAX_RANGE_M


def _sane(st: wire.State) -> bool:
    sep = st.separation
    if not _height(st.alt_m):
        return False
    if sep is None:  # an older daemon: its ground speed and heading, if both are there
        gs, hdg = st.ground_speed_mps, st.heading_deg
        if gs is None or hdg is None:
            return True
        return math.isfinite(gs) and 0.0 <= gs <= MAX_SPEED_MPS and math.isfinite(hdg)
    v = sep.vel_ne_mps
    return (all(math.isfinite(x) for x in v) and math.hypot(*v) <= MAX_SPEED_MPS
            and _height(sep.target_alt_m) and _height(sep.layer_alt_m))


EVENT_KINDS = {"resolution_started": "separation_resolve",
               "resolution_cleared": "separation_resume"}


def event_kind(ev: SeparationEvent) -> str:
    """The journal's name of a monitor event: `separation_resolve`, `separation_resume`,
    otherwise `separation_<kind>` (conflict_predicted, peer_silent, separation_lost, ...)."""
    return EVENT_KINDS.get(ev.kind, f"separation_{ev.kind}")


def event_fields(ev: SeparationEvent) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in ev.data.items():
        if isinstance(v, float):
            out[k] = round(v, 2) if math.isfinite(v) else None
        elif isinstance(v, list | tuple):
            out[k] = ",".join(str(x) for x in v) or "-"
        else:
            out[k] = v
    return out
