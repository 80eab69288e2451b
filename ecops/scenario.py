"""Scenario TOML (SPEC 5.2) -> validated `ecops.mission.Mission`, and back to TOML text.

`parse_scenario` takes the text (reading the file is the caller's job: `ecops` does no I/O) and
either returns a fully built, validated `Mission` or raises one `ScenarioError` naming the
source, the dotted key, the offending value and the problem, on a single line. Nothing is
half-built: the mission only exists once every check has passed.

Geometry is checked in the mission's local metric frame (origin at home), with shapely, so
areas and clearances are in metres and nothing depends on how lat/lon degrees are scaled.
`docs/scenario-format.md` documents every key.
"""

from __future__ import annotations

import difflib
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence, Set
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Final, NoReturn

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.ops import unary_union

from ecops.geo import GeoPoint, LocalFrame
from ecops.limits import (
    INT64,
    MAX_FIELD_EXTENT_M,
    MAX_HEIGHT_M,
    MAX_SCENARIO_BYTES,
    SCENARIO_RANGES,
    target_speed_problem,
)
from ecops.mission import (
    DEFAULT_MAX_HEIGHT_M,
    DEFAULT_MIN_HEIGHT_M,
    DEFAULT_NO_FLY_MARGIN_M,
    NE,
    Event,
    Mission,
    NoFlyZone,
    ObjectiveWeights,
    Target,
    Threat,
    VehicleSpec,
)
from ecops.separation.layers import LayerAssignment, LayerError, assign_layers
from ecops.separation.standard import (
    DEFAULT_HORIZONTAL_M,
    DEFAULT_VERTICAL_M,
    SeparationStandard,
    horizontal_problem,
    vertical_problem,
)
from ecops.toml_input import TomlInputError, check_document, loads

__all__ = [
    "DEFAULT_START_ALT_M",
    "EVENT_KINDS",
    "MAX_BANK_DEG",
    "MAX_FIELD_EXTENT_M",
    "MAX_VEHICLES",
    "MIN_HOLD_HEIGHT_M",
    "MISSING",
    "EventKind",
    "ScenarioError",
    "dump_scenario",
    "layer_notes",
    "mission_from_document",
    "mission_to_document",
    "parse_scenario",
    "scenario_warnings",
    "target_from_document",
]

MAX_BANK_DEG: Final = 70.0
"""A turn radius needing more bank than this at cruise speed is not flyable by a fixed-wing."""

_G_MPS2: Final = 9.80665


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


MISSING: Final = _Missing()
"""`ScenarioError.value` when the key is absent."""


class ScenarioError(ValueError):
    """A scenario that cannot be used. `str()` is one line: `source: key = value: problem`."""

    def __init__(self, source: str, key: str, value: object, problem: str) -> None:
        self.source = source
        self.key = key
        self.value = value
        self.problem = problem
        super().__init__(self._line())

    def _line(self) -> str:
        source, key, problem = (_printable(s) for s in (self.source, self.key, self.problem))
        if not key:
            return f"{source}: {problem}"
        return f"{source}: {key} = {_short_repr(self.value)}: {problem}"

    def __str__(self) -> str:
        return self._line()

    def __reduce__(self) -> tuple[type[ScenarioError], tuple[str, str, object, str]]:
        return (type(self), (self.source, self.key, self.value, self.problem))


