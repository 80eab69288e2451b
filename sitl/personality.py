"""Autopilot personalities: how ArduPlane and PX4 encode modes and treat mission item 0."""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from sitl.vehicle import Mode

# ArduPlane custom_mode numbers (ArduPlane's mode enum).
ARDUPLANE_MODES: dict[Mode, int] = {
    Mode.MANUAL: 0, Mode.AUTO: 10, Mode.RTL: 11, Mode.LOITER: 12, Mode.TAKEOFF: 13,
    Mode.GUIDED: 15,
}
# Other ArduPlane modes a GCS may ask for, mapped to the nearest thing we fly.
ARDUPLANE_ALIASES: dict[int, Mode] = {1: Mode.LOITER, 2: Mode.LOITER, 5: Mode.LOITER,
                                      6: Mode.LOITER, 7: Mode.LOITER}

# PX4: custom_mode = main_mode << 16 | sub_mode << 24.
PX4_MAIN_MANUAL, PX4_MAIN_AUTO, PX4_MAIN_POSCTL = 1, 4, 3
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_RTL = 2, 3, 4, 5
PX4_MODES: dict[Mode, tuple[int, int]] = {
    Mode.MANUAL: (PX4_MAIN_MANUAL, 0),
    Mode.AUTO: (PX4_MAIN_AUTO, PX4_SUB_MISSION),
    Mode.RTL: (PX4_MAIN_AUTO, PX4_SUB_RTL),
    Mode.LOITER: (PX4_MAIN_AUTO, PX4_SUB_LOITER),
    Mode.GUIDED: (PX4_MAIN_AUTO, PX4_SUB_LOITER),
    Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
}


def px4_custom_mode(main: int, sub: int) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Personality:
    name: str
    autopilot_type: int  # HEARTBEAT.autopilot
    item0_is_home: bool
    rtl_at_mission_end: bool
    flight_sw_version: int

    def custom_mode(self, mode: Mode) -> int:
        if self.name == "ardupilot":
            return ARDUPLANE_MODES[mode]
        main, sub = PX4_MODES[mode]
        return px4_custom_mode(main, sub)

    def decode_mode(self, custom_mode: int) -> Mode | None:
        """The mode a SET_MODE / DO_SET_MODE custom_mode asks for, or None if not flyable."""
        if self.name == "ardupilot":
            for mode, number in ARDUPLANE_MODES.items():
                if number == custom_mode:
                    return mode
            return ARDUPLANE_ALIASES.get(custom_mode)
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        if main == PX4_MAIN_AUTO:
            return {PX4_SUB_MISSION: Mode.AUTO, PX4_SUB_RTL: Mode.RTL,
                    PX4_SUB_LOITER: Mode.LOITER, PX4_SUB_TAKEOFF: Mode.TAKEOFF}.get(sub)
        if main == PX4_MAIN_POSCTL:
            return Mode.LOITER
        return None

    def decode_command_mode(self, param2: float, param3: float) -> Mode | None:
        """MAV_CMD_DO_SET_MODE: ArduPilot puts custom_mode in param2; PX4 main/sub in 2/3."""
        if self.name == "ardupilot":
            return self.decode_mode(int(param2))
        return self.decode_mode(px4_custom_mode(int(param2), int(param3)))


ARDUPILOT = Personality(
    name="ardupilot",
    autopilot_type=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    item0_is_home=True,
    rtl_at_mission_end=True,
    flight_sw_version=(4 << 24) | (5 << 16) | (7 << 8) | 255,  # reports "4.5.7 official"
)
PX4 = Personality(
    name="px4",
    autopilot_type=mavlink.MAV_AUTOPILOT_PX4,
    item0_is_home=False,
    rtl_at_mission_end=False,
    flight_sw_version=(1 << 24) | (15 << 16) | (0 << 8) | 255,
)
PERSONALITIES = {p.name: p for p in (ARDUPILOT, PX4)}
