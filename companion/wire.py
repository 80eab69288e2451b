"""The JSON payloads of the team's key space, typed and bounded (msgspec), as the market codec
does for market bytes (`ecops.market.codec`).

Everything read from the network as JSON goes through here: at the daemon the ground
station's commands and mission puts; at the ground station the vehicles' command answers,
states, plans and events. Each decoder checks the size first (a 50 MB payload is refused by
its length, never parsed), then decodes against a schema: a wrong type is refused at its field
(`current_waypoint: "x"`), and nesting deeper than Python's recursion limit is refused as
malformed (msgspec raises `RecursionError`, caught here). A decoder raises `WireError` and
nothing else; its `reason` (`oversized`, `malformed`) is what receivers count by.

Unknown keys are ignored (a newer sender may add some); known keys must have their types.
What a daemon sends is encoded here too (`encode`), so it always decodes: msgspec writes
non-finite floats as null (Python's json writes `NaN`, which is not JSON), numpy scalars as
numbers.

Pure: no I/O, no clock. The zenoh side (`companion.network`) calls these.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, TypeVar

import msgspec
import numpy as np
from msgspec import Meta

from ecops.market import auth

# Size limits, checked before a byte is parsed.
MAX_COMMAND_BYTES = auth.MAX_FRAME_BYTES  # a signed command (a mission's TOML inside) at most
MAX_READ_ONLY_BYTES = 1024  # an unsigned `status` / `ping`
MAX_ANSWER_BYTES = auth.MAX_FRAME_BYTES  # a signed answer (a status answer carries the state)
MAX_STATE_BYTES = 64 * 1024
MAX_PLAN_BYTES = 256 * 1024  # ~7 000 waypoints (the paper scenarios: ~30, 1 kB)
MAX_EVENT_BYTES = 64 * 1024
MAX_ERROR_CHARS = 2000  # an answer's `error`; the daemon cuts longer ones (`answer_bytes`)

OVERSIZED = auth.OVERSIZED
MALFORMED = auth.MALFORMED

Id = Annotated[str, Meta(min_length=1, max_length=128)]
Name = Annotated[str, Meta(max_length=256)]  # a mission's name, a mode, a link state
Ids = Annotated[tuple[Id, ...], Meta(max_length=4096)]
Count = Annotated[int, Meta(ge=0)]
Lat = Annotated[float, Meta(ge=-90.0, le=90.0)]
Lon = Annotated[float, Meta(ge=-180.0, le=180.0)]
Nonce = Annotated[str, Meta(min_length=1, max_length=64, pattern=r"\A[A-Za-z0-9_-]+\Z")]


class WireError(ValueError):
    """A payload that is not a well-formed message of its kind; `reason` says why."""

    def __init__(self, detail: str, reason: str = MALFORMED) -> None:
        super().__init__(detail)
        self.reason = reason


# --- what the vehicles publish (state, plan, events) and answer ------------------------------


class Rejected(msgspec.Struct, frozen=True):
    total: Count = 0
    by_reason: Annotated[dict[Id, Count], Meta(max_length=256)] = {}
    by_channel: Annotated[dict[Id, Count], Meta(max_length=256)] = {}


class SensorCounts(msgspec.Struct, frozen=True):
    reports: Count = 0
    rejected: Count = 0


class PlanSummary(msgspec.Struct, frozen=True):
    order: Ids = ()
    J: float | None = None
    feasible: bool = False
    committed: Ids = ()


class PlanningCounts(msgspec.Struct, frozen=True):
    ticks: Count = 0
    generations: Count = 0
    cpu_s: float = 0.0
    last_tick_ms: float = 0.0
    idle_ticks: Count = 0  # skipped: the plan had converged and nothing changed


class LoopCounts(msgspec.Struct, frozen=True):
    """How one fixed-rate timer keeps its rate (`companion.stall.LoopRate`), sim seconds."""

    ticks: Count = 0
    skipped: Count = 0  # periods a late tick ran past
    last_lag_s: float = 0.0
    worst_lag_s: float = 0.0
    overdue_s: float = 0.0  # how long ago the next tick was due (a tick still running)


class Term(msgspec.Struct, frozen=True):
    """The coordinator's term a vehicle follows, as its newest broadcast said."""

    members: Ids = ()
    listed: bool = False  # this vehicle is counted in it
    converged: bool = False  # the term's market has settled its allocation


class SepHold(msgspec.Struct, frozen=True):
    """The circle a vehicle holds on (before activation, circling home)."""

    lat: Lat
    lon: Lon
    radius_m: Annotated[float, Meta(gt=0.0, le=10_000.0)]


class SepMission(msgspec.Struct, frozen=True):
    """The 4-item mission its autopilot holds (Home, Current, Next, Home), with the active item:
    what the autopilot flies alone if the companion dies."""

    current: tuple[Lat, Lon]
    next: tuple[Lat, Lon]
    home: tuple[Lat, Lon]
    alt_m: float
    home_alt_m: float
    active_item: Annotated[int, Meta(ge=0, le=3)] = 1
    loiter_radius_m: Annotated[float, Meta(gt=0.0, le=10_000.0)] = 90.0