def _printable(text: str) -> str:
    """`text` with control characters escaped, so a hostile key cannot split the error line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _short_repr(value: object, limit: int = 80) -> str:
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # an int of > 4300 digits, a too deeply nested list
        return f"<{_type_name(value)}>"
    text = " ".join(text.split())  # one line, whatever the value holds
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------------------------
# Event kinds


@dataclass(frozen=True)
class EventKind:
    """What an `[[events]]` entry of this kind needs.

    `vehicle` and `duration` are "required", "optional" or "forbidden". `params` maps each
    extra key the kind accepts to a checker `(value, key_path, reader) -> parsed value`; the
    parsed values land in `Event.params`.
    """

    description: str
    vehicle: str = "required"
    duration: str = "required"
    params: Mapping[str, Callable[[object, str, _Reader], object]] | None = None
    required_params: tuple[str, ...] = ()


def _check_groups(value: object, key: str, reader: _Reader) -> object:
    groups = reader.array(value, key, min_len=2)
    seen: dict[str, str] = {}
    out: list[tuple[str, ...]] = []
    for gi, group in enumerate(groups):
        gkey = f"{key}[{gi}]"
        members = reader.array(group, gkey, min_len=1)
        ids: list[str] = []
        for mi, member in enumerate(members):
            mkey = f"{gkey}[{mi}]"
            vid = reader.string(member, mkey)
            reader.known_vehicle(vid, mkey)
            if vid in seen:
                reader.fail(mkey, vid, f"vehicle is already in {seen[vid]}")
            seen[vid] = gkey
            ids.append(vid)
        out.append(tuple(ids))
    return tuple(out)


def _check_flag(value: object, key: str, reader: _Reader) -> bool:
    if not isinstance(value, bool):
        reader.fail(key, value, "must be true or false")
    return value


# A fault on a vehicle may wait, past `at_s`, for that vehicle's first mission upload: a fault
# meant to hit a vehicle flying for its tasks must not hit one still planning its departure
# (which a loaded machine can delay by many seconds of simulation time).
_FAULT_PARAMS: Mapping[str, Callable[[object, str, _Reader], object]] = {
    "after_first_upload": _check_flag}

EVENT_KINDS: dict[str, EventKind] = {
    "link_dropout": EventKind(
        "companion<->autopilot MAVLink link of `vehicle` down for `duration_s`",
        params=_FAULT_PARAMS,
    ),
    "kill_companion": EventKind("SIGKILL the daemon of `vehicle`", duration="forbidden",
                                params=_FAULT_PARAMS),
    "restart_companion": EventKind(
        "stop the daemon of `vehicle` cleanly and start it again after `duration_s` (default 0)",
        duration="optional", params=_FAULT_PARAMS,
    ),
    "stop_companion": EventKind(
        "SIGSTOP the daemon of `vehicle` (silent, not closed); SIGCONT after `duration_s` "
        "(absent: stopped for the rest of the run)",
        duration="optional", params=_FAULT_PARAMS,
    ),
    "partition": EventKind(
        "split the companions' network for `duration_s`: `vehicle` alone against the rest, "
        "or the explicit `groups` (list of lists of vehicle ids)",
        vehicle="optional",
        params={"groups": _check_groups},
    ),
    "target_turn": EventKind(
        "from `at_s` on, target `target` really moves with `velocity_mps` [north, east]; the "
        "team is not told (it learns it from sensor reports); the run is judged against it",
        vehicle="forbidden", duration="forbidden",
        params={"target": lambda v, k, r: r.ident(v, k),
                "velocity_mps": lambda v, k, r: r.velocity(v, k)},
        required_params=("target", "velocity_mps"),
    ),
}
"""Known `[[events]]` kinds. Parts that play new faults add entries here (or pass an extended
mapping as `parse_scenario(..., event_kinds=...)`)."""


# --------------------------------------------------------------------------------------------
# Reading helpers: every check goes through one reader so every error names source and key.


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source
        self.vehicle_ids: set[str] = set()

    def fail(self, key: str, value: object, problem: str) -> NoReturn:
        raise ScenarioError(self.source, key, value, problem)

    def table(self, value: object, key: str) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            self.fail(key, value, f"expected a table, got {_type_name(value)}")
        return value

    def keys(self, table: Mapping[str, Any], path: str, allowed: Sequence[str]) -> None:
        for k in table:
            if k not in allowed:
                close = difflib.get_close_matches(k, allowed, n=1, cutoff=0.6)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                where = f"in [{path}]" if path else "at the top level"
                self.fail(_join(path, k), table[k], f"unknown key {where}{hint}")

    def get(self, table: Mapping[str, Any], path: str, key: str) -> object:
        if key not in table:
            self.fail(_join(path, key), MISSING, "required key is missing")
        return table[key]

    def number(self, value: object, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, value, f"expected a number, got {_type_name(value)}")
        if isinstance(value, int) and not INT64[0] <= value <= INT64[1]:
            self.fail(key, value, "integer outside TOML's 64-bit range")
        x = float(value)
        if not math.isfinite(x):
            self.fail(key, value, "must be a finite number")
        return x

    def bounded(self, value: object, key: str, rule: str) -> float:
        """A number within `SCENARIO_RANGES[rule]` (docs/scenario-format.md, Bounds)."""
        x = self.number(value, key)
        problem = SCENARIO_RANGES[rule].problem(x)
        if problem:
            self.fail(key, value, problem)
        return x

    def positive(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if x <= 0.0:
            self.fail(key, value, "must be > 0")
        return x

    def nonneg(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if x < 0.0:
            self.fail(key, value, "must be >= 0")
        return x

    def string(self, value: object, key: str) -> str:
        if not isinstance(value, str):
            self.fail(key, value, f"expected a string, got {_type_name(value)}")
        return value

    def ident(self, value: object, key: str) -> str:
        # Ids end up in zenoh key expressions, systemd instance names and file names.
        s = self.string(value, key)
        if not s:
            self.fail(key, value, "must not be empty")
        if not _IDENT.fullmatch(s):
            self.fail(key, value, "ids are 1-64 letters, digits, '_', '-' or '.', "
                      "starting with a letter or digit")
        return s

    def array(self, value: object, key: str, min_len: int = 0) -> list[object]:
        if not isinstance(value, list):
            self.fail(key, value, f"expected an array, got {_type_name(value)}")
        items: list[object] = value
        if len(items) < min_len:
            noun = "entry" if min_len == 1 else "entries"
            self.fail(key, value, f"needs at least {min_len} {noun}, has {len(items)}")
        return items

    def lat(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if not -90.0 <= x <= 90.0:
            self.fail(key, value, "latitude must be within [-90, 90] degrees")
        return x

    def lon(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if not -180.0 <= x <= 180.0:
            self.fail(key, value, "longitude must be within [-180, 180] degrees")
        return x

    def vec2(self, value: object, key: str) -> tuple[float, float]:
        items = self.array(value, key)
        if len(items) != 2:
            self.fail(key, value, f"expected 2 numbers, got {len(items)} entries")
        return (self.number(items[0], f"{key}[0]"), self.number(items[1], f"{key}[1]"))

    def velocity(self, value: object, key: str) -> tuple[float, float]:
        """A target velocity [north, east], m/s, no faster than the market takes."""
        v = self.vec2(value, key)
        problem = target_speed_problem(v)
        if problem:
            self.fail(key, value, problem)
        return v

    def known_vehicle(self, vid: str, key: str) -> None:
        if vid not in self.vehicle_ids:
            close = difflib.get_close_matches(vid, sorted(self.vehicle_ids), n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            self.fail(key, vid, f"no vehicle has this id{hint}")


def _type_name(value: object) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, Mapping):
        return "a table"
    return type(value).__name__


# --------------------------------------------------------------------------------------------
# Parsing

_IDENT: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
MAX_VEHICLES: Final = 250
"""MAVLink system ids 1-250 (251-255 are conventionally ground stations and tools)."""

_TOP_KEYS: Final = (
    "name", "description", "time_limit_s", "visit_radius_m", "no_fly_margin_m", "home", "field",
    "objective", "vehicles", "targets", "obstacles", "events", "safety",
)
_HOME_KEYS: Final = ("lat", "lon", "alt_m")
_FIELD_KEYS: Final = ("polygon",)
_OBJECTIVE_KEYS: Final = ("vehicle_value", "fuel_value", "loss_scale", "out_of_window_fraction")
_VEHICLE_KEYS: Final = ("id", "start", "cruise_speed_mps", "min_turn_radius_m", "endurance_s")
_START_KEYS: Final = ("lat", "lon", "alt_m")
_SAFETY_KEYS: Final = ("min_horizontal_separation_m", "min_vertical_separation_m",
                       "min_height_m", "max_height_m")
MAX_HEIGHT_LIMIT_M: Final = 10_000.0
"""`[safety] max_height_m` above this is a unit mistake (feet, or an AMSL altitude)."""
_TARGET_KEYS: Final = (
    "id", "lat", "lon", "reward", "window_s", "velocity_mps", "appears_at_s",
)
_POLYGON_OBSTACLE_KEYS: Final = ("id", "polygon")
_THREAT_KEYS: Final = ("id", "center", "radius_m", "sigma_m", "lethality")
_CENTER_KEYS: Final = ("lat", "lon")
_EVENT_BASE_KEYS: Final = ("at_s", "kind", "vehicle", "duration_s")

DEFAULT_START_ALT_M: Final = 100.0
"""Holding height above home when a vehicle's `start.alt_m` is left out."""
MIN_HOLD_HEIGHT_M: Final = 30.0
"""A start lower than this above home is warned about (`scenario_warnings`)."""


