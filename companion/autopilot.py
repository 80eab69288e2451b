"""MAVSDK 4 adapter: the only module that imports mavsdk.

It connects to the vehicle's autopilot by URL with the vehicle's own MAVLink system id and an
onboard-computer component id, turns telemetry into plain frozen dataclasses, uploads 4-item
missions and changes modes. Every call has a timeout; every MAVSDK failure leaves as an
`AutopilotError` subclass, so the daemon never sees a MAVSDK type.

Autopilot personality comes from the heartbeat's autopilot type (MAVSDK reads it), never from
the config: ArduPilot keeps mission item 0 for home and never flies it, so Home, Current, Next,
Home maps straight onto seq 0..3; PX4 flies item 0, so after every upload the current item is
set to 1. We set it on both (ArduPilot keeps its current index across an upload while in AUTO,
so it needs the same nudge), but only PX4 *requires* it before `start_mission`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine, Mapping
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any, TypeVar

from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, MavsdkError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionItem as RawItem
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode as MavFlightMode
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.logging import LogLevel, log_subscribe

from ecops.waypoints import FourItemMission, ItemKind, MissionItem

log = logging.getLogger(__name__)

# MAVLink constants we put into mission items.
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_MISSION_TYPE_MISSION = 0

__all__ = [
    "AutopilotError", "AutopilotLink", "AutopilotRejected", "AutopilotTimeout", "FlightMode",
    "LinkState", "NotConnected", "Personality", "RtlAltitude", "Telemetry", "mission_items",
    "route_mavsdk_logs", "rtl_altitude_params",
]

_ = ComponentType  # re-exported by mavsdk.asyncio; we configure ids by hand instead


class AutopilotError(Exception):
    """Any failure talking to the autopilot."""


class AutopilotTimeout(AutopilotError):
    """The autopilot did not answer in time."""


class AutopilotRejected(AutopilotError):
    """The autopilot answered, and said no (or MAVSDK could not carry the request)."""


class NotConnected(AutopilotError):
    """No autopilot is connected right now."""


class _MissingParam(AutopilotError):
    """The autopilot has no parameter of that name (try the next candidate)."""


class _WrongType(AutopilotError):
    """The parameter is not of the type asked for."""


# A mission upload that times out (no answer, or MAVSDK's own retransmissions ran out on a lossy
# link: MissionRawResult TIMEOUT, 3-5 of 20 uploads at 20 % loss) or finds a transfer still
# running (BUSY) is tried again here, a bounded number of times with growing pauses (wall s).
# Anything else (the autopilot said no) is not retried: it would say no again.
UPLOAD_ATTEMPTS = 4
UPLOAD_BACKOFF_S = (0.2, 0.5, 1.0)
_RETRYABLE_RESULTS = frozenset({"TIMEOUT", "BUSY"})
# A parameter read's results that are answers, not failures.
_PARAM_RESULTS: Mapping[str, type[Exception]] = {
    "DOES_NOT_EXIST": _MissingParam, "WRONG_TYPE": _WrongType, "TYPE_MISMATCH": _WrongType}

RetryHook = Callable[[str, int, "AutopilotError"], None]


@dataclass(frozen=True)
class Uploaded:
    """A mission the autopilot took, and how many retries it needed."""

    mission: FourItemMission
    retries: int
    current_item: int = 1  # the item made active after the upload


@dataclass(frozen=True)
class RtlAltitude:
    """The autopilot's RTL altitude parameter: what it held, what was asked, what it reads back
    (metres above home; the parameter's own unit is `metres_per_unit`)."""

    param: str
    metres_per_unit: float
    before_m: float | None  # None: -1 (ArduPilot ALT_HOLD_RTL: "the current altitude")
    asked_m: float
    read_m: float | None

    @property
    def matches(self) -> bool:
        """It reads back what was asked, to RTL_ALTITUDE_TOLERANCE_M (a float32 and the
        centimetre parameter round)."""
        return self.read_m is not None and abs(self.read_m - self.asked_m) <= \
            RTL_ALTITUDE_TOLERANCE_M


RTL_ALTITUDE_TOLERANCE_M = 0.5


class Personality(Enum):
    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    GENERIC = "generic"

    @classmethod
    def of(cls, autopilot: Autopilot) -> Personality:
        if autopilot == Autopilot.ARDUPILOT:
            return cls.ARDUPILOT
        if autopilot == Autopilot.PX4:
            return cls.PX4
        return cls.GENERIC

    @property
    def flies_item_zero(self) -> bool:
        return self is not Personality.ARDUPILOT


def rtl_altitude_params(personality: Personality) -> tuple[tuple[str, float], ...]:
    """The parameters that hold the RTL altitude (height above home), in the order tried, with
    metres per unit. ArduPlane 4.5 and later: RTL_ALTITUDE (m); before: ALT_HOLD_RTL (cm, -1 =
    return at the current altitude), gone since 4.5. PX4: RTL_RETURN_ALT (m; fixed-wing and
    multicopter). Another autopilot: none known."""
    if personality is Personality.ARDUPILOT:
        return (("RTL_ALTITUDE", 1.0), ("ALT_HOLD_RTL", 0.01))
    if personality is Personality.PX4:
        return (("RTL_RETURN_ALT", 1.0),)
    return ()


class FlightMode(Enum):
    """The modes the daemon cares about, whatever the autopilot calls them."""

    AUTO = "auto"  # ArduPilot AUTO, PX4 MISSION
    RTL = "rtl"
    LOITER = "loiter"  # ArduPilot LOITER, PX4 HOLD
    OTHER = "other"
    UNKNOWN = "unknown"


_MODE_OF = {
    MavFlightMode.MISSION: FlightMode.AUTO,
    MavFlightMode.RETURN_TO_LAUNCH: FlightMode.RTL,
    MavFlightMode.HOLD: FlightMode.LOITER,
    MavFlightMode.UNKNOWN: FlightMode.UNKNOWN,
}


@dataclass(frozen=True)
class Telemetry:
    """Latest known vehicle state (NaN where not yet received)."""

    lat: float = math.nan
    lon: float = math.nan
    alt_rel_m: float = math.nan  # above home
    alt_amsl_m: float = math.nan
    ground_speed_mps: float = math.nan
    heading_deg: float = math.nan  # compass, 0 = north
    velocity_ne_mps: tuple[float, float] = (math.nan, math.nan)
    mode: FlightMode = FlightMode.UNKNOWN
    armed: bool = False
    mission_current: int = -1
    mission_total: int = 0
    battery_percent: float = math.nan
    # Status texts from the autopilot that mention its failsafe (on or cleared), counted: on a
    # lossy link the autopilot may miss our heartbeats while we hear it fine.
    failsafe_texts: int = 0
    last_failsafe_text: str = ""

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.lat) and math.isfinite(self.lon)


