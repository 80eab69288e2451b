"""The simulated aircraft: JSBSim airframe + navigator + control laws + battery, no sockets.

`Vehicle.step()` advances one controller period (`ctrl_dt_s`, JSBSim runs an integer number
of steps inside it). Modes, the stored mission and its current item live here; the MAVLink
server (`sitl.protocol`) only translates messages into these calls and reads the state back.
Everything here is deterministic for a given configuration.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

from sitl import control as ctl
from sitl import missions as mi
from sitl.fdm import FDM_RATE_HZ, Fdm, FdmState

log = logging.getLogger("sitl.vehicle")

EARTH_A_M = 6378137.0
EARTH_E2 = 6.69437999014e-3


class Mode(enum.Enum):
    """Personality-neutral flight modes; `sitl.personality` maps them to MAVLink numbers."""

    MANUAL = "MANUAL"  # on the ground, disarmed or idling
    AUTO = "AUTO"
    RTL = "RTL"
    LOITER = "LOITER"
    GUIDED = "GUIDED"  # loiter at a commanded point (DO_REPOSITION)
    TAKEOFF = "TAKEOFF"


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    heading_deg: float = 0.0


@dataclass(frozen=True)
class VehicleConfig:
    home: Home
    start_lat_deg: float | None = None  # None: over home
    start_lon_deg: float | None = None
    start_rel_alt_m: float = 100.0
    on_ground: bool = False  # start disarmed on the runway at home instead of holding
    cruise_speed_mps: float = 18.0
    min_speed_mps: float = 12.0
    max_speed_mps: float = 22.0
    wp_radius_m: float = 30.0
    loiter_radius_m: float = 80.0
    rtl_rel_alt_m: float = 100.0
    min_nav_rel_alt_m: float = 20.0
    takeoff_rel_alt_m: float = 50.0
    endurance_s: float = 3600.0
    wind_speed_mps: float = 0.0  # steady wind, blowing from `wind_from_deg` (compass)
    wind_from_deg: float = 0.0
    ctrl_rate_hz: int = 40
    item0_is_home: bool = True  # ArduPilot: item 0 is home and never flown
    rtl_at_mission_end: bool = True  # ArduPlane goes RTL; PX4 loiters at the last item
    gains: ctl.Gains = field(default_factory=ctl.Gains)

    def __post_init__(self) -> None:
        if FDM_RATE_HZ % self.ctrl_rate_hz:
            raise ValueError(f"controller rate must divide {FDM_RATE_HZ} Hz")

    @property
    def wind_ne_mps(self) -> tuple[float, float]:
        """Wind velocity (north, east): the air moves away from `wind_from_deg`."""
        to = math.radians(self.wind_from_deg + 180.0)
        return (self.wind_speed_mps * math.cos(to), self.wind_speed_mps * math.sin(to))


@dataclass(frozen=True)
class ItemReached:
    seq: int


@dataclass(frozen=True)
class ModeChanged:
    mode: Mode
    reason: str


@dataclass(frozen=True)
class CurrentChanged:
    seq: int


@dataclass(frozen=True)
class Text:
    severity: int  # MAV_SEVERITY
    text: str


Event = ItemReached | ModeChanged | CurrentChanged | Text

# A battery sized so that a full charge lasts `endurance_s` at cruise: the electrical power
# drawn in level cruise at 18 m/s (shaft power measured in the sim / 0.75 motor+ESC efficiency).
CRUISE_ELECTRIC_W = 270.0
PACK_FULL_V = 25.2  # 6S LiPo
PACK_EMPTY_V = 21.0
MOTOR_EFFICIENCY = 0.75
AVIONICS_W = 5.0


class LocalTangent:
    """Flat-earth metres around a point: cheap, and metre-accurate over a few km."""

    def __init__(self, lat_deg: float, lon_deg: float) -> None:
        self.lat0 = lat_deg
        self.lon0 = lon_deg
        s = math.sin(math.radians(lat_deg))
        w = math.sqrt(1 - EARTH_E2 * s * s)
        r_n = EARTH_A_M / w  # prime vertical
        r_m = EARTH_A_M * (1 - EARTH_E2) / w**3  # meridian
        self.m_per_deg_lat = math.radians(1.0) * r_m
        self.m_per_deg_lon = math.radians(1.0) * r_n * math.cos(math.radians(lat_deg))

    def to_ne(self, lat: float, lon: float) -> tuple[float, float]:
        return ((lat - self.lat0) * self.m_per_deg_lat, (lon - self.lon0) * self.m_per_deg_lon)

    def to_geo(self, n: float, e: float) -> tuple[float, float]:
        return (self.lat0 + n / self.m_per_deg_lat, self.lon0 + e / self.m_per_deg_lon)


@dataclass
class NavStatus:
    """What the navigator is doing (for NAV_CONTROLLER_OUTPUT and tests)."""

    target_ne: tuple[float, float] = (0.0, 0.0)
    target_alt_msl_m: float = 0.0
    target_speed_mps: float = 18.0
    wp_dist_m: float = 0.0
    xtrack_m: float = 0.0
    on_leg: bool = False  # tracking a straight leg (not loitering)
    bank_dem_rad: float = 0.0
    pitch_dem_rad: float = 0.0
    nav_bearing_rad: float = 0.0
    loitering: bool = False


class Vehicle:
    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        # The RTL altitude above home: the autopilot's parameter (RTL_ALTITUDE / RTL_RETURN_ALT),
        # which a companion may set over MAVLink; every RTL, the failsafe's too, flies it.
        self.rtl_rel_alt_m = cfg.rtl_rel_alt_m
        self.home = cfg.home
        self.frame = LocalTangent(cfg.home.lat_deg, cfg.home.lon_deg)
        self.fdm = Fdm(terrain_alt_m=cfg.home.alt_msl_m)
        self.ctrl_dt_s = 1.0 / cfg.ctrl_rate_hz
        self._substeps = FDM_RATE_HZ // cfg.ctrl_rate_hz
        self.attitude = ctl.AttitudeController(cfg.gains)
        self.tecs = ctl.Tecs(cfg.gains)
        self.events: list[Event] = []
        self.mission: tuple[mi.MissionItem, ...] = ()
        self.current_seq = 0
        self.mission_complete = False
        self.speed_dem_mps = cfg.cruise_speed_mps
        self.nav = NavStatus(target_speed_mps=cfg.cruise_speed_mps)
        self.energy_used_j = 0.0
        self.charge_used_c = 0.0
        self._jump_counts: dict[int, int] = {}
        self._leg_origin: tuple[float, float] | None = None
        self._loiter_centre: tuple[float, float] = (0.0, 0.0)
        self._loiter_alt_msl = 0.0
        self._loiter_entry_t: float | None = None
        self._loiter_angle = 0.0
        self._loiter_prev_bearing: float | None = None
        self._takeoff_alt_msl = 0.0
        if cfg.on_ground:
            self.fdm.init(cfg.home.lat_deg, cfg.home.lon_deg, cfg.home.alt_msl_m,
                          cfg.home.heading_deg, 0.0, on_ground=True,
                          wind_ne_mps=cfg.wind_ne_mps)
            self.armed = False
            self.mode = Mode.MANUAL
        else:
            lat = cfg.home.lat_deg if cfg.start_lat_deg is None else cfg.start_lat_deg
            lon = cfg.home.lon_deg if cfg.start_lon_deg is None else cfg.start_lon_deg
            alt = cfg.home.alt_msl_m + cfg.start_rel_alt_m
            self.fdm.init(lat, lon, alt, cfg.home.heading_deg, cfg.cruise_speed_mps,
                          wind_ne_mps=cfg.wind_ne_mps)
            self.armed = True
            self.mode = Mode.LOITER
            self._loiter_centre = self.frame.to_ne(lat, lon)
            self._loiter_alt_msl = alt
        self.state: FdmState = self.fdm.state()
        self.t_s = 0.0

    # ----- queries --------------------------------------------------------------------
    @property
    def pos_ne(self) -> tuple[float, float]:
        return self.frame.to_ne(self.state.lat_deg, self.state.lon_deg)

    @property
    def rel_alt_m(self) -> float:
        return self.state.alt_msl_m - self.home.alt_msl_m

    @property
    def battery_remaining(self) -> float:
        total = CRUISE_ELECTRIC_W * self.cfg.endurance_s
        return max(0.0, 1.0 - self.energy_used_j / total)

    @property
    def battery_voltage_v(self) -> float:
        return PACK_EMPTY_V + (PACK_FULL_V - PACK_EMPTY_V) * self.battery_remaining

    @property
    def electric_power_w(self) -> float:
        return self.state.shaft_power_w / MOTOR_EFFICIENCY + AVIONICS_W

    @property
    def first_flyable_seq(self) -> int:
        return 1 if self.cfg.item0_is_home and len(self.mission) > 1 else 0

    # ----- commands (each returns whether it was accepted) ----------------------------
    def set_mode(self, mode: Mode, reason: str = "command",
                 point: tuple[float, float, float] | None = None) -> bool:
        """Switch mode; `point` is (lat, lon, alt_msl) for GUIDED/LOITER targets."""
        if mode is Mode.MANUAL:
            if not self.state.on_ground:
                return False
        elif not self.armed:
            return False
        if mode in (Mode.AUTO,) and not self.mission:
            return False
        if mode is Mode.TAKEOFF and not self.state.on_ground and self.rel_alt_m > 5.0:
            # Already flying: ArduPlane's TAKEOFF just climbs to the takeoff altitude.
            pass
        pos = self.pos_ne
        if mode in (Mode.LOITER, Mode.GUIDED):
            if point is not None:
                self._loiter_centre = self.frame.to_ne(point[0], point[1])
                self._loiter_alt_msl = point[2]
            else:
                self._loiter_centre = pos
                self._loiter_alt_msl = self.state.alt_msl_m
        if mode is Mode.AUTO:
            if self.mode is not Mode.AUTO:
                self._leg_origin = pos  # resume towards the current item from here
            self.mission_complete = False
            if self.cfg.item0_is_home and self.current_seq == 0:
                self._set_current(self.first_flyable_seq)
            self._begin_item()
        if mode is Mode.TAKEOFF:
            alt = self.cfg.takeoff_rel_alt_m if point is None else point[2] - self.home.alt_msl_m
            self._takeoff_alt_msl = self.home.alt_msl_m + max(alt, 10.0)
        changed = mode is not self.mode
        self.mode = mode
        if changed:
            self.events.append(ModeChanged(mode, reason))
        return True

    def arm(self, armed: bool, force: bool = False) -> bool:
        if armed == self.armed:
            return True
        if not armed and not self.state.on_ground and not force:
            return False
        self.armed = armed
        self.events.append(Text(6, "Arming motors" if armed else "Disarming motors"))
        if not armed:
            self.mode = Mode.MANUAL
        return True

    def replace_mission(self, items: tuple[mi.MissionItem, ...]) -> None:
        """Install a complete, validated mission (the old one is dropped atomically)."""
        self.mission = items
        self._jump_counts.clear()
        self.mission_complete = False
        self._set_current(self.first_flyable_seq if items else 0)
        if self.mode is Mode.AUTO:
            if items:
                self._leg_origin = self.pos_ne
                self._begin_item()
            else:
                self._mission_empty_in_auto()

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < max(len(self.mission), 1):
            return False
        if self.cfg.item0_is_home and seq == 0 and len(self.mission) > 1:
            seq = 1
        self.mission_complete = False
        self._set_current(seq)
        if self.mode is Mode.AUTO:
            self._leg_origin = self.pos_ne
            self._begin_item()
        return True

    def start_mission(self, first: int | None = None) -> bool:
        if not self.mission or not self.armed:
            return False
        if first is not None and 0 <= first < len(self.mission):
            self._set_current(first)
        return self.set_mode(Mode.AUTO, "mission start")

    def set_speed(self, speed_mps: float) -> bool:
        if speed_mps <= 0:
            return True  # "no change"
        self.speed_dem_mps = ctl.clamp(speed_mps, self.cfg.min_speed_mps, self.cfg.max_speed_mps)
        return True

    def set_home(self, home: Home) -> None:
        self.home = home

    # ----- simulation -----------------------------------------------------------------
    def step(self) -> None:
        """Advance one controller period."""
        s = self.state
        dt = self.ctrl_dt_s
        if not self.armed:
            self.fdm.set_controls(0.0, 0.0, 0.0, 0.0)
            self.fdm.set_brakes(True)
        elif self.mode is Mode.TAKEOFF or (
            self.mode is Mode.AUTO and self._current_item_is(mi.NAV_TAKEOFF)
        ):
            self._fly_takeoff(s, dt)
        else:
            self._fly_nav(s, dt)
        self.fdm.run(self._substeps)
        self.state = self.fdm.state()
        self.t_s += dt
        power = self.electric_power_w if self.armed else AVIONICS_W
        self.energy_used_j += power * dt
        self.charge_used_c += power / max(self.battery_voltage_v, 1.0) * dt

    def drain_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out

    # ----- navigation -----------------------------------------------------------------
    def _current_item_is(self, command: int) -> bool:
        return (
            0 <= self.current_seq < len(self.mission)
            and self.mission[self.current_seq].command == command
            and not self.mission_complete
        )

    def _set_current(self, seq: int) -> None:
        if seq != self.current_seq:
            self.current_seq = seq
            self.events.append(CurrentChanged(seq))
        self._loiter_entry_t = None
        self._loiter_angle = 0.0
        self._loiter_prev_bearing = None

    def _item_alt_msl(self, item: mi.MissionItem) -> float:
        if item.frame in mi.ABSOLUTE_FRAMES:
            alt = item.z
        elif item.z == 0.0:
            return self.state.alt_msl_m  # relative altitude 0: hold the present altitude
        else:
            alt = self.home.alt_msl_m + item.z
        return max(alt, self.home.alt_msl_m + self.cfg.min_nav_rel_alt_m)

    def _item_ne(self, item: mi.MissionItem) -> tuple[float, float]:
        if item.x == 0 and item.y == 0:
            return self.pos_ne  # 0,0 means "here", as in ArduPilot
        return self.frame.to_ne(item.lat_deg, item.lon_deg)

    def _begin_item(self) -> None:
        """Resolve non-navigation items at the current index, then set up the nav item."""
        for _ in range(len(self.mission) + 1):
            if not 0 <= self.current_seq < len(self.mission):
                self._finish_mission()
                return
            item = self.mission[self.current_seq]
            if item.command in mi.NAV_COMMANDS:
                if item.command == mi.NAV_RETURN_TO_LAUNCH:
                    self.events.append(ItemReached(item.seq))
                    self.set_mode(Mode.RTL, "mission RTL item")
                    return
                if self.cfg.item0_is_home and self.current_seq == 0:
                    self._set_current(1)
                    continue
                if self._leg_origin is None:
                    self._leg_origin = self.pos_ne
                return
            if item.command == mi.DO_CHANGE_SPEED:
                self.set_speed(item.param2)
            if item.command == mi.DO_JUMP:
                target, repeat = int(item.param1), int(item.param2)
                done = self._jump_counts.get(item.seq, 0)
                if (repeat < 0 or done < repeat) and 0 <= target < len(self.mission):
                    self._jump_counts[item.seq] = done + 1
                    self.events.append(ItemReached(item.seq))
                    self._set_current(target)
                    continue
            self.events.append(ItemReached(item.seq))
            self._set_current(self.current_seq + 1)
        self._finish_mission()

    def _advance(self) -> None:
        item = self.mission[self.current_seq]
        self.events.append(ItemReached(item.seq))
        self._leg_origin = self._item_ne(item) if item.has_position else self.pos_ne
        if self.current_seq + 1 >= len(self.mission):
            self._finish_mission()
            return
        self._set_current(self.current_seq + 1)
        self._begin_item()

    def _finish_mission(self) -> None:
        if self.mission_complete:
            return
        self.mission_complete = True
        self.events.append(Text(6, "Mission complete"))
        if self.cfg.rtl_at_mission_end:
            self.set_mode(Mode.RTL, "mission complete")
        else:
            self._loiter_centre = self.pos_ne if self._leg_origin is None else self._leg_origin
            self._loiter_alt_msl = self.state.alt_msl_m

    def _mission_empty_in_auto(self) -> None:
        if self.cfg.rtl_at_mission_end:
            self.set_mode(Mode.RTL, "mission cleared")
        else:
            self.set_mode(Mode.LOITER, "mission cleared")

    def _fly_nav(self, s: FdmState, dt: float) -> None:
        g = self.cfg.gains
        pos = self.pos_ne
        vel = (s.vn_mps, s.ve_mps)
        nav = self.nav
        speed = self.speed_dem_mps
        radius = self.cfg.loiter_radius_m
        direction = 1
        loiter: tuple[float, float] | None = None
        alt_dem = self._loiter_alt_msl
        nav.on_leg = False
        if self.mode is Mode.RTL:
            home = self.frame.to_ne(self.home.lat_deg, self.home.lon_deg)
            alt_dem = self.home.alt_msl_m + self.rtl_rel_alt_m
            loiter = home
        elif self.mode in (Mode.LOITER, Mode.GUIDED, Mode.MANUAL) or (
            self.mode is Mode.AUTO and (self.mission_complete or not self.mission)
        ):
            loiter = self._loiter_centre
        elif self.mode is Mode.AUTO:
            item = self.mission[self.current_seq]
            target = self._item_ne(item)
            alt_dem = self._item_alt_msl(item)
            dist = math.hypot(target[0] - pos[0], target[1] - pos[1])
            if item.command == mi.NAV_WAYPOINT:
                accept = item.param2 if item.param2 > 0 else self.cfg.wp_radius_m
                origin = self._leg_origin or pos
                leg = (target[0] - origin[0], target[1] - origin[1])
                leg_len = math.hypot(*leg)
                past = leg_len > 1.0 and (
                    (pos[0] - origin[0]) * leg[0] + (pos[1] - origin[1]) * leg[1]
                ) / leg_len >= leg_len
                if dist <= accept or (past and dist <= 3.0 * accept):
                    self._advance()
                    return self._fly_nav(s, dt) if self.mode is Mode.AUTO else None
                lat_acc, xtrack = ctl.l1_track(g, pos, vel, origin, target)
                nav.on_leg = True
                nav.xtrack_m = xtrack
                nav.target_ne = target
                nav.wp_dist_m = dist
                self._command(s, lat_acc, alt_dem, speed, dt)
                return
            if item.command == mi.NAV_LAND:
                loiter = target
            else:  # loiter items
                loiter = target
                if item.param3:
                    radius = abs(item.param3)
                    direction = 1 if item.param3 > 0 else -1
                if self._loiter_done(item, pos, target, radius):
                    self._advance()
                    return None
        if loiter is None:
            loiter = pos
        lat_acc, err = ctl.l1_loiter(g, pos, vel, loiter, radius, direction)
        nav.target_ne = loiter
        nav.wp_dist_m = math.hypot(loiter[0] - pos[0], loiter[1] - pos[1])
        nav.xtrack_m = err
        nav.loitering = True
        self._command(s, lat_acc, alt_dem, speed, dt)
        return None

    def _loiter_done(self, item: mi.MissionItem, pos: tuple[float, float],
                     centre: tuple[float, float], radius: float) -> bool:
        dist = math.hypot(pos[0] - centre[0], pos[1] - centre[1])
        if self._loiter_entry_t is None:
            if dist <= radius * 1.2:
                self._loiter_entry_t = self.t_s
                self._loiter_prev_bearing = math.atan2(pos[1] - centre[1], pos[0] - centre[0])
            return False
        bearing = math.atan2(pos[1] - centre[1], pos[0] - centre[0])
        if self._loiter_prev_bearing is not None:
            self._loiter_angle += abs(ctl.wrap_pi(bearing - self._loiter_prev_bearing))
        self._loiter_prev_bearing = bearing
        if item.command == mi.NAV_LOITER_TIME:
            return self.t_s - self._loiter_entry_t >= item.param1
        if item.command == mi.NAV_LOITER_TURNS:
            return self._loiter_angle >= 2 * math.pi * max(item.param1, 0.0)
        return False

    def _command(self, s: FdmState, lat_acc: float, alt_dem: float, speed: float,
                 dt: float) -> None:
        g = self.cfg.gains
        # Slew the bank demand (like a roll-rate limit) so a sharp turn does not overshoot.
        target = ctl.bank_for(lat_acc, g)
        step = g.max_roll_rate_rad_s * dt
        bank = ctl.clamp(target, self.nav.bank_dem_rad - step, self.nav.bank_dem_rad + step)
        pitch, throttle = self.tecs.update(
            alt_dem, speed, s.alt_msl_m, -s.vd_mps, s.airspeed_mps, dt
        )
        self.nav.bank_dem_rad = bank
        self.nav.pitch_dem_rad = pitch
        self.nav.target_alt_msl_m = alt_dem
        self.nav.target_speed_mps = speed
        ail, ele, rud = self.attitude.update(
            bank, pitch, s.roll_rad, s.pitch_rad, s.p_rad_s, s.q_rad_s, s.r_rad_s,
            s.beta_rad, s.airspeed_mps, dt,
        )
        self.fdm.set_brakes(False)
        self.fdm.set_controls(ail, ele, rud, throttle)

    def _fly_takeoff(self, s: FdmState, dt: float) -> None:
        g = self.cfg.gains
        if self.mode is Mode.AUTO:
            item = self.mission[self.current_seq]
            target_alt = self.home.alt_msl_m + max(item.z if item.frame in mi.RELATIVE_FRAMES
                                                   else item.z - self.home.alt_msl_m, 10.0)
        else:
            target_alt = self._takeoff_alt_msl
        self.fdm.set_brakes(False)
        hdg = math.radians(self.home.heading_deg)
        if s.on_ground and s.airspeed_mps < 13.0:
            # Ground roll: full power, wings level, steer on the runway heading.
            err = ctl.wrap_pi(hdg - s.yaw_rad)
            self.fdm.steer(ctl.clamp(3.0 * err, -1, 1))
            ail, ele, rud = self.attitude.update(
                0.0, math.radians(2.0), s.roll_rad, s.pitch_rad, s.p_rad_s, s.q_rad_s,
                s.r_rad_s, 0.0, max(s.airspeed_mps, 8.0), dt)
            self.fdm.set_controls(ail, ele, ctl.clamp(rud + 2.0 * err, -1, 1), 1.0)
            self.nav.target_alt_msl_m = target_alt
            return
        if s.alt_msl_m >= target_alt - 3.0:
            if self.mode is Mode.AUTO:
                self._leg_origin = self.pos_ne
                self._advance()
            else:
                self.set_mode(Mode.LOITER, "takeoff complete")
            return
        # Climb-out: full power, pitch for the climb, wings level on the runway heading.
        course_err = ctl.wrap_pi(hdg - s.course_rad)
        bank = ctl.clamp(0.5 * course_err, -math.radians(15), math.radians(15))
        pitch = math.radians(12.0) if s.airspeed_mps > 14.0 else math.radians(6.0)
        ail, ele, rud = self.attitude.update(
            bank, pitch, s.roll_rad, s.pitch_rad, s.p_rad_s, s.q_rad_s, s.r_rad_s,
            s.beta_rad, s.airspeed_mps, dt)
        self.fdm.set_controls(ail, ele, rud, 1.0)
        self.nav.target_alt_msl_m = target_alt
        self.tecs.reset()
        _ = g