@dataclass
class _Poly:
    geo: tuple[GeoPoint, ...]
    ne: tuple[NE, ...]
    shape: Polygon


def parse_scenario(
    text: str | bytes,
    source: str = "<string>",
    *,
    event_kinds: Mapping[str, EventKind] | None = None,
) -> Mission:
    """Parse and validate scenario TOML text; `source` names it in error messages.

    `text` may also be the file's raw bytes (UTF-8, a leading BOM is tolerated); either is at
    most `MAX_SCENARIO_BYTES` (a mission put over zenoh is bounded like a file). Raises
    `ScenarioError` (a `ValueError`) on the first problem found.
    """
    if isinstance(text, bytes):
        if len(text) > MAX_SCENARIO_BYTES:
            raise ScenarioError(source, "", MISSING, f"{len(text)} bytes: a scenario is at "
                                f"most {MAX_SCENARIO_BYTES} bytes (1 MiB)")
        try:
            text = text.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise ScenarioError(source, "", MISSING,
                                f"not UTF-8 text (byte {exc.start}): a TOML file must be UTF-8"
                                ) from None
    text = text.removeprefix("\ufeff")
    try:
        doc = loads(text, max_chars=MAX_SCENARIO_BYTES)
    except TomlInputError as exc:
        raise _scenario_error(source, exc) from None
    return mission_from_document(doc, source, event_kinds=event_kinds)


def _scenario_error(source: str, exc: TomlInputError) -> ScenarioError:
    if exc.value is None:  # the text as a whole, or nesting too deep to show as a value
        return ScenarioError(source, "", MISSING, str(exc))
    return ScenarioError(source, exc.key, exc.value, exc.problem)