@dataclass(frozen=True)
class LinkState:
    connected: bool
    personality: Personality | None = None
    system_id: int | None = None


def mission_items(mission: FourItemMission, personality: Personality) -> list[RawItem]:
    """The four MISSION_ITEM_INTs for Home, Current, Next, Home."""
    items = []
    for seq, item in enumerate(mission.items):
        items.append(_raw_item(seq, item, current=(seq == 1)))
    _ = personality  # same items for both: ArduPilot overwrites seq 0 with its own home
    return items


def _raw_item(seq: int, item: MissionItem, *, current: bool) -> RawItem:
    if item.kind is ItemKind.LOITER:
        command = MAV_CMD_NAV_LOITER_UNLIM
        params = (0.0, 0.0, float(item.acceptance_radius_m * 3.0), math.nan)
    else:
        # param2: acceptance radius; param3 0: fly through; param4 NaN: keep yaw as it is.
        command = MAV_CMD_NAV_WAYPOINT
        params = (0.0, float(item.acceptance_radius_m), 0.0, math.nan)
    return RawItem(
        seq=seq, frame=MAV_FRAME_GLOBAL_RELATIVE_ALT, command=command, current=int(current),
        autocontinue=1, param1=params[0], param2=params[1], param3=params[2], param4=params[3],
        x=round(item.lat * 1e7), y=round(item.lon * 1e7), z=float(item.alt_m),
        mission_type=MAV_MISSION_TYPE_MISSION,
    )


T = TypeVar("T")

_mavsdk_log = logging.getLogger("mavsdk")
_LEVELS = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO,
           LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}