class RtlAltitude(msgspec.Struct, frozen=True):
    """The autopilot's RTL altitude as the daemon set it to the layer (docs/companion.md,
    "Separation", RTL altitude): asked, read back, and whether they match."""

    set: bool = False
    asked_m: float | None = None
    ok: bool | None = None
    param: Name | None = None
    read_m: float | None = None
    before_m: float | None = None
    error: Annotated[str, Meta(max_length=MAX_ERROR_CHARS)] | None = None


class Separation(msgspec.Struct, frozen=True):
    """What the peers' separation monitors read of a vehicle (docs/companion.md,
    "Separation"): its velocity, commanded height and layer, hold, last mission."""

    vel_ne_mps: tuple[float, float] = (0.0, 0.0)
    target_alt_m: float | None = None  # the height commanded now (layer + offset)
    layer_alt_m: float | None = None
    offset_m: float = 0.0
    hold: SepHold | None = None
    mission: SepMission | None = None


class State(msgspec.Struct, frozen=True):
    """A vehicle's state (docs/companion.md, "State"): the `status` answer and `state/*`."""

    vehicle: Id
    team: Name | None = None
    t: float | None = None
    clock_s: float | None = None
    mission: Name | None = None
    active: bool = False
    link: Name | None = None
    autopilot: Name | None = None
    lat: Lat | None = None
    lon: Lon | None = None
    fix_t: float | None = None  # mission time the position (lat, lon) arrived at
    alt_m: float | None = None
    ground_speed_mps: float | None = None
    heading_deg: float | None = None
    mode: Name | None = None
    armed: bool | None = None
    mission_item: int | None = None
    battery_percent: float | None = None
    tasks: Ids = ()
    visited: Ids = ()
    coordinator: Id | None = None
    is_coordinator: bool = False
    epoch: int | None = None
    term: Term | None = None
    peers: Ids = ()
    roster: Ids | None = None  # the loaded mission's vehicles (None: no mission)
    current_waypoint: Annotated[int, Meta(ge=0)] | None = None
    uploads: Count = 0
    sensor: SensorCounts | None = None
    upload_retries: Count = 0
    plan: PlanSummary | None = None
    planning: PlanningCounts | None = None
    loops: Annotated[dict[Id, LoopCounts], Meta(max_length=16)] = {}  # per timer, by name
    incarnation: int | None = None
    auth: Name | None = None
    rejected: Rejected | None = None
    # what the state directory could not be trusted with at start, one line each
    state_errors: Annotated[tuple[Annotated[str, Meta(max_length=MAX_ERROR_CHARS)], ...],
                            Meta(max_length=64)] = ()
    separation: Separation | None = None  # for the peers' in-flight separation rule
    rtl_altitude: RtlAltitude | None = None


class Answer(msgspec.Struct, frozen=True, omit_defaults=True):
    """A vehicle's answer to a command; `nonce` is the one of the request it answers."""

    vehicle: Id
    ok: bool
    cmd: Name = ""
    error: Annotated[str, Meta(max_length=MAX_ERROR_CHARS)] | None = None
    nonce: Nonce | None = None
    state: State | None = None
    mission: Name | None = None
    known: bool | None = None
    t: float | None = None


class Plan(msgspec.Struct, frozen=True):
    """`plan/<vehicle>`: the plan, for display and for the peers' planners (which keep clear
    of its committed part). Times are mission time (seconds since activation; before it, in
    the `offline` phase, since a start planned as if now)."""

    vehicle: Id
    t: float | None = None
    phase: Name = ""
    waypoints: Annotated[tuple[tuple[Lat, Lon], ...], Meta(max_length=8192)] = ()
    times_s: Annotated[tuple[float | None, ...], Meta(max_length=8192)] = ()
    current: int | None = None
    marks_s: tuple[float | None, ...] = ()
    order: Ids = ()
    J: float | None = None
    feasible: bool = False
    committed_s: float | None = None  # the committed part ends then (mission time)
    alt_m: float | None = None  # the height it is flown at (commanded, above home)


class Event(msgspec.Struct, frozen=True):
    """`events/<vehicle>`: what the ground station reads of an event (its other keys are the
    event's own and are skipped)."""

    kind: Name
    vehicle: Id
    t: float | None = None


class Visit(msgspec.Struct, frozen=True):
    """A `visited` event."""

    kind: Literal["visited"]
    vehicle: Id
    target: Id
    t: float | None = None


# --- what the ground station sends ---------------------------------------------------------


class CommandBody(msgspec.Struct, frozen=True, omit_defaults=True):
    """A command to a vehicle (docs/companion.md, "Commands"). The daemon checks each command's
    own rules (a target's range, a mission's TOML); this checks the types."""

    cmd: Name
    scenario: str | None = None  # mission_load: the TOML text (bounded by the frame's size)
    id: Id | None = None  # target_add ...
    lat: float | None = None
    lon: float | None = None
    reward: float | None = None
    window_s: tuple[float, float] | None = None
    velocity_mps: tuple[float, float] | None = None