def mission_from_document(
    doc: Mapping[str, Any],
    source: str = "<document>",
    *,
    event_kinds: Mapping[str, EventKind] | None = None,
) -> Mission:
    """Validate an already-decoded scenario document (what `tomllib.loads` returns)."""
    kinds = EVENT_KINDS if event_kinds is None else event_kinds
    r = _Reader(source)
    r.table(doc, "")
    try:
        check_document(doc)  # a decoded dict from elsewhere gets the file's bounds too
    except TomlInputError as exc:
        raise _scenario_error(source, exc) from None
    r.keys(doc, "", _TOP_KEYS)

    name = r.ident(r.get(doc, "", "name"), "name")
    description = ""
    if "description" in doc:
        description = r.string(doc["description"], "description")
    time_limit_s = r.bounded(r.get(doc, "", "time_limit_s"), "time_limit_s", "time_limit_s")
    visit_radius_m = r.bounded(r.get(doc, "", "visit_radius_m"), "visit_radius_m",
                               "visit_radius_m")
    no_fly_margin_m = DEFAULT_NO_FLY_MARGIN_M
    if "no_fly_margin_m" in doc:
        no_fly_margin_m = r.bounded(doc["no_fly_margin_m"], "no_fly_margin_m", "no_fly_margin_m")

    # Home first: it is the origin of the frame every other check runs in.
    home_t = r.table(r.get(doc, "", "home"), "home")
    r.keys(home_t, "home", _HOME_KEYS)
    home = GeoPoint(
        r.lat(r.get(home_t, "home", "lat"), "home.lat"),
        r.lon(r.get(home_t, "home", "lon"), "home.lon"),
        r.bounded(home_t["alt_m"], "home.alt_m", "home.alt_m") if "alt_m" in home_t else 0.0,
    )
    if abs(home.lat) > 85.0:
        r.fail("home.lat", home.lat, "polar fields (|lat| > 85) are not supported")
    frame = LocalFrame(home)

    field_t = r.table(r.get(doc, "", "field"), "field")
    r.keys(field_t, "field", _FIELD_KEYS)
    field_poly = _polygon(r, frame, r.get(field_t, "field", "polygon"), "field.polygon")
    for i, ne in enumerate(field_poly.ne):
        if math.hypot(*ne) > MAX_FIELD_EXTENT_M:
            r.fail(
                f"field.polygon[{i}]", [field_poly.geo[i].lat, field_poly.geo[i].lon],
                f"vertex is {math.hypot(*ne) / 1000:.0f} km from home; the field must lie "
                f"within {MAX_FIELD_EXTENT_M / 1000:.0f} km",
            )
    field_shape = field_poly.shape
    if not field_shape.covers(Point(0.0, 0.0)):
        r.fail("home", dict(home_t), "home is outside the field")

    objective = _objective(r, doc)

    # Vehicles
    vehicles_raw = r.array(r.get(doc, "", "vehicles"), "vehicles", min_len=1)
    if len(vehicles_raw) > MAX_VEHICLES:
        r.fail("vehicles", f"<{len(vehicles_raw)} vehicles>",
               f"at most {MAX_VEHICLES} vehicles (MAVLink system id = index + 1)")
    vehicles: list[VehicleSpec] = []
    vehicle_keys: list[str] = []
    for i, raw in enumerate(vehicles_raw):
        path = f"vehicles[{i}]"
        vt = r.table(raw, path)
        r.keys(vt, path, _VEHICLE_KEYS)
        vid = r.ident(r.get(vt, path, "id"), f"{path}.id")
        if vid in r.vehicle_ids:
            r.fail(f"{path}.id", vid, "duplicate vehicle id")
        r.vehicle_ids.add(vid)
        st = r.table(r.get(vt, path, "start"), f"{path}.start")
        r.keys(st, f"{path}.start", _START_KEYS)
        # alt_m is AMSL like every GeoPoint altitude (home.alt_m is the ground elevation).
        alt = home.alt_m + DEFAULT_START_ALT_M
        if "alt_m" in st:
            alt = r.number(st["alt_m"], f"{path}.start.alt_m")
            if alt <= home.alt_m:
                r.fail(f"{path}.start.alt_m", st["alt_m"],
                       f"start is not above home's ground (home.alt_m = {home.alt_m:g}); "
                       "alt_m is metres AMSL")
            if alt - home.alt_m > MAX_HEIGHT_M:
                r.fail(f"{path}.start.alt_m", st["alt_m"],
                       f"start is more than {MAX_HEIGHT_M:g} m above home (home.alt_m = "
                       f"{home.alt_m:g}); alt_m is metres AMSL")
        start = GeoPoint(
            r.lat(r.get(st, f"{path}.start", "lat"), f"{path}.start.lat"),
            r.lon(r.get(st, f"{path}.start", "lon"), f"{path}.start.lon"),
            alt,
        )
        speed = r.bounded(r.get(vt, path, "cruise_speed_mps"), f"{path}.cruise_speed_mps",
                          "vehicles.cruise_speed_mps")
        radius = r.bounded(r.get(vt, path, "min_turn_radius_m"), f"{path}.min_turn_radius_m",
                           "vehicles.min_turn_radius_m")
        endurance = r.bounded(r.get(vt, path, "endurance_s"), f"{path}.endurance_s",
                              "vehicles.endurance_s")
        bank_deg = math.degrees(math.atan(speed * speed / (_G_MPS2 * radius)))
        if bank_deg > MAX_BANK_DEG:
            r.fail(
                f"{path}.min_turn_radius_m", vt["min_turn_radius_m"],
                f"turning this tight at {speed:g} m/s needs {bank_deg:.0f} deg of bank "
                f"(limit {MAX_BANK_DEG:.0f})",
            )
        start_ne = _ne(frame, start)
        vehicles.append(VehicleSpec(vid, i, start, start_ne, speed, radius, endurance))
        vehicle_keys.append(path)

    # Obstacles before targets, so targets can be checked against them.
    no_fly: list[NoFlyZone] = []
    no_fly_keys: list[str] = []
    no_fly_shapes: list[Polygon] = []
    threats: list[Threat] = []
    obstacle_ids: set[str] = set()
    for i, raw in enumerate(r.array(doc.get("obstacles", []), "obstacles")):
        path = f"obstacles[{i}]"
        ot = r.table(raw, path)
        has_poly, has_center = "polygon" in ot, "center" in ot
        if has_poly and has_center:
            r.fail(path, dict(ot), "an obstacle has either `polygon` (no-fly "
                   "area) or `center` + `radius_m` (uncertain threat), not both")
        if not has_poly and not has_center:
            r.fail(f"{path}.polygon", MISSING, "an obstacle needs `polygon` (no-fly area) "
                   "or `center` + `radius_m` (uncertain threat)")
        r.keys(ot, path, _POLYGON_OBSTACLE_KEYS if has_poly else _THREAT_KEYS)
        oid = r.ident(r.get(ot, path, "id"), f"{path}.id")
        if oid in obstacle_ids:
            r.fail(f"{path}.id", oid, "duplicate obstacle id")
        obstacle_ids.add(oid)
        if has_poly:
            poly = _polygon(r, frame, ot["polygon"], f"{path}.polygon")
            no_fly.append(NoFlyZone(oid, poly.geo, poly.ne))
            no_fly_keys.append(path)
            no_fly_shapes.append(poly.shape)
        else:
            ct = r.table(ot["center"], f"{path}.center")
            r.keys(ct, f"{path}.center", _CENTER_KEYS)
            center = GeoPoint(
                r.lat(r.get(ct, f"{path}.center", "lat"), f"{path}.center.lat"),
                r.lon(r.get(ct, f"{path}.center", "lon"), f"{path}.center.lon"),
            )
            center_ne = _ne(frame, center)
            if math.hypot(*center_ne) > MAX_FIELD_EXTENT_M:
                r.fail(f"{path}.center", dict(ct), "threat is too far from home")
            radius_m = r.bounded(r.get(ot, path, "radius_m"), f"{path}.radius_m",
                                 "obstacles.radius_m")
            sigma_m = 0.0
            if "sigma_m" in ot:
                sigma_m = r.bounded(ot["sigma_m"], f"{path}.sigma_m", "obstacles.sigma_m")
            leth = r.bounded(r.get(ot, path, "lethality"), f"{path}.lethality",
                             "obstacles.lethality")
            threats.append(Threat(oid, center, center_ne, radius_m, sigma_m, leth))

    # Home and starts: inside the field, outside no-fly areas, room to circle there.
    for zone, shape, zkey in zip(no_fly, no_fly_shapes, no_fly_keys, strict=True):
        if shape.covers(Point(0.0, 0.0)):
            r.fail("home", dict(home_t), f"home is inside no-fly area {zone.id!r} ({zkey})")
    for v, vkey in zip(vehicles, vehicle_keys, strict=True):
        p = Point(*v.start_ne)
        start_val = {"lat": v.start.lat, "lon": v.start.lon}
        if not field_shape.covers(p):
            r.fail(f"{vkey}.start", start_val, f"start of {v.id!r} is outside the field")
        for zone, shape, zkey in zip(no_fly, no_fly_shapes, no_fly_keys, strict=True):
            if shape.covers(p):
                r.fail(f"{vkey}.start", start_val,
                       f"start of {v.id!r} is inside no-fly area {zone.id!r} ({zkey})")
        room = v.min_turn_radius_m
        edge = field_shape.exterior.distance(p)
        if edge < room:
            r.fail(f"{vkey}.start", start_val,
                   f"start of {v.id!r} is {edge:.0f} m from the field edge; it needs "
                   f"min_turn_radius_m = {room:g} m to hold there")
        for zone, shape, zkey in zip(no_fly, no_fly_shapes, no_fly_keys, strict=True):
            gap = shape.distance(p)
            if gap < room:
                r.fail(f"{vkey}.start", start_val,
                       f"start of {v.id!r} is {gap:.0f} m from no-fly area {zone.id!r} "
                       f"({zkey}); it needs min_turn_radius_m = {room:g} m to hold there")

    world = _World(frame, field_shape, tuple(no_fly), tuple(no_fly_shapes),
                   tuple(f"{z.id!r} ({k})" for z, k in zip(no_fly, no_fly_keys, strict=True)),
                   time_limit_s, no_fly_margin_m, visit_radius_m)
    for v, vkey in zip(vehicles, vehicle_keys, strict=True):
        if not world.reachable.covers(Point(*v.start_ne)):
            r.fail(f"{vkey}.start", {"lat": v.start.lat, "lon": v.start.lon},
                   f"start of {v.id!r} is walled off from home by no-fly areas")

    targets: list[Target] = []
    target_ids: set[str] = set()
    for i, raw in enumerate(r.array(r.get(doc, "", "targets"), "targets", min_len=1)):
        targets.append(_target(r, world, raw, f"targets[{i}]", target_ids))
        target_ids.add(targets[-1].id)

    events = _events(r, doc, kinds, time_limit_s)
    for i, e in enumerate(events):
        if e.kind == "target_turn" and e.params.get("target") not in target_ids:
            r.fail(f"events[{i}].target", e.params.get("target"), "no target has this id")

    safety, min_h, max_h, layers = _safety(r, doc, home, vehicles)

    return Mission(
        name=name,
        time_limit_s=time_limit_s,
        visit_radius_m=visit_radius_m,
        home=home,
        frame=frame,
        field_polygon=field_poly.geo,
        field_ne=field_poly.ne,
        objective=objective,
        vehicles=tuple(vehicles),
        targets=tuple(targets),
        no_fly=tuple(no_fly),
        threats=tuple(threats),
        events=events,
        source=source,
        description=description,
        no_fly_margin_m=no_fly_margin_m,
        min_horizontal_separation_m=safety.min_horizontal_m,
        min_vertical_separation_m=safety.min_vertical_m,
        min_height_m=min_h,
        max_height_m=max_h,
        layers_m=layers.heights_m,
    )


