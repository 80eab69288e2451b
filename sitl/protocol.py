"""MAVLink autopilot protocol as a sans-I/O state machine driven by the socket loop.

`AutopilotServer.receive(msg, link, wall_s)` takes one decoded message from link `link`;
`tick(wall_s)` runs telemetry streams, the link-loss failsafe and mission-transfer timeouts;
`take_outgoing()` returns `(link, message)` pairs, `link=None` meaning every link. Flight
state comes from `sitl.vehicle.Vehicle`, whose `t_s` is the simulation clock: stream rates and
the failsafe timeout are in simulation seconds, transfer retries in wall seconds (the client
on the other end runs on the wall clock).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl import missions as mi
from sitl.personality import ARDUPILOT, Personality
from sitl.vehicle import (
    CurrentChanged,
    Home,
    ItemReached,
    Mode,
    ModeChanged,
    Text,
    Vehicle,
)

log = logging.getLogger("sitl.protocol")

Message = Any  # a pymavlink MAVLink_message
Outgoing = tuple[int | None, Message]

ML = mavlink
RESULT = {name: getattr(ML, name) for name in dir(ML) if name.startswith("MAV_MISSION_")}

# Default stream rates, Hz of simulation time (a GCS can change them).
DEFAULT_RATES_HZ: dict[int, float] = {
    ML.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    ML.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    ML.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    ML.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    ML.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    ML.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    ML.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    ML.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    ML.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
    ML.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 2.0,
    ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
}

SENSORS = (
    ML.MAV_SYS_STATUS_SENSOR_3D_GYRO | ML.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | ML.MAV_SYS_STATUS_SENSOR_3D_MAG | ML.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | ML.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE | ML.MAV_SYS_STATUS_SENSOR_GPS
    | ML.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | ML.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | ML.MAV_SYS_STATUS_SENSOR_YAW_POSITION | ML.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | ML.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | ML.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | ML.MAV_SYS_STATUS_AHRS | ML.MAV_SYS_STATUS_SENSOR_BATTERY | ML.MAV_SYS_STATUS_PREARM_CHECK
)
# No geofence is simulated, but a clear GEOFENCE health bit reads as "breached" to MAVProxy.
HEALTHY_ONLY = ML.MAV_SYS_STATUS_GEOFENCE
CAPABILITIES = (
    ML.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | ML.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | ML.MAV_PROTOCOL_CAPABILITY_MISSION_INT | ML.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | ML.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
# Commands that make their sender the controlling component (watched by the failsafe).
CONTROL_COMMANDS = frozenset({
    ML.MAV_CMD_COMPONENT_ARM_DISARM, ML.MAV_CMD_DO_SET_MODE, ML.MAV_CMD_MISSION_START,
    ML.MAV_CMD_NAV_RETURN_TO_LAUNCH, ML.MAV_CMD_NAV_LOITER_UNLIM, ML.MAV_CMD_DO_REPOSITION,
    ML.MAV_CMD_NAV_TAKEOFF, ML.MAV_CMD_DO_SET_MISSION_CURRENT, ML.MAV_CMD_DO_CHANGE_SPEED,
})
FORCE_DISARM_MAGIC = 21196.0


@dataclass(frozen=True)
class ServerConfig:
    system_id: int = 1
    component_id: int = 1
    personality: Personality = ARDUPILOT
    failsafe_timeout_s: float = 5.0  # simulation seconds of controller heartbeat silence
    controller: tuple[int, int] | None = None  # fixed controller; None: whoever commands us
    mission_capacity: int = 256
    transfer_retry_s: float = 0.4  # wall seconds before re-requesting a mission item
    transfer_retries: int = 8
    max_stream_wall_hz: float = 50.0
    unix_base_us: int = 0  # SYSTEM_TIME.time_unix_usec at simulation time 0


@dataclass
class _Upload:
    partner: tuple[int, int]
    link: int
    count: int
    mission_type: int
    items: list[mi.MissionItem] = field(default_factory=list)
    last_wall_s: float = 0.0
    retries: int = 0


@dataclass
class _Stream:
    interval_s: float
    next_sim_s: float = 0.0
    last_wall_s: float = -1e9


# The RTL altitude parameters (height above home, m) of each personality: settable; the
# companion sets its altitude layer there.
RTL_ALTITUDE_PARAMS = frozenset({"RTL_ALTITUDE", "RTL_RETURN_ALT"})
MAX_RTL_REL_ALT_M = 5000.0


class AutopilotServer:
    def __init__(self, vehicle: Vehicle, cfg: ServerConfig) -> None:
        self.v = vehicle
        self.cfg = cfg
        self.p = cfg.personality
        self._out: list[Outgoing] = []
        self._streams = {mid: _Stream(1.0 / hz) for mid, hz in DEFAULT_RATES_HZ.items()}
        self._upload: _Upload | None = None
        self.controller: tuple[int, int] | None = cfg.controller
        self.controller_link: int | None = None
        self.last_heartbeat_s: dict[tuple[int, int], float] = {}
        self.failsafe = False
        self.failsafe_count = 0
        self._params = self._make_params()
        self._builders: dict[int, Callable[[], Message]] = {
            ML.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            ML.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            ML.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            ML.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            ML.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            ML.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            ML.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            ML.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            ML.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            ML.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: self._nav_controller_output,
            ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }

    # ----- driver interface -------------------------------------------------------------
    def take_outgoing(self) -> list[Outgoing]:
        out, self._out = self._out, []
        return out

    def send(self, msg: Message, link: int | None = None) -> None:
        self._out.append((link, msg))

    def statustext(self, severity: int, text: str) -> None:
        log.info("%s", text)
        self.send(ML.MAVLink_statustext_message(severity, text.encode()[:50]))

    def receive(self, msg: Message, link: int, wall_s: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.cfg.system_id, self.cfg.component_id):
            return  # our own packet looped back
        handler = getattr(self, "_on_" + mtype.lower(), None)
        if handler is None:
            return
        target_sys = getattr(msg, "target_system", 0)
        if target_sys not in (0, self.cfg.system_id):
            return
        target_comp = getattr(msg, "target_component", 0)
        if target_comp not in (0, self.cfg.component_id) and mtype != "SET_MODE":
            return
        handler(msg, src, link, wall_s)

    def tick(self, wall_s: float) -> None:
        self._forward_vehicle_events()
        self._check_failsafe()
        self._check_upload_timeout(wall_s)
        sim = self.v.t_s
        min_wall = 1.0 / self.cfg.max_stream_wall_hz
        for mid, st in self._streams.items():
            if st.interval_s <= 0:
                continue
            due = sim >= st.next_sim_s and wall_s - st.last_wall_s >= min_wall
            if mid == ML.MAVLINK_MSG_ID_HEARTBEAT and wall_s - st.last_wall_s >= 1.0:
                due = True  # MAVSDK drops a link after 3 wall seconds without heartbeats
            if due:
                self.send(self._builders[mid]())
                st.next_sim_s = max(st.next_sim_s + st.interval_s, sim)
                st.last_wall_s = wall_s

    # ----- vehicle events and failsafe -------------------------------------------------
    def _forward_vehicle_events(self) -> None:
        for ev in self.v.drain_events():
            if isinstance(ev, ItemReached):
                self.send(ML.MAVLink_mission_item_reached_message(ev.seq))
                self.statustext(ML.MAV_SEVERITY_INFO, f"Reached waypoint #{ev.seq}")
            elif isinstance(ev, CurrentChanged):
                self.send(self._mission_current())
            elif isinstance(ev, ModeChanged):
                self.send(self._heartbeat())
                self.statustext(ML.MAV_SEVERITY_INFO, f"Mode {ev.mode.value} ({ev.reason})")
            elif isinstance(ev, Text):
                self.statustext(ev.severity, ev.text)

    def _is_controller(self, src: tuple[int, int]) -> bool:
        ctrl = self.controller
        # Component 0 in --controller means any component of that system (ArduPlane's
        # SYSID_MYGCS counts heartbeats by system id alone).
        return ctrl is not None and src[0] == ctrl[0] and ctrl[1] in (0, src[1])

    def _controller_heartbeat_s(self) -> float | None:
        times = [t for src, t in self.last_heartbeat_s.items() if self._is_controller(src)]
        return max(times) if times else None

    def _check_failsafe(self) -> None:
        last = self._controller_heartbeat_s()
        if last is None:
            return
        silent_s = self.v.t_s - last
        if not self.failsafe and silent_s > self.cfg.failsafe_timeout_s:
            self.failsafe = True
            self.failsafe_count += 1
            self.statustext(ML.MAV_SEVERITY_CRITICAL,
                            f"Failsafe: GCS long, {silent_s:.1f}s silent")
            if self.v.armed and self.v.mode not in (Mode.RTL, Mode.MANUAL):
                self.v.set_mode(Mode.RTL, "link-loss failsafe")
                self._forward_vehicle_events()
        elif self.failsafe and silent_s <= self.cfg.failsafe_timeout_s:
            self.failsafe = False
            self.statustext(ML.MAV_SEVERITY_WARNING, "Failsafe cleared: GCS link regained")

    def _note_controller(self, src: tuple[int, int], link: int) -> None:
        if self.cfg.controller is None and src[0] != 0:
            if self.controller != src:
                log.info("controller is now %d:%d", *src)
            self.controller = src
        if self._is_controller(src):
            self.controller_link = link

    # ----- incoming: link --------------------------------------------------------------
    def _on_heartbeat(self, msg: Message, src: tuple[int, int], link: int, wall_s: float) -> None:
        if msg.type in (ML.MAV_TYPE_FIXED_WING,) and msg.autopilot != ML.MAV_AUTOPILOT_INVALID:
            return  # another autopilot
        self.last_heartbeat_s[src] = self.v.t_s
        if self._is_controller(src):
            self._check_failsafe()

    def _on_timesync(self, msg: Message, src: tuple[int, int], link: int, wall_s: float) -> None:
        if msg.tc1 == 0:
            self.send(ML.MAVLink_timesync_message(int(wall_s * 1e9), msg.ts1), link)

    # ----- incoming: parameters ---------------------------------------------------------
    def _make_params(self) -> list[tuple[str, float]]:
        v, c = self.v.cfg, self.cfg
        if self.p.name == "ardupilot":
            return [
                ("SYSID_THISMAV", float(c.system_id)),
                ("FS_LONG_TIMEOUT", c.failsafe_timeout_s),
                ("FS_LONG_ACTN", 1.0),
                ("FS_GCS_ENABL", 1.0),
                ("WP_RADIUS", v.wp_radius_m),
                ("WP_LOITER_RAD", v.loiter_radius_m),
                ("RTL_ALTITUDE", v.rtl_rel_alt_m),
                ("AIRSPEED_CRUISE", v.cruise_speed_mps),
                ("AIRSPEED_MIN", v.min_speed_mps),
                ("AIRSPEED_MAX", v.max_speed_mps),
                ("ROLL_LIMIT_DEG", 35.0),
            ]
        return [
            ("MAV_SYS_ID", float(c.system_id)),
            ("COM_DL_LOSS_T", c.failsafe_timeout_s),
            ("NAV_DLL_ACT", 2.0),
            ("NAV_ACC_RAD", v.wp_radius_m),
            ("NAV_LOITER_RAD", v.loiter_radius_m),
            ("RTL_RETURN_ALT", v.rtl_rel_alt_m),
            ("FW_AIRSPD_TRIM", v.cruise_speed_mps),
            ("FW_AIRSPD_MIN", v.min_speed_mps),
            ("FW_AIRSPD_MAX", v.max_speed_mps),
            ("FW_R_LIM", 35.0),
        ]

    def _param_value(self, index: int) -> Message:
        name, value = self._params[index]
        return ML.MAVLink_param_value_message(
            name.encode(), value, ML.MAV_PARAM_TYPE_REAL32, len(self._params), index
        )

    def _on_param_request_list(self, msg: Message, src: tuple[int, int], link: int,
                               wall_s: float) -> None:
        for i in range(len(self._params)):
            self.send(self._param_value(i), link)

    def _on_param_request_read(self, msg: Message, src: tuple[int, int], link: int,
                               wall_s: float) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        for i, (pname, _) in enumerate(self._params):
            if i == msg.param_index or (msg.param_index < 0 and pname == name):
                self.send(self._param_value(i), link)
                return

    def _on_param_set(self, msg: Message, src: tuple[int, int], link: int, wall_s: float) -> None:
        # The RTL altitude is settable (a companion staggers it by altitude layer) and flown
        # from then on; every other parameter is read-only here: echoing the unchanged value
        # tells the GCS so.
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        for i, (pname, _) in enumerate(self._params):
            if pname != name:
                continue
            value = float(msg.param_value)
            if name in RTL_ALTITUDE_PARAMS and math.isfinite(value) and \
                    0.0 <= value <= MAX_RTL_REL_ALT_M:
                self.v.rtl_rel_alt_m = value
                self._params[i] = (name, value)
                self.statustext(ML.MAV_SEVERITY_INFO, f"{name} set to {value:g}")
            else:
                self.statustext(ML.MAV_SEVERITY_WARNING, f"{name} is read-only in SITL"
                                if name not in RTL_ALTITUDE_PARAMS
                                else f"{name} = {value!r} refused")
            self.send(self._param_value(i), link)
            return

    # ----- incoming: modes and commands ---------------------------------------------------
    def _on_set_mode(self, msg: Message, src: tuple[int, int], link: int, wall_s: float) -> None:
        if msg.target_system != self.cfg.system_id:
            return
        self._note_controller(src, link)
        mode = self.p.decode_mode(msg.custom_mode)
        if mode is None or not self._set_mode(mode):
            self.statustext(ML.MAV_SEVERITY_WARNING, f"Mode change to {msg.custom_mode} failed")

    def _set_mode(self, mode: Mode) -> bool:
        if mode is Mode.AUTO and self.v.mode is Mode.AUTO:
            return True
        return self.v.set_mode(mode, "command")

    def _on_command_long(self, msg: Message, src: tuple[int, int], link: int,
                         wall_s: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self._command(msg.command, params, src, link, wall_s, int_frame=None)

    def _on_command_int(self, msg: Message, src: tuple[int, int], link: int,
                        wall_s: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7,
                  msg.z)
        self._command(msg.command, params, src, link, wall_s, int_frame=msg.frame)

    def _ack(self, command: int, result: int, src: tuple[int, int], link: int) -> None:
        self.send(ML.MAVLink_command_ack_message(command, result, 0, 0, src[0], src[1]), link)

    def _command(self, cmd: int, p: tuple[float, ...], src: tuple[int, int], link: int,
                 wall_s: float, int_frame: int | None) -> None:
        accepted, denied = ML.MAV_RESULT_ACCEPTED, ML.MAV_RESULT_DENIED
        result: int
        followup: Message | None = None
        v = self.v
        if cmd in (ML.MAV_CMD_REQUEST_MESSAGE, ML.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                   ML.MAV_CMD_GET_HOME_POSITION, ML.MAV_CMD_SET_MESSAGE_INTERVAL):
            result, followup = self._command_info(cmd, p)
        else:
            if cmd in CONTROL_COMMANDS:
                self._note_controller(src, link)
            if cmd == ML.MAV_CMD_COMPONENT_ARM_DISARM:
                result = accepted if v.arm(p[0] > 0.5, force=p[1] == FORCE_DISARM_MAGIC) \
                    else denied
            elif cmd == ML.MAV_CMD_DO_SET_MODE:
                mode = self.p.decode_command_mode(p[1], p[2])
                result = accepted if mode is not None and self._set_mode(mode) else denied
            elif cmd == ML.MAV_CMD_MISSION_START:
                first = int(p[0]) if p[0] >= 1 else None
                result = accepted if v.start_mission(first) else denied
            elif cmd == ML.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                result = accepted if v.set_mode(Mode.RTL, "command") else denied
            elif cmd in (ML.MAV_CMD_NAV_LOITER_UNLIM, ML.MAV_CMD_DO_REPOSITION):
                point = self._command_point(p, int_frame)
                mode = Mode.LOITER if cmd == ML.MAV_CMD_NAV_LOITER_UNLIM else Mode.GUIDED
                result = accepted if v.set_mode(mode, "command", point) else denied
            elif cmd == ML.MAV_CMD_NAV_TAKEOFF:
                alt = p[6]
                if math.isnan(alt) or alt <= 0:
                    alt_msl = v.home.alt_msl_m + v.cfg.takeoff_rel_alt_m
                elif self.p.name == "px4" and int_frame is None:
                    alt_msl = alt  # PX4 takes AMSL in param7
                else:
                    alt_msl = v.home.alt_msl_m + alt
                ok = v.armed and v.set_mode(Mode.TAKEOFF, "command", (0.0, 0.0, alt_msl))
                result = accepted if ok else denied
            elif cmd == ML.MAV_CMD_DO_SET_MISSION_CURRENT:
                result = accepted if v.set_current(int(p[0])) else denied
                followup = self._mission_current()
            elif cmd == ML.MAV_CMD_DO_CHANGE_SPEED:
                result = accepted if v.set_speed(p[1]) else denied
            elif cmd == ML.MAV_CMD_DO_SET_HOME:
                if p[0] >= 0.5:
                    s = v.state
                    v.set_home(Home(s.lat_deg, s.lon_deg, s.alt_msl_m - v.rel_alt_m,
                                    v.home.heading_deg))
                else:
                    v.set_home(Home(p[4], p[5], p[6], v.home.heading_deg))
                result = accepted
                followup = self._home_position()
            else:
                result = ML.MAV_RESULT_UNSUPPORTED
        self._ack(cmd, result, src, link)
        if followup is not None:
            self.send(followup, link if cmd != ML.MAV_CMD_DO_SET_MISSION_CURRENT else None)
        self._forward_vehicle_events()

    def _command_point(self, p: tuple[float, ...], int_frame: int | None
                       ) -> tuple[float, float, float] | None:
        lat, lon, alt = p[4], p[5], p[6]
        if any(math.isnan(x) for x in (lat, lon)) or (lat == 0 and lon == 0):
            return None
        if math.isnan(alt):
            alt_msl = self.v.state.alt_msl_m
        elif int_frame in mi.RELATIVE_FRAMES:
            alt_msl = self.v.home.alt_msl_m + alt
        else:
            alt_msl = alt
        return (lat, lon, alt_msl)

    def _command_info(self, cmd: int, p: tuple[float, ...]) -> tuple[int, Message | None]:
        if cmd == ML.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ML.MAV_RESULT_ACCEPTED, self._autopilot_version()
        if cmd == ML.MAV_CMD_GET_HOME_POSITION:
            return ML.MAV_RESULT_ACCEPTED, self._home_position()
        msg_id = int(p[0])
        if cmd == ML.MAV_CMD_REQUEST_MESSAGE:
            builder = self._builders.get(msg_id)
            if builder is None:
                return ML.MAV_RESULT_UNSUPPORTED, None
            return ML.MAV_RESULT_ACCEPTED, builder()
        # SET_MESSAGE_INTERVAL: interval in us; -1 disables, 0 restores the default.
        if msg_id not in self._builders or msg_id == ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return ML.MAV_RESULT_UNSUPPORTED, None
        interval_us = p[1]
        if interval_us == 0:
            interval_s = 1.0 / DEFAULT_RATES_HZ.get(msg_id, 1.0)
        elif interval_us < 0:
            if msg_id == ML.MAVLINK_MSG_ID_HEARTBEAT:
                return ML.MAV_RESULT_DENIED, None
            interval_s = 0.0
        else:
            interval_s = interval_us / 1e6
        st = self._streams.setdefault(msg_id, _Stream(interval_s))
        st.interval_s = interval_s
        st.next_sim_s = self.v.t_s
        return ML.MAV_RESULT_ACCEPTED, None

    # ----- incoming: mission protocol -----------------------------------------------------
    def _mission_ack(self, result: int, mission_type: int, src: tuple[int, int],
                     link: int) -> None:
        self.send(ML.MAVLink_mission_ack_message(src[0], src[1], result, mission_type), link)

    def _on_mission_count(self, msg: Message, src: tuple[int, int], link: int,
                          wall_s: float) -> None:
        mtype = msg.mission_type
        up = self._upload
        if up is not None and up.partner != src:
            self._mission_ack(ML.MAV_MISSION_DENIED, mtype, src, link)
            return
        if mtype != ML.MAV_MISSION_TYPE_MISSION:
            result = ML.MAV_MISSION_ACCEPTED if msg.count == 0 else ML.MAV_MISSION_UNSUPPORTED
            self._mission_ack(result, mtype, src, link)
            return
        self._note_controller(src, link)
        if msg.count > self.cfg.mission_capacity:
            self._upload = None
            self._mission_ack(ML.MAV_MISSION_NO_SPACE, mtype, src, link)
            return
        if msg.count == 0:
            self._upload = None
            self.v.replace_mission(())
            self._mission_ack(ML.MAV_MISSION_ACCEPTED, mtype, src, link)
            self._forward_vehicle_events()
            return
        self._upload = _Upload(src, link, msg.count, mtype, last_wall_s=wall_s)
        self._request_next(wall_s)

    def _request_next(self, wall_s: float) -> None:
        up = self._upload
        assert up is not None
        up.last_wall_s = wall_s
        self.send(ML.MAVLink_mission_request_int_message(
            up.partner[0], up.partner[1], len(up.items), up.mission_type), up.link)

    def _on_mission_item_int(self, msg: Message, src: tuple[int, int], link: int,
                             wall_s: float) -> None:
        self._upload_item(msg, int(msg.x), int(msg.y), src, link, wall_s)

    def _on_mission_item(self, msg: Message, src: tuple[int, int], link: int,
                         wall_s: float) -> None:
        self._upload_item(msg, round(msg.x * 1e7), round(msg.y * 1e7), src, link, wall_s)

    def _upload_item(self, msg: Message, x: int, y: int, src: tuple[int, int], link: int,
                     wall_s: float) -> None:
        up = self._upload
        if up is None or up.partner != src or msg.mission_type != up.mission_type:
            return
        expected = len(up.items)
        if msg.seq != expected:
            # Duplicate or out of order: ask again for the one we need.
            self._request_next(wall_s)
            return
        item = mi.MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                              msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z,
                              msg.mission_type)
        problem = mi.validate(item)
        if problem is not None:
            self._upload = None
            self._mission_ack(RESULT[problem], up.mission_type, src, link)
            self.statustext(ML.MAV_SEVERITY_WARNING,
                            f"Mission item {msg.seq} rejected: {problem}")
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request_next(wall_s)
            return
        self._upload = None
        self.v.replace_mission(tuple(up.items))
        self._mission_ack(ML.MAV_MISSION_ACCEPTED, up.mission_type, src, link)
        self.statustext(ML.MAV_SEVERITY_INFO, f"Flight plan received ({up.count} items)")
        self._forward_vehicle_events()
        self.send(self._mission_current())

    def _check_upload_timeout(self, wall_s: float) -> None:
        up = self._upload
        if up is None or wall_s - up.last_wall_s < self.cfg.transfer_retry_s:
            return
        if up.retries >= self.cfg.transfer_retries:
            self._upload = None
            self._mission_ack(ML.MAV_MISSION_OPERATION_CANCELLED, up.mission_type, up.partner,
                              up.link)
            self.statustext(ML.MAV_SEVERITY_WARNING,
                            f"Mission upload timed out at item {len(up.items)}/{up.count}; "
                            "kept the old mission")
            return
        up.retries += 1
        self._request_next(wall_s)

    def _on_mission_ack(self, msg: Message, src: tuple[int, int], link: int,
                        wall_s: float) -> None:
        up = self._upload
        if up is not None and up.partner == src and msg.type != ML.MAV_MISSION_ACCEPTED:
            self._upload = None  # the client gave up its upload
            self.statustext(ML.MAV_SEVERITY_WARNING, "Mission upload cancelled by the client")

    def _on_mission_request_list(self, msg: Message, src: tuple[int, int], link: int,
                                 wall_s: float) -> None:
        count = len(self.v.mission) if msg.mission_type == ML.MAV_MISSION_TYPE_MISSION else 0
        self.send(ML.MAVLink_mission_count_message(src[0], src[1], count, msg.mission_type),
                  link)

    def _download_item(self, seq: int, mission_type: int, src: tuple[int, int],
                       link: int) -> mi.MissionItem | None:
        items = self.v.mission if mission_type == ML.MAV_MISSION_TYPE_MISSION else ()
        if not 0 <= seq < len(items):
            self._mission_ack(ML.MAV_MISSION_INVALID_SEQUENCE, mission_type, src, link)
            return None
        return items[seq]

    def _on_mission_request_int(self, msg: Message, src: tuple[int, int], link: int,
                                wall_s: float) -> None:
        it = self._download_item(msg.seq, msg.mission_type, src, link)
        if it is not None:
            self.send(ML.MAVLink_mission_item_int_message(
                src[0], src[1], it.seq, it.frame, it.command, int(it.seq == self.v.current_seq),
                it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
                it.mission_type), link)

    def _on_mission_request(self, msg: Message, src: tuple[int, int], link: int,
                            wall_s: float) -> None:
        it = self._download_item(msg.seq, msg.mission_type, src, link)
        if it is not None:
            self.send(ML.MAVLink_mission_item_message(
                src[0], src[1], it.seq, it.frame, it.command, int(it.seq == self.v.current_seq),
                it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x / 1e7,
                it.y / 1e7, it.z, it.mission_type), link)

    def _on_mission_clear_all(self, msg: Message, src: tuple[int, int], link: int,
                              wall_s: float) -> None:
        if msg.mission_type in (ML.MAV_MISSION_TYPE_MISSION, ML.MAV_MISSION_TYPE_ALL):
            self._note_controller(src, link)
            self.v.replace_mission(())
            self._forward_vehicle_events()
        self._mission_ack(ML.MAV_MISSION_ACCEPTED, msg.mission_type, src, link)
        self.send(self._mission_current())

    def _on_mission_set_current(self, msg: Message, src: tuple[int, int], link: int,
                                wall_s: float) -> None:
        self._note_controller(src, link)
        if not self.v.set_current(msg.seq):
            self.statustext(ML.MAV_SEVERITY_WARNING, f"Cannot set current item {msg.seq}")
        self._forward_vehicle_events()
        self.send(self._mission_current())

    # ----- outgoing builders --------------------------------------------------------------
    def _boot_ms(self) -> int:
        return int(self.v.t_s * 1000) & 0xFFFFFFFF

    def _heartbeat(self) -> Message:
        v = self.v
        base = ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if v.armed:
            base |= ML.MAV_MODE_FLAG_SAFETY_ARMED
        if v.mode is not Mode.MANUAL:
            base |= ML.MAV_MODE_FLAG_STABILIZE_ENABLED | ML.MAV_MODE_FLAG_GUIDED_ENABLED
        if v.mode in (Mode.AUTO, Mode.RTL, Mode.LOITER, Mode.TAKEOFF):
            base |= ML.MAV_MODE_FLAG_AUTO_ENABLED
        if v.mode is Mode.MANUAL:
            base |= ML.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        status = ML.MAV_STATE_ACTIVE if v.armed else ML.MAV_STATE_STANDBY
        if self.failsafe:
            status = ML.MAV_STATE_CRITICAL
        return ML.MAVLink_heartbeat_message(
            ML.MAV_TYPE_FIXED_WING, self.p.autopilot_type, base, self.p.custom_mode(v.mode),
            status, 3)

    def _sys_status(self) -> Message:
        v = self.v
        current_ca = int(v.electric_power_w / v.battery_voltage_v * 100) if v.armed else 50
        return ML.MAVLink_sys_status_message(
            SENSORS, SENSORS, SENSORS | HEALTHY_ONLY, 150, int(v.battery_voltage_v * 1000),
            current_ca,
            round(v.battery_remaining * 100), 0, 0, 0, 0, 0, 0)

    def _gps_raw_int(self) -> Message:
        s = self.v.state
        return ML.MAVLink_gps_raw_int_message(
            int(s.t_s * 1e6), ML.GPS_FIX_TYPE_3D_FIX, round(s.lat_deg * 1e7),
            round(s.lon_deg * 1e7), int(s.alt_msl_m * 1000), 80, 120,
            int(s.groundspeed_mps * 100), int(math.degrees(s.course_rad) * 100) % 36000, 14)

    def _global_position_int(self) -> Message:
        s = self.v.state
        return ML.MAVLink_global_position_int_message(
            self._boot_ms(), round(s.lat_deg * 1e7), round(s.lon_deg * 1e7),
            int(s.alt_msl_m * 1000), int(self.v.rel_alt_m * 1000), int(s.vn_mps * 100),
            int(s.ve_mps * 100), int(s.vd_mps * 100), int(math.degrees(s.yaw_rad) * 100) % 36000)

    def _local_position_ned(self) -> Message:
        s = self.v.state
        n, e = self.v.pos_ne
        return ML.MAVLink_local_position_ned_message(
            self._boot_ms(), n, e, -self.v.rel_alt_m, s.vn_mps, s.ve_mps, s.vd_mps)

    def _attitude(self) -> Message:
        s = self.v.state
        yaw = s.yaw_rad if s.yaw_rad <= math.pi else s.yaw_rad - 2 * math.pi
        return ML.MAVLink_attitude_message(self._boot_ms(), s.roll_rad, s.pitch_rad, yaw,
                                           s.p_rad_s, s.q_rad_s, s.r_rad_s)

    def _vfr_hud(self) -> Message:
        s = self.v.state
        return ML.MAVLink_vfr_hud_message(
            s.airspeed_mps, s.groundspeed_mps, int(math.degrees(s.yaw_rad)) % 360,
            round(s.throttle * 100), s.alt_msl_m, -s.vd_mps)

    def _extended_sys_state(self) -> Message:
        v = self.v
        if v.state.on_ground:
            landed = ML.MAV_LANDED_STATE_ON_GROUND
            if v.armed and v.mode is Mode.TAKEOFF:
                landed = ML.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = ML.MAV_LANDED_STATE_IN_AIR
        return ML.MAVLink_extended_sys_state_message(ML.MAV_VTOL_STATE_UNDEFINED, landed)

    def _battery_status(self) -> Message:
        v = self.v
        cell_mv = int(v.battery_voltage_v / 6 * 1000)
        voltages = [cell_mv] * 6 + [65535] * 4
        current_ca = int(v.electric_power_w / v.battery_voltage_v * 100) if v.armed else 50
        remaining_s = int(v.battery_remaining * v.cfg.endurance_s)
        return ML.MAVLink_battery_status_message(
            0, ML.MAV_BATTERY_FUNCTION_ALL, ML.MAV_BATTERY_TYPE_LIPO, 32767, voltages,
            current_ca, int(v.charge_used_c / 3.6), int(v.energy_used_j / 100),
            round(v.battery_remaining * 100), remaining_s, ML.MAV_BATTERY_CHARGE_STATE_OK)

    def _system_time(self) -> Message:
        return ML.MAVLink_system_time_message(
            self.cfg.unix_base_us + int(self.v.t_s * 1e6), self._boot_ms())

    def mission_state(self) -> int:
        v = self.v
        if not v.mission:
            state = ML.MISSION_STATE_NO_MISSION
        elif v.mission_complete:
            state = ML.MISSION_STATE_COMPLETE
        elif v.mode is Mode.AUTO:
            state = ML.MISSION_STATE_ACTIVE
        elif v.mode is Mode.RTL:
            state = ML.MISSION_STATE_PAUSED
        else:
            state = ML.MISSION_STATE_NOT_STARTED
        return int(state)

    def _mission_current(self) -> Message:
        v = self.v
        n = len(v.mission)
        total = max(n - 1, 0) if self.p.item0_is_home else n
        return ML.MAVLink_mission_current_message(
            v.current_seq, total, self.mission_state(), int(v.mode is Mode.AUTO))

    def _home_position(self) -> Message:
        h = self.v.home
        return ML.MAVLink_home_position_message(
            round(h.lat_deg * 1e7), round(h.lon_deg * 1e7), int(h.alt_msl_m * 1000),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.v.t_s * 1e6))

    def _nav_controller_output(self) -> Message:
        v = self.v
        nav = v.nav
        n, e = v.pos_ne
        bearing = math.degrees(math.atan2(nav.target_ne[1] - e, nav.target_ne[0] - n))
        return ML.MAVLink_nav_controller_output_message(
            math.degrees(nav.bank_dem_rad), math.degrees(nav.pitch_dem_rad),
            int(math.degrees(v.state.course_rad)), int(bearing), min(int(nav.wp_dist_m), 65535),
            nav.target_alt_msl_m - v.state.alt_msl_m,
            nav.target_speed_mps - v.state.airspeed_mps, nav.xtrack_m)

    def _autopilot_version(self) -> Message:
        return ML.MAVLink_autopilot_version_message(
            CAPABILITIES, self.p.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
            0x1209, 0x5741, 0xEC000 + self.cfg.system_id)