class ReadOnlyRequest(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What an authenticated daemon takes unsigned: `status` or `ping`, nothing more."""

    cmd: Literal["status", "ping"]


class MissionPut(msgspec.Struct, frozen=True):
    """`ecops/<team>/mission`: a mission load without acknowledgement."""

    scenario: str
    sender: Name = "groundstation"


T = TypeVar("T")

_decoders: dict[type, msgspec.json.Decoder[Any]] = {
    cls: msgspec.json.Decoder(cls)
    for cls in (State, Answer, Plan, Event, Visit, CommandBody, ReadOnlyRequest, MissionPut)
}
_NAMES: dict[type, str] = {
    State: "state", Answer: "answer", Plan: "plan", Event: "event", Visit: "visit",
    CommandBody: "command", ReadOnlyRequest: "status or ping request",
    MissionPut: "mission message"}


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


_encoder = msgspec.json.Encoder(enc_hook=_enc_hook)


def encode(obj: Any) -> bytes:
    """JSON bytes any decoder here reads back: non-finite floats as null."""
    return _encoder.encode(obj)


_DECODE_ERRORS = (msgspec.DecodeError, RecursionError, ValueError, TypeError, OverflowError)


def _check_size(data: bytes, limit: int) -> None:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"payload must be bytes, not {type(data).__name__}")
    if len(data) > limit:
        raise WireError(f"{len(data)} bytes, over the {limit}-byte limit", OVERSIZED)


def _refused(cls: type, exc: BaseException) -> WireError:
    text = "nested too deep" if isinstance(exc, RecursionError) else str(exc)
    return WireError(f"not a {_NAMES[cls]}: {text[:200]}")


def decode(cls: type[T], data: bytes, limit: int) -> T:
    """`data` as a `cls`: size first, then the typed decode. Raises `WireError` only."""
    _check_size(data, limit)
    try:
        out: T = _decoders[cls].decode(data)
    except _DECODE_ERRORS as exc:
        raise _refused(cls, exc) from None
    return out


def decode_object(cls: type[Any], data: bytes, limit: int) -> dict[str, Any]:
    """`data` as the JSON object it is, with every key (also those `cls` does not list), once it
    has passed as a `cls`: size first, one parse, then the typed check of the parsed object
    (the same field rules as `decode`). Raises `WireError` only."""
    _check_size(data, limit)
    try:
        out = msgspec.json.decode(data)
        msgspec.convert(out, cls)  # a Struct converts from an object (a dict) only
    except _DECODE_ERRORS as exc:
        raise _refused(cls, exc) from None
    assert isinstance(out, dict)
    return out


def plain(obj: msgspec.Struct) -> dict[str, Any]:
    """A decoded message as the JSON object it stands for (lists, not tuples): what the tables,
    `--json` and the callers of `companion.network.ask` read."""
    out: dict[str, Any] = msgspec.json.decode(_encoder.encode(obj))
    return out


# --- the daemon's side ---------------------------------------------------------------------


def read_only_request(data: bytes) -> dict[str, Any] | None:
    """An unsigned `status`/`ping` (small, and exactly that), else None. Never raises."""
    if len(data) > MAX_READ_ONLY_BYTES:
        return None
    try:
        return {"cmd": decode(ReadOnlyRequest, data, MAX_READ_ONLY_BYTES).cmd}
    except WireError:
        return None


def command(data: bytes) -> dict[str, Any]:
    """A command body (after its signature was checked) as a dict of the fields it has."""
    return plain(decode(CommandBody, data, MAX_COMMAND_BYTES))


def mission_put(data: bytes) -> MissionPut:
    return decode(MissionPut, data, MAX_COMMAND_BYTES)


def answer_bytes(result: dict[str, Any]) -> bytes:
    """An answer as sent: the error cut to what receivers accept."""
    error = result.get("error")
    if isinstance(error, str) and len(error) > MAX_ERROR_CHARS:
        result = {**result, "error": error[: MAX_ERROR_CHARS - 3] + "..."}
    return encode(result)


# --- the ground station's side -------------------------------------------------------------


def answer(data: bytes) -> Answer:
    return decode(Answer, data, MAX_ANSWER_BYTES)


def state(data: bytes) -> State:
    return decode(State, data, MAX_STATE_BYTES)


def plan(data: bytes) -> Plan:
    return decode(Plan, data, MAX_PLAN_BYTES)


def event(data: bytes) -> Event:
    return decode(Event, data, MAX_EVENT_BYTES)


def visit(data: bytes) -> Visit:
    return decode(Visit, data, MAX_EVENT_BYTES)


def frame_unverified(data: bytes) -> tuple[str, str, bytes]:
    """(channel, sender, payload) of a signed frame, **without** checking its tag
    (`ecops.market.auth.peek`). Raises `WireError`."""
    try:
        f = auth.peek(data)
    except auth.AuthError as exc:
        raise WireError(str(exc), OVERSIZED if exc.reason == OVERSIZED else MALFORMED) from None
    return f.channel, f.sender, f.payload