def _ne(frame: LocalFrame, p: GeoPoint) -> NE:
    arr = frame.point(p)
    return (float(arr[0]), float(arr[1]))


def _polygon(r: _Reader, frame: LocalFrame, value: object, key: str) -> _Poly:
    items = r.array(value, key)
    pts: list[GeoPoint] = []
    for j, item in enumerate(items):
        lat, lon = r.vec2(item, f"{key}[{j}]")
        pts.append(GeoPoint(r.lat(lat, f"{key}[{j}][0]"), r.lon(lon, f"{key}[{j}][1]")))
    if len(pts) >= 2 and pts[0] == pts[-1]:
        pts.pop()  # an explicitly closed ring is fine
    if len(pts) < 3:
        r.fail(key, value, f"a polygon needs at least 3 distinct vertices, has {len(pts)}")
    for j in range(len(pts)):
        if pts[j] == pts[(j + 1) % len(pts)]:
            r.fail(f"{key}[{j}]", value[j], "repeats the next vertex")  # type: ignore[index]
    ne_arr = frame.to_local([p.lat for p in pts], [p.lon for p in pts])
    ne = tuple((float(n), float(e)) for n, e in ne_arr)
    # shapely x/y = north/east: handedness does not matter for these checks.
    shape = Polygon(ne)
    if not shape.exterior.is_simple:
        r.fail(key, value, "polygon edges cross each other (not a simple polygon)")
    if shape.area < 1.0:
        r.fail(key, value, f"polygon has zero area ({shape.area:.2g} m^2)")
    if not shape.is_valid:
        r.fail(key, value, f"invalid polygon: {shapely.is_valid_reason(shape)}")
    return _Poly(tuple(pts), ne, shape)


def _safety(r: _Reader, doc: Mapping[str, Any], home: GeoPoint,
            vehicles: Sequence[VehicleSpec]
            ) -> tuple[SeparationStandard, float, float, LayerAssignment]:
    """`[safety]`: the separation standard, the layers' altitude limits (heights above home)
    and the layers themselves, one per vehicle (scenario order = index breaks ties), so every
    consumer of the scenario (each daemon, fly, plan) computes the same ones."""
    st: Mapping[str, Any] = {}
    if "safety" in doc:
        st = r.table(doc["safety"], "safety")
        r.keys(st, "safety", _SAFETY_KEYS)

    def metres(key: str, default: float, check: Callable[[float], str | None]) -> float:
        if key not in st:
            return default
        value = st[key]
        problem = check(value)
        if problem is not None:
            r.fail(f"safety.{key}", value, problem)
        return float(value)

    def height(value: float) -> str | None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"expected a number of metres above home, got {_type_name(value)}"
        if not math.isfinite(value):
            return "must be a finite number of metres above home"
        if value <= 0.0:
            return "must be > 0 m above home"
        if value > MAX_HEIGHT_LIMIT_M:
            return f"must be at most {MAX_HEIGHT_LIMIT_M:g} m above home (not AMSL, not feet)"
        return None

    standard = SeparationStandard(
        metres("min_horizontal_separation_m", DEFAULT_HORIZONTAL_M, horizontal_problem),
        metres("min_vertical_separation_m", DEFAULT_VERTICAL_M, vertical_problem))
    requested = {v.id: v.start.alt_m - home.alt_m for v in vehicles}
    floor_m = metres("min_height_m", DEFAULT_MIN_HEIGHT_M, height)
    # Left out, the ceiling is no tighter than the highest start the author asked for.
    ceiling_m = metres("max_height_m",
                       max([DEFAULT_MAX_HEIGHT_M, floor_m, *requested.values()]), height)
    if ceiling_m < floor_m:
        r.fail("safety.max_height_m", st["max_height_m"],
               f"is below safety.min_height_m = {floor_m:g} m")
    layers = assign_layers(requested, standard, floor_m, ceiling_m)
    if isinstance(layers, LayerError):
        key = "safety.max_height_m" if "max_height_m" in st else "vehicles"
        value = st.get("max_height_m", f"<{len(vehicles)} vehicles>")
        r.fail(key, value, layers.message)
    return standard, floor_m, ceiling_m, layers