def route_mavsdk_logs() -> None:
    """Send the C library's log lines through `logging` (one format on stdout, for journald)."""

    def handle(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        _mavsdk_log.log(_LEVELS.get(level, logging.INFO), "%s", message)
        return True  # suppress MAVSDK's own coloured stdout line

    log_subscribe(handle)


class AutopilotLink:
    """One MAVSDK instance talking to one autopilot.

    `connect()` adds the connection and waits for the autopilot; the coroutines from
    `coroutines()` (link watcher and telemetry streams) are meant for the daemon's TaskGroup.
    """

    def __init__(self, url: str, *, system_id: int, component_id: int,
                 connect_timeout_s: float = 30.0, command_timeout_s: float = 5.0,
                 upload_timeout_s: float = 10.0) -> None:
        self.url = url
        self.system_id = system_id
        self.component_id = component_id
        self.connect_timeout_s = connect_timeout_s
        self.command_timeout_s = command_timeout_s
        self.upload_timeout_s = upload_timeout_s
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self._mission: MissionRawAsync | None = None
        self._telemetry: TelemetryAsync | None = None
        self._action: ActionAsync | None = None
        self._param: ParamAsync | None = None
        self.personality: Personality | None = None
        self.telemetry = Telemetry()
        self.connected = False
        self._changed = asyncio.Event()
        self._on_link: list[Callable[[LinkState], None]] = []
        self._on_position: list[Callable[[Telemetry], None]] = []

    # --- lifecycle ---------------------------------------------------------------------------

    async def connect(self) -> LinkState:
        """Open the MAVLink connection and wait for the autopilot's heartbeat."""
        # Our own system id is the vehicle's: GCS-style failsafes that count heartbeats per
        # system id (ArduPilot FS_GCS) then see the companion as part of the vehicle's system.
        # Called again after a timeout: the connection stays open, only the wait repeats.
        if self._mavsdk is None:
            config = Configuration.create_manual(self.system_id, self.component_id, True)
            mavsdk = Mavsdk(config)
            try:
                await asyncio.wait_for(mavsdk.add_any_connection(self.url),
                                       self.command_timeout_s)
            except TimeoutError:
                mavsdk.destroy()
                raise AutopilotTimeout(f"opening {self.url} timed out") from None
            except MavsdkError as exc:
                mavsdk.destroy()
                raise AutopilotRejected(f"cannot open {self.url}: {exc}") from None
            self._mavsdk = mavsdk
        system = await self._mavsdk.first_autopilot(timeout_s=self.connect_timeout_s)
        if system is None:
            raise AutopilotTimeout(
                f"no autopilot heartbeat on {self.url} within {self.connect_timeout_s:g} s")
        self._system = system
        self._mission = MissionRawAsync(system)
        self._telemetry = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._param = ParamAsync(system)
        self.personality = Personality.of(await system.autopilot_type())
        sysid = int(await system.get_system_id())
        self.connected = True
        log.info("autopilot connected on %s: %s, system id %d", self.url,
                 self.personality.value, sysid)
        return LinkState(True, self.personality, sysid)

    def close(self) -> None:
        if self._mavsdk is not None:
            with contextlib.suppress(Exception):
                self._mavsdk.destroy()
            self._mavsdk = None

    def on_link_change(self, callback: Callable[[LinkState], None]) -> None:
        self._on_link.append(callback)

    def on_position(self, callback: Callable[[Telemetry], None]) -> None:
        """Call `callback(telemetry)` at every position report, as it arrives: what judges
        the track needs every fix, not the latest one when it next looks."""
        self._on_position.append(callback)

    def coroutines(self) -> dict[str, Coroutine[Any, Any, None]]:
        """Named coroutines to run in the daemon's TaskGroup once connected."""
        assert self._telemetry is not None and self._mission is not None
        tel = self._telemetry
        return {
            "autopilot-link": self._watch_link(),
            "telemetry-position": self._stream(tel.subscribe_position(), self._set_position),
            "telemetry-velocity": self._stream(tel.subscribe_velocity_ned(), self._set_velocity),
            "telemetry-heading": self._stream(tel.subscribe_heading(), self._set_heading),
            "telemetry-mode": self._stream(tel.subscribe_flight_mode(), self._set_mode),
            "telemetry-armed": self._stream(tel.subscribe_armed(), self._set_armed),
            "telemetry-battery": self._stream(tel.subscribe_battery(), self._set_battery),
            "telemetry-mission": self._stream(self._mission.subscribe_mission_progress(),
                                              self._set_progress),
            "telemetry-status-text": self._stream(tel.subscribe_status_text(), self._set_text),
        }

    async def changed(self) -> None:
        """Wait until telemetry or link state changes."""
        await self._changed.wait()
        self._changed.clear()

    # --- commands ----------------------------------------------------------------------------

    async def upload(self, mission: FourItemMission, *, on_retry: RetryHook | None = None,
                     refresh: Callable[[], FourItemMission] | None = None,
                     current_item: int = 1) -> Uploaded:
        """Upload Home, Current, Next, Home and make Current (seq 1) the active item.

        `current_item` 2 or 3 keeps the autopilot on Next or the final Home instead (the same
        route at another height: the separation rule's re-upload must not send it back to a
        Current it passed); a refreshed mission always starts at Current.

        A step that times out is tried again (`UPLOAD_ATTEMPTS` in all, pauses
        `UPLOAD_BACKOFF_S`); each retry is logged and reported to `on_retry(step, attempt,
        error)`. A mission upload tried again sends `refresh()` when given: on a lossy link the
        attempts can take tens of seconds, in which the aircraft flew its old mission's Next
        and turned for Home, and the first mission, sent at last, took it back to a waypoint it
        had passed long before. Returns what was sent and the retries it took; raises the last
        error when every attempt failed."""
        mission_raw = self._mission
        if mission_raw is None or not self.connected:
            raise NotConnected("autopilot link is down")
        personality = self.personality or Personality.GENERIC
        attempts = 0
        sent = mission

        def send() -> Awaitable[Any]:
            nonlocal attempts, sent
            attempts += 1
            if attempts > 1 and refresh is not None:
                sent = refresh()
            upload: Awaitable[Any] = mission_raw.upload_mission(mission_items(sent, personality))
            return upload

        retries = await self._retrying("mission upload", send, self.upload_timeout_s, on_retry)
        item = current_item if sent is mission and current_item in (1, 2, 3) else 1
        retries += await self._retrying("set current item",
                                        lambda: mission_raw.set_current_mission_item(item),
                                        self.command_timeout_s, on_retry)
        return Uploaded(sent, retries, item)

    async def _retrying(self, what: str, call: Callable[[], Awaitable[Any]], timeout_s: float,
                        on_retry: RetryHook | None) -> int:
        for attempt in range(1, UPLOAD_ATTEMPTS + 1):
            try:
                await self._call(what, call(), timeout_s)
                return attempt - 1
            except AutopilotTimeout as exc:
                if attempt == UPLOAD_ATTEMPTS or not self.connected:
                    raise
                pause = UPLOAD_BACKOFF_S[min(attempt, len(UPLOAD_BACKOFF_S)) - 1]
                log.warning("%s (attempt %d of %d); again in %.1f s", exc, attempt,
                            UPLOAD_ATTEMPTS, pause)
                if on_retry is not None:
                    on_retry(what, attempt, exc)
                await asyncio.sleep(pause)
        raise AssertionError("unreachable")  # the last attempt returned or raised

    async def set_mode(self, mode: FlightMode) -> None:
        if self._mission is None or self._action is None or not self.connected:
            raise NotConnected("autopilot link is down")
        if mode is FlightMode.AUTO:
            await self._call("start mission (AUTO)", self._mission.start_mission(),
                             self.command_timeout_s)
        elif mode is FlightMode.RTL:
            await self._call("return to launch", self._action.return_to_launch(),
                             self.command_timeout_s)
        elif mode is FlightMode.LOITER:
            await self._call("hold (LOITER)", self._action.hold(), self.command_timeout_s)
        else:
            raise ValueError(f"cannot command mode {mode.value}")

    async def set_rtl_altitude(self, alt_m: float) -> RtlAltitude:
        """Set the autopilot's RTL altitude parameter to `alt_m` above home and read it back.

        The parameter is the personality's (`rtl_altitude_params`); the first that exists is
        used, with its own type (an int parameter is set as an int in its unit). Raises
        `AutopilotRejected` when none exists or the autopilot refuses, `AutopilotTimeout`
        when it does not answer; a value that reads back otherwise is returned (`matches`
        False), not raised."""
        param = self._param
        if param is None or not self.connected:
            raise NotConnected("autopilot link is down")
        personality = self.personality or Personality.GENERIC
        candidates = rtl_altitude_params(personality)
        if not candidates:
            raise AutopilotRejected(f"no RTL altitude parameter known for {personality.value}")
        t = self.command_timeout_s
        for name, per_unit in candidates:
            try:
                raw, is_int = await self._get_param(param, name, t)
            except _MissingParam:
                continue
            before = None if raw < 0 else raw * per_unit
            units = alt_m / per_unit
            if is_int:
                await self._call(f"set {name}", param.set_param_int(name, round(units)), t)
            else:
                await self._call(f"set {name}", param.set_param_float(name, float(units)), t)
            back, _ = await self._get_param(param, name, t)
            read = None if back < 0 else back * per_unit
            return RtlAltitude(name, per_unit, before, float(alt_m), read)
        names = ", ".join(n for n, _ in candidates)
        raise AutopilotRejected(f"the autopilot has none of {names}")

    async def _get_param(self, param: ParamAsync, name: str,
                         timeout_s: float) -> tuple[float, bool]:
        """(value, is an int parameter). Float first; WRONG_TYPE: int."""
        try:
            return float(await self._call_param(f"read {name}",
                                                param.get_param_float(name), timeout_s)), False
        except _WrongType:
            pass
        return float(await self._call_param(f"read {name}", param.get_param_int(name),
                                            timeout_s)), True

    async def _call_param(self, what: str, call: Awaitable[T], timeout_s: float) -> T:
        """`_call` for a parameter read: a missing parameter and a wrong type are answers."""
        return await self._call(what, call, timeout_s, _PARAM_RESULTS)

    async def _call(self, what: str, call: Awaitable[T], timeout_s: float,
                    answers: Mapping[str, type[Exception]] | None = None) -> T:
        """`call` within `timeout_s`: a timeout or MAVSDK's retransmissions running out is
        `AutopilotTimeout`, a result in `answers` raises its exception, any other refusal
        `AutopilotRejected`."""
        try:
            return await asyncio.wait_for(call, timeout_s)
        except TimeoutError:
            raise AutopilotTimeout(f"{what}: no answer within {timeout_s:g} s") from None
        except MavsdkError as exc:
            result = getattr(getattr(exc, "result", None), "name", "")
            if answers is not None and result in answers:
                raise answers[result](what) from None
            if result in _RETRYABLE_RESULTS:  # MAVSDK's retransmissions ran out / still busy
                raise AutopilotTimeout(f"{what}: {result}") from None
            raise AutopilotRejected(f"{what}: {exc}") from None

    # --- streams -----------------------------------------------------------------------------

    async def _watch_link(self) -> None:
        assert self._system is not None
        async for connected in self._system.is_connected_state():
            if connected == self.connected:
                continue
            self.connected = bool(connected)
            log.info("autopilot link %s", "back" if connected else "lost")
            state = LinkState(self.connected, self.personality, self.system_id)
            for cb in self._on_link:
                cb(state)
            self._changed.set()

    async def _stream(self, source: AsyncIterator[Any], apply: Callable[[Any], None]) -> None:
        async for value in source:
            apply(value)
            self._changed.set()

    def _set_position(self, p: Any) -> None:
        self.telemetry = replace(self.telemetry, lat=float(p.latitude_deg),
                                 lon=float(p.longitude_deg),
                                 alt_rel_m=float(p.relative_altitude_m),
                                 alt_amsl_m=float(p.absolute_altitude_m))
        for callback in self._on_position:
            callback(self.telemetry)

    def _set_velocity(self, v: Any) -> None:
        n, e = float(v.north_m_s), float(v.east_m_s)
        self.telemetry = replace(self.telemetry, velocity_ne_mps=(n, e),
                                 ground_speed_mps=math.hypot(n, e))

    def _set_heading(self, h: Any) -> None:
        self.telemetry = replace(self.telemetry, heading_deg=float(h.heading_deg))

    def _set_mode(self, m: Any) -> None:
        self.telemetry = replace(self.telemetry, mode=_MODE_OF.get(m, FlightMode.OTHER))

    def _set_armed(self, armed: Any) -> None:
        self.telemetry = replace(self.telemetry, armed=bool(armed))

    def _set_battery(self, b: Any) -> None:
        self.telemetry = replace(self.telemetry, battery_percent=float(b.remaining_percent))

    def _set_text(self, st: Any) -> None:
        text = str(getattr(st, "text", ""))
        if "failsafe" in text.lower():
            self.telemetry = replace(self.telemetry,
                                     failsafe_texts=self.telemetry.failsafe_texts + 1,
                                     last_failsafe_text=text[:80])

    def _set_progress(self, p: Any) -> None:
        self.telemetry = replace(self.telemetry, mission_current=int(p.current),
                                 mission_total=int(p.total))
