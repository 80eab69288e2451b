"""Mission items as the autopilot stores them (MAVLink MISSION_ITEM_INT fields, SI units)."""

from __future__ import annotations

from dataclasses import dataclass

# MAV_CMD numbers the navigator understands.
NAV_WAYPOINT = 16
NAV_LOITER_UNLIM = 17
NAV_LOITER_TURNS = 18
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_JUMP = 177
DO_CHANGE_SPEED = 178
NAV_COMMANDS = frozenset(
    {NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TURNS, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH,
     NAV_LAND, NAV_TAKEOFF}
)
# DO_* / condition commands that are accepted and stepped over (no effect in simulation).
PASSIVE_COMMANDS = frozenset({176, 179, 181, 183, 184, 189, 200, 201, 203, 205, 206, 211, 222})
SUPPORTED_COMMANDS = NAV_COMMANDS | PASSIVE_COMMANDS | {DO_JUMP, DO_CHANGE_SPEED}

# MAV_FRAME values for positions.
FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
FRAME_GLOBAL_TERRAIN_ALT = 10
FRAME_GLOBAL_TERRAIN_ALT_INT = 11
ABSOLUTE_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_INT})
RELATIVE_FRAMES = frozenset(
    {FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT,
     FRAME_GLOBAL_TERRAIN_ALT_INT}
)
SUPPORTED_FRAMES = ABSOLUTE_FRAMES | RELATIVE_FRAMES | {FRAME_MISSION}


@dataclass(frozen=True)
class MissionItem:
    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int  # latitude * 1e7 (or a plain integer for non-position commands)
    y: int  # longitude * 1e7
    z: float  # altitude, metres, in `frame`
    mission_type: int = 0

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7

    @property
    def has_position(self) -> bool:
        return self.command in NAV_COMMANDS and self.command != NAV_RETURN_TO_LAUNCH


def validate(item: MissionItem) -> str | None:
    """Return the MAV_MISSION_RESULT name for a bad item, or None when acceptable."""
    if item.command not in SUPPORTED_COMMANDS:
        return "MAV_MISSION_UNSUPPORTED"
    if item.has_position:
        if item.frame not in ABSOLUTE_FRAMES | RELATIVE_FRAMES:
            return "MAV_MISSION_UNSUPPORTED_FRAME"
        if not -90e7 <= item.x <= 90e7:
            return "MAV_MISSION_INVALID_PARAM5_X"
        if not -180e7 <= item.y <= 180e7:
            return "MAV_MISSION_INVALID_PARAM6_Y"
        if not -1000.0 <= item.z <= 20000.0:
            return "MAV_MISSION_INVALID_PARAM7"
    return None