def layer_notes(mission: Mission) -> tuple[str, ...]:
    """One line per vehicle whose altitude layer is not its requested start height, for the
    operator at mission load (`groundstation plan`, `mission load`, `ecops-sitl fly`)."""
    if len(mission.layers_m) != len(mission.vehicles):
        return ()
    requested = tuple(v.start.alt_m - mission.home.alt_m for v in mission.vehicles)
    la = LayerAssignment(tuple(v.id for v in mission.vehicles), requested, mission.layers_m,
                         mission.safety.min_vertical_m)
    return tuple(f"{mission.source}: {n}" for n in la.notes())


def _objective(r: _Reader, doc: Mapping[str, Any]) -> ObjectiveWeights:
    if "objective" not in doc:
        return ObjectiveWeights()
    ot = r.table(doc["objective"], "objective")
    r.keys(ot, "objective", _OBJECTIVE_KEYS)
    values: dict[str, float] = {}
    for k in _OBJECTIVE_KEYS:
        if k in ot:
            values[k] = r.bounded(ot[k], f"objective.{k}", f"objective.{k}")
    return ObjectiveWeights(**values)


@dataclass(frozen=True)
class _World:
    """What a target is checked against: the field, the no-fly areas, the time limit."""

    frame: LocalFrame
    field_shape: Polygon
    no_fly: tuple[NoFlyZone, ...]
    no_fly_shapes: tuple[Polygon, ...]
    no_fly_labels: tuple[str, ...]
    time_limit_s: float
    no_fly_margin_m: float = 0.0
    visit_radius_m: float = 0.0

    @cached_property
    def reachable(self) -> BaseGeometry:
        """The part of the field a vehicle can reach from home without entering a no-fly area."""
        free = self.field_shape
        if self.no_fly_shapes:
            free = self.field_shape.difference(unary_union(self.no_fly_shapes))
        home = Point(0.0, 0.0)
        parts = getattr(free, "geoms", [free])
        return next((g for g in parts if g.covers(home)), free)

    @classmethod
    def of(cls, mission: Mission) -> _World:
        shapes = tuple(Polygon(z.polygon_ne) for z in mission.no_fly)
        return cls(mission.frame, Polygon(mission.field_ne), mission.no_fly, shapes,
                   tuple(repr(z.id) for z in mission.no_fly), mission.time_limit_s,
                   mission.no_fly_margin_m, mission.visit_radius_m)


def _target(
    r: _Reader, world: _World, raw: object, path: str, taken_ids: Set[str]
) -> Target:
    tt = r.table(raw, path)
    r.keys(tt, path, _TARGET_KEYS)
    tid = r.ident(r.get(tt, path, "id"), f"{path}.id")
    if tid in taken_ids:
        r.fail(f"{path}.id", tid, "duplicate target id")
    pos = GeoPoint(
        r.lat(r.get(tt, path, "lat"), f"{path}.lat"),
        r.lon(r.get(tt, path, "lon"), f"{path}.lon"),
    )
    reward = r.bounded(r.get(tt, path, "reward"), f"{path}.reward", "targets.reward")
    window: tuple[float, float] | None = None
    if "window_s" in tt:
        w0, w1 = r.vec2(tt["window_s"], f"{path}.window_s")
        if w0 < 0.0:
            r.fail(f"{path}.window_s", tt["window_s"], "window cannot open before t = 0")
        if w0 > w1:
            r.fail(f"{path}.window_s", tt["window_s"], "window opens after it closes")
        for j, w in enumerate((w0, w1)):
            r.bounded(w, f"{path}.window_s[{j}]", "targets.window_s[]")
        window = (w0, w1)
    velocity = (0.0, 0.0)
    if "velocity_mps" in tt:
        velocity = r.velocity(tt["velocity_mps"], f"{path}.velocity_mps")
    appears = 0.0
    if "appears_at_s" in tt:
        appears = r.bounded(tt["appears_at_s"], f"{path}.appears_at_s", "targets.appears_at_s")
        if appears > world.time_limit_s:
            r.fail(f"{path}.appears_at_s", tt["appears_at_s"],
                   f"pop-up after the time limit ({world.time_limit_s:g} s)")
    t = Target(tid, pos, _ne(world.frame, pos), reward, window, velocity, appears)

    val = {"lat": t.position.lat, "lon": t.position.lon}
    kind = "pop-up target" if t.is_popup else "target"
    p = Point(*t.position_ne)
    if not world.field_shape.covers(p):
        r.fail(path, val, f"{kind} {t.id!r} is outside the field")
    for shape, label in zip(world.no_fly_shapes, world.no_fly_labels, strict=True):
        if shape.covers(p):
            r.fail(path, val, f"{kind} {t.id!r} is inside no-fly area {label}")
    if not world.reachable.covers(p):
        r.fail(path, val, f"{kind} {t.id!r} is walled off from home by no-fly areas")
    # The planner keeps no_fly_margin_m clear and visits from visit_radius_m away: a target
    # nearer an edge than that can never be visited by a plan it accepts.
    room = world.no_fly_margin_m - world.visit_radius_m
    edges = [(world.field_shape.exterior.distance(p), "the field edge")]
    edges += [(shape.distance(p), f"no-fly area {label}")
              for shape, label in zip(world.no_fly_shapes, world.no_fly_labels, strict=True)]
    for gap, what in edges:
        if gap < room:
            r.fail(path, val, f"{kind} {t.id!r} is {gap:.0f} m from {what}; with "
                   f"no_fly_margin_m = {world.no_fly_margin_m:g} and visit_radius_m = "
                   f"{world.visit_radius_m:g} no plan can reach it")
    if t.velocity_mps != (0.0, 0.0):
        # A moving target must stay in the field while it can still be visited.
        horizon = world.time_limit_s
        if t.window_s is not None:
            horizon = min(t.window_s[1], horizon)
        end = Point(*t.position_at(horizon))
        track = LineString([p, end]) if not end.equals(p) else p
        if not world.field_shape.covers(track):
            r.fail(f"{path}.velocity_mps", tt["velocity_mps"],
                   f"{kind} {t.id!r} leaves the field before t = {horizon:g} s")
    return t


def target_from_document(
    mission: Mission,
    table: Mapping[str, Any],
    source: str = "<command line>",
    key: str = "target",
) -> Target:
    """Validate one new target (a `[[targets]]` table) against `mission`'s world.

    For pop-up targets added while the mission runs (`groundstation target add`): the same
    checks as in a scenario file, and its id must not be taken. Raises `ScenarioError`.
    """
    world = _World.of(mission)
    if isinstance(table, Mapping):
        try:
            check_document(table)
        except TomlInputError as exc:
            raise _scenario_error(source, exc) from None
    return _target(_Reader(source), world, table, key, {t.id for t in mission.targets})


def _events(
    r: _Reader, doc: Mapping[str, Any], kinds: Mapping[str, EventKind], time_limit_s: float
) -> tuple[Event, ...]:
    out: list[Event] = []
    for i, raw in enumerate(r.array(doc.get("events", []), "events")):
        path = f"events[{i}]"
        et = r.table(raw, path)
        kind = r.string(r.get(et, path, "kind"), f"{path}.kind")
        if kind not in kinds:
            known = sorted(kinds)
            close = difflib.get_close_matches(kind, known, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}?" if close else "known: " + ", ".join(known)
            r.fail(f"{path}.kind", kind, f"unknown event kind; {hint}")
        spec = kinds[kind]
        params_spec = dict(spec.params or {})
        allowed = list(_EVENT_BASE_KEYS) + list(params_spec)
        if spec.vehicle == "forbidden":
            allowed.remove("vehicle")
        if spec.duration == "forbidden":
            allowed.remove("duration_s")
        r.keys(et, path, allowed)
        # events.at_s's range is [0, time_limit_s], inside SCENARIO_RANGES["events.at_s"].
        at_s = r.number(r.get(et, path, "at_s"), f"{path}.at_s")
        if not 0.0 <= at_s <= time_limit_s:
            r.fail(f"{path}.at_s", et["at_s"],
                   f"must be within [0, time_limit_s = {time_limit_s:g}]")
        vehicle: str | None = None
        if "vehicle" in et:
            vehicle = r.string(et["vehicle"], f"{path}.vehicle")
            r.known_vehicle(vehicle, f"{path}.vehicle")
        elif spec.vehicle == "required":
            r.fail(f"{path}.vehicle", MISSING, f"a {kind!r} event needs a vehicle")
        duration: float | None = None
        if "duration_s" in et:
            duration = r.bounded(et["duration_s"], f"{path}.duration_s", "events.duration_s")
        elif spec.duration == "required":
            r.fail(f"{path}.duration_s", MISSING, f"a {kind!r} event needs a duration")
        params: dict[str, object] = {}
        for pk in spec.required_params:
            if pk not in et:
                r.fail(f"{path}.{pk}", MISSING, f"a {kind!r} event needs `{pk}`")
        for pk, check in params_spec.items():
            if pk in et:
                params[pk] = check(et[pk], f"{path}.{pk}", r)
        if kind == "partition" and vehicle is None and "groups" not in params:
            r.fail(f"{path}.vehicle", MISSING,
                   "a 'partition' event needs `vehicle` (isolated from the rest) or `groups`")
        if kind == "partition" and vehicle is not None and "groups" in params:
            r.fail(f"{path}.groups", et["groups"], "give `vehicle` or `groups`, not both")
        out.append(Event(at_s, kind, vehicle, duration, params))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Warnings: valid, but probably not what the author meant


def scenario_warnings(mission: Mission) -> tuple[str, ...]:
    """Soft problems of a valid mission, one line each, for the operator to read at load time.

    Nothing here stops a mission: a tight corridor or a short time limit may be deliberate.
    """
    out: list[str] = []
    src = mission.source
    nofly = [(z, Polygon(z.polygon_ne)) for z in mission.no_fly]
    tightest = max(v.min_turn_radius_m for v in mission.vehicles)
    fastest = max(v.cruise_speed_mps for v in mission.vehicles)
    for v in mission.vehicles:
        height = v.start.alt_m - mission.home.alt_m
        if height < MIN_HOLD_HEIGHT_M:
            out.append(f"{src}: vehicle {v.id!r} holds only {height:g} m above home")
        if v.endurance_s < mission.time_limit_s:
            out.append(f"{src}: vehicle {v.id!r}: endurance_s = {v.endurance_s:g} is shorter "
                       f"than time_limit_s = {mission.time_limit_s:g}")
    for i, a in enumerate(mission.vehicles):
        for b in mission.vehicles[i + 1 :]:
            gap = math.dist(a.start_ne, b.start_ne)
            room = a.min_turn_radius_m + b.min_turn_radius_m
            v_m = mission.safety.min_vertical_m
            if gap < room and abs(a.start.alt_m - b.start.alt_m) < v_m:
                out.append(f"{src}: vehicles {a.id!r} and {b.id!r} hold {gap:.0f} m apart "
                           f"within {v_m:g} m of height: their holding circles overlap "
                           f"(they hold at {mission.layer_height_m(a.id):g} m and "
                           f"{mission.layer_height_m(b.id):g} m above home instead)")
    for t in mission.targets:
        p = Point(*t.position_ne)
        for z, shape in nofly:
            gap = shape.distance(p)
            if gap < 2.0 * tightest:
                out.append(f"{src}: target {t.id!r} is {gap:.0f} m from no-fly area {z.id!r}: "
                           f"tight for a {tightest:g} m turn radius")
        for h in mission.threats:
            if math.dist(h.center_ne, t.position_ne) < h.radius_m:
                out.append(f"{src}: target {t.id!r} lies inside threat {h.id!r} "
                           f"(lethality {h.lethality:g})")
        if t.window_s is not None:
            # A pop-up may find a vehicle next to it; a known target is reached from a start.
            reach_s = t.appears_at_s if t.is_popup else min(
                math.dist(v.start_ne, t.position_ne) / v.cruise_speed_mps
                for v in mission.vehicles
            )
            if reach_s > t.window_s[1]:
                out.append(f"{src}: target {t.id!r}: its window closes at {t.window_s[1]:g} s "
                           f"but no vehicle can be there before {reach_s:.0f} s")
    tour_m = 0.0
    here: NE = (0.0, 0.0)
    left = [t.position_ne for t in mission.targets]
    while left:
        nxt = min(left, key=lambda q: math.dist(here, q))
        tour_m += math.dist(here, nxt)
        left.remove(nxt)
        here = nxt
    tour_m += math.dist(here, (0.0, 0.0))
    need_s = tour_m / len(mission.vehicles) / fastest
    if need_s > mission.time_limit_s:
        out.append(f"{src}: time_limit_s = {mission.time_limit_s:g} is probably too short: "
                   f"visiting every target takes about {need_s:.0f} s even shared out")
    for i, e in enumerate(mission.events):
        if e.duration_s is not None and e.at_s + e.duration_s > mission.time_limit_s:
            out.append(f"{src}: events[{i}] ({e.kind}) lasts past time_limit_s")
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Writing


def mission_to_document(mission: Mission) -> dict[str, Any]:
    """The scenario document that `mission_from_document` turns back into `mission`."""
    doc: dict[str, Any] = {"name": mission.name}
    if mission.description:
        doc["description"] = mission.description
    w = mission.objective
    doc |= {
        "time_limit_s": mission.time_limit_s,
        "visit_radius_m": mission.visit_radius_m,
        "no_fly_margin_m": mission.no_fly_margin_m,
        "home": {"lat": mission.home.lat, "lon": mission.home.lon, "alt_m": mission.home.alt_m},
        "field": {"polygon": [[p.lat, p.lon] for p in mission.field_polygon]},
        "objective": {
            "vehicle_value": w.vehicle_value,
            "fuel_value": w.fuel_value,
            "loss_scale": w.loss_scale,
            "out_of_window_fraction": w.out_of_window_fraction,
        },
        "vehicles": [
            {
                "id": v.id,
                "start": {"lat": v.start.lat, "lon": v.start.lon, "alt_m": v.start.alt_m},
                "cruise_speed_mps": v.cruise_speed_mps,
                "min_turn_radius_m": v.min_turn_radius_m,
                "endurance_s": v.endurance_s,
            }
            for v in mission.vehicles
        ],
        "targets": [],
        "obstacles": [],
        "safety": {
            "min_horizontal_separation_m": mission.safety.min_horizontal_m,
            "min_vertical_separation_m": mission.safety.min_vertical_m,
            "min_height_m": mission.min_height_m,
            "max_height_m": mission.max_height_m,
        },
    }
    for t in mission.targets:
        td: dict[str, Any] = {
            "id": t.id, "lat": t.position.lat, "lon": t.position.lon, "reward": t.reward,
        }
        if t.window_s is not None:
            td["window_s"] = list(t.window_s)
        if t.velocity_mps != (0.0, 0.0):
            td["velocity_mps"] = list(t.velocity_mps)
        if t.appears_at_s > 0.0:
            td["appears_at_s"] = t.appears_at_s
        doc["targets"].append(td)
    for z in mission.no_fly:
        doc["obstacles"].append({"id": z.id, "polygon": [[p.lat, p.lon] for p in z.polygon]})
    for h in mission.threats:
        doc["obstacles"].append({
            "id": h.id, "center": {"lat": h.center.lat, "lon": h.center.lon},
            "radius_m": h.radius_m, "sigma_m": h.sigma_m, "lethality": h.lethality,
        })
    if mission.events:
        doc["events"] = []
        for e in mission.events:
            ed: dict[str, Any] = {"at_s": e.at_s, "kind": e.kind}
            if e.vehicle is not None:
                ed["vehicle"] = e.vehicle
            if e.duration_s is not None:
                ed["duration_s"] = e.duration_s
            ed |= {k: _plain(v) for k, v in e.params.items()}
            doc["events"].append(ed)
    return doc



def dump_scenario(doc: Mapping[str, Any]) -> str:
    """Scenario document (plain dicts/lists/numbers/strings) -> TOML text.

    Scalars first, then `[tables]`, then `[[arrays of tables]]`; nested tables inside those
    are written inline (`start = { lat = ..., lon = ... }`) and arrays on one line, the way the
    shipped scenarios read. numpy scalars and arrays are accepted. `None` values are left out.
    `tomllib.loads(dump_scenario(doc))` gives `doc` back (tuples become lists).
    """
    doc = _plain(doc)
    scalars: list[str] = []
    tables: list[str] = []
    arrays: list[str] = []
    for key, value in doc.items():
        if isinstance(value, dict):
            tables.append(f"\n[{_toml_key(key)}]\n" + _toml_entries(value))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for item in value:
                arrays.append(f"\n[[{_toml_key(key)}]]\n" + _toml_entries(item))
        else:
            scalars.append(f"{_toml_key(key)} = {_toml_value(value)}\n")
    return "".join(scalars) + "".join(tables) + "".join(arrays)


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_INT64 = (-(2**63), 2**63 - 1)


def _toml_entries(table: Mapping[str, Any]) -> str:
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in table.items())


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_string(text: str) -> str:
    if any(0xD800 <= ord(c) <= 0xDFFF for c in text):
        raise ValueError(f"cannot write a lone surrogate to TOML: {text!r}")
    # A JSON string is a TOML basic string, except that TOML also wants DEL escaped.
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise ValueError(f"integer out of TOML's 64-bit range: {value}")
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        if not value:
            return "{}"
        inner = ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + inner + " }"
    raise TypeError(f"cannot write {type(value).__name__} to TOML: {value!r}")


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple | np.ndarray):
        return [_plain(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value
