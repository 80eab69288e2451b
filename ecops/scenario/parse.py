"""Scenario TOML text or document -> validated `Mission` (`parse_scenario`,
`mission_from_document`), the `[safety]` layers included."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

from shapely.geometry import Point, Polygon

from ecops.geo import GeoPoint, LocalFrame
from ecops.limits import (
    MAX_FIELD_EXTENT_M,
    MAX_HEIGHT_M,
    MAX_SCENARIO_BYTES,
)
from ecops.mission import (
    DEFAULT_MAX_HEIGHT_M,
    DEFAULT_MIN_HEIGHT_M,
    DEFAULT_NO_FLY_MARGIN_M,
    Mission,
    NoFlyZone,
    ObjectiveWeights,
    Target,
    Threat,
    VehicleSpec,
)
from ecops.scenario.events import EVENT_KINDS, EventKind, read_events
from ecops.scenario.reader import MISSING, Reader, ScenarioError, scenario_error, type_name
from ecops.scenario.world import Poly, World, ne_of, read_polygon, read_target
from ecops.separation.layers import LayerAssignment, LayerError, assign_layers
from ecops.separation.standard import (
    DEFAULT_HORIZONTAL_M,
    DEFAULT_VERTICAL_M,
    SeparationStandard,
    horizontal_problem,
    vertical_problem,
)
from ecops.toml_input import TomlInputError, check_document, loads

MAX_BANK_DEG: Final = 70.0
"""A turn radius needing more bank than this at cruise speed is not flyable by a fixed-wing."""

_G_MPS2: Final = 9.80665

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
_POLYGON_OBSTACLE_KEYS: Final = ("id", "polygon")
_THREAT_KEYS: Final = ("id", "center", "radius_m", "sigma_m", "lethality")
_CENTER_KEYS: Final = ("lat", "lon")

DEFAULT_START_ALT_M: Final = 100.0
"""Holding height above home when a vehicle's `start.alt_m` is left out."""
MIN_HOLD_HEIGHT_M: Final = 30.0
"""A start lower than this above home is warned about (`scenario_warnings`)."""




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
        raise scenario_error(source, exc) from None
    return mission_from_document(doc, source, event_kinds=event_kinds)



def mission_from_document(
    doc: Mapping[str, Any],
    source: str = "<document>",
    *,
    event_kinds: Mapping[str, EventKind] | None = None,
) -> Mission:
    """Validate an already-decoded scenario document (what `tomllib.loads` returns)."""
    kinds = EVENT_KINDS if event_kinds is None else event_kinds
    r = Reader(source)
    r.table(doc, "")
    try:
        check_document(doc)  # a decoded dict from elsewhere gets the file's bounds too
    except TomlInputError as exc:
        raise scenario_error(source, exc) from None
    r.keys(doc, "", _TOP_KEYS)
    head = _header(r, doc)
    # Home first: it is the origin of the frame every other check runs in.
    home = _home(r, doc)
    frame = LocalFrame(home)
    field_poly = _field(r, doc, frame)
    objective = _objective(r, doc)
    vehicles = _vehicles(r, doc, home, frame)
    # Obstacles before targets, so targets can be checked against them.
    obstacles = _obstacles(r, doc, frame)
    world = World(frame, field_poly.shape, tuple(obstacles.no_fly), tuple(obstacles.shapes),
                  tuple(f"{z.id!r} ({k})"
                        for z, k in zip(obstacles.no_fly, obstacles.keys, strict=True)),
                  head.time_limit_s, head.no_fly_margin_m, head.visit_radius_m)
    _check_home_and_starts(r, doc, world, obstacles, vehicles)

    targets: list[Target] = []
    target_ids: set[str] = set()
    for i, raw in enumerate(r.array(r.get(doc, "", "targets"), "targets", min_len=1)):
        targets.append(read_target(r, world, raw, f"targets[{i}]", target_ids))
        target_ids.add(targets[-1].id)

    events = read_events(r, doc, kinds, head.time_limit_s)
    for i, e in enumerate(events):
        if e.kind == "target_turn" and e.params.get("target") not in target_ids:
            r.fail(f"events[{i}].target", e.params.get("target"), "no target has this id")

    safety, min_h, max_h, layers = _safety(r, doc, home, [v for v, _ in vehicles])

    return Mission(
        name=head.name,
        time_limit_s=head.time_limit_s,
        visit_radius_m=head.visit_radius_m,
        home=home,
        frame=frame,
        field_polygon=field_poly.geo,
        field_ne=field_poly.ne,
        objective=objective,
        vehicles=tuple(v for v, _ in vehicles),
        targets=tuple(targets),
        no_fly=tuple(obstacles.no_fly),
        threats=tuple(obstacles.threats),
        events=events,
        source=source,
        description=head.description,
        no_fly_margin_m=head.no_fly_margin_m,
        min_horizontal_separation_m=safety.min_horizontal_m,
        min_vertical_separation_m=safety.min_vertical_m,
        min_height_m=min_h,
        max_height_m=max_h,
        layers_m=layers.heights_m,
    )


@dataclass(frozen=True)
class _Header:
    name: str
    description: str
    time_limit_s: float
    visit_radius_m: float
    no_fly_margin_m: float


def _header(r: Reader, doc: Mapping[str, Any]) -> _Header:
    """The top level's scalars."""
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
    return _Header(name, description, time_limit_s, visit_radius_m, no_fly_margin_m)


def _home(r: Reader, doc: Mapping[str, Any]) -> GeoPoint:
    home_t = r.table(r.get(doc, "", "home"), "home")
    r.keys(home_t, "home", _HOME_KEYS)
    home = GeoPoint(
        r.lat(r.get(home_t, "home", "lat"), "home.lat"),
        r.lon(r.get(home_t, "home", "lon"), "home.lon"),
        r.bounded(home_t["alt_m"], "home.alt_m", "home.alt_m") if "alt_m" in home_t else 0.0,
    )
    if abs(home.lat) > 85.0:
        r.fail("home.lat", home.lat, "polar fields (|lat| > 85) are not supported")
    return home


def _field(r: Reader, doc: Mapping[str, Any], frame: LocalFrame) -> Poly:
    """`[field]`: a simple polygon within MAX_FIELD_EXTENT_M of home, home inside it."""
    field_t = r.table(r.get(doc, "", "field"), "field")
    r.keys(field_t, "field", _FIELD_KEYS)
    field_poly = read_polygon(r, frame, r.get(field_t, "field", "polygon"), "field.polygon")
    for i, ne in enumerate(field_poly.ne):
        if math.hypot(*ne) > MAX_FIELD_EXTENT_M:
            r.fail(
                f"field.polygon[{i}]", [field_poly.geo[i].lat, field_poly.geo[i].lon],
                f"vertex is {math.hypot(*ne) / 1000:.0f} km from home; the field must lie "
                f"within {MAX_FIELD_EXTENT_M / 1000:.0f} km",
            )
    if not field_poly.shape.covers(Point(0.0, 0.0)):
        r.fail("home", dict(doc["home"]), "home is outside the field")
    return field_poly


def _vehicles(r: Reader, doc: Mapping[str, Any], home: GeoPoint, frame: LocalFrame
              ) -> list[tuple[VehicleSpec, str]]:
    """`[[vehicles]]`, each with its key path (for the checks that need the world too)."""
    vehicles_raw = r.array(r.get(doc, "", "vehicles"), "vehicles", min_len=1)
    if len(vehicles_raw) > MAX_VEHICLES:
        r.fail("vehicles", f"<{len(vehicles_raw)} vehicles>",
               f"at most {MAX_VEHICLES} vehicles (MAVLink system id = index + 1)")
    out: list[tuple[VehicleSpec, str]] = []
    for i, raw in enumerate(vehicles_raw):
        path = f"vehicles[{i}]"
        out.append((_vehicle(r, raw, path, i, home, frame), path))
    return out


def _vehicle(r: Reader, raw: object, path: str, index: int, home: GeoPoint,
             frame: LocalFrame) -> VehicleSpec:
    vt = r.table(raw, path)
    r.keys(vt, path, _VEHICLE_KEYS)
    vid = r.ident(r.get(vt, path, "id"), f"{path}.id")
    if vid in r.vehicle_ids:
        r.fail(f"{path}.id", vid, "duplicate vehicle id")
    r.vehicle_ids.add(vid)
    start = _start(r, r.get(vt, path, "start"), f"{path}.start", home)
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
    return VehicleSpec(vid, index, start, ne_of(frame, start), speed, radius, endurance)


def _start(r: Reader, raw: object, path: str, home: GeoPoint) -> GeoPoint:
    st = r.table(raw, path)
    r.keys(st, path, _START_KEYS)
    # alt_m is AMSL like every GeoPoint altitude (home.alt_m is the ground elevation).
    alt = home.alt_m + DEFAULT_START_ALT_M
    if "alt_m" in st:
        alt = r.number(st["alt_m"], f"{path}.alt_m")
        if alt <= home.alt_m:
            r.fail(f"{path}.alt_m", st["alt_m"],
                   f"start is not above home's ground (home.alt_m = {home.alt_m:g}); "
                   "alt_m is metres AMSL")
        if alt - home.alt_m > MAX_HEIGHT_M:
            r.fail(f"{path}.alt_m", st["alt_m"],
                   f"start is more than {MAX_HEIGHT_M:g} m above home (home.alt_m = "
                   f"{home.alt_m:g}); alt_m is metres AMSL")
    return GeoPoint(r.lat(r.get(st, path, "lat"), f"{path}.lat"),
                    r.lon(r.get(st, path, "lon"), f"{path}.lon"), alt)


@dataclass
class _Obstacles:
    no_fly: list[NoFlyZone] = field(default_factory=list)
    keys: list[str] = field(default_factory=list)  # of each no-fly area
    shapes: list[Polygon] = field(default_factory=list)  # of each no-fly area
    threats: list[Threat] = field(default_factory=list)


def _obstacles(r: Reader, doc: Mapping[str, Any], frame: LocalFrame) -> _Obstacles:
    """`[[obstacles]]`: no-fly polygons and uncertain threats, ids unique across both."""
    out = _Obstacles()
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
            poly = read_polygon(r, frame, ot["polygon"], f"{path}.polygon")
            out.no_fly.append(NoFlyZone(oid, poly.geo, poly.ne))
            out.keys.append(path)
            out.shapes.append(poly.shape)
        else:
            out.threats.append(_threat(r, ot, path, oid, frame))
    return out


def _threat(r: Reader, ot: Mapping[str, Any], path: str, oid: str,
            frame: LocalFrame) -> Threat:
    ct = r.table(ot["center"], f"{path}.center")
    r.keys(ct, f"{path}.center", _CENTER_KEYS)
    center = GeoPoint(
        r.lat(r.get(ct, f"{path}.center", "lat"), f"{path}.center.lat"),
        r.lon(r.get(ct, f"{path}.center", "lon"), f"{path}.center.lon"),
    )
    center_ne = ne_of(frame, center)
    if math.hypot(*center_ne) > MAX_FIELD_EXTENT_M:
        r.fail(f"{path}.center", dict(ct), "threat is too far from home")
    radius_m = r.bounded(r.get(ot, path, "radius_m"), f"{path}.radius_m",
                         "obstacles.radius_m")
    sigma_m = 0.0
    if "sigma_m" in ot:
        sigma_m = r.bounded(ot["sigma_m"], f"{path}.sigma_m", "obstacles.sigma_m")
    leth = r.bounded(r.get(ot, path, "lethality"), f"{path}.lethality",
                     "obstacles.lethality")
    return Threat(oid, center, center_ne, radius_m, sigma_m, leth)


def _check_home_and_starts(r: Reader, doc: Mapping[str, Any], world: World,
                           obstacles: _Obstacles,
                           vehicles: Sequence[tuple[VehicleSpec, str]]) -> None:
    """Home and starts: inside the field, outside no-fly areas, room to circle there, and
    every start connected to home."""
    areas = list(zip(obstacles.no_fly, obstacles.shapes, obstacles.keys, strict=True))
    for zone, shape, zkey in areas:
        if shape.covers(Point(0.0, 0.0)):
            r.fail("home", dict(doc["home"]), f"home is inside no-fly area {zone.id!r} ({zkey})")
    for v, vkey in vehicles:
        p = Point(*v.start_ne)
        start_val = {"lat": v.start.lat, "lon": v.start.lon}
        if not world.field_shape.covers(p):
            r.fail(f"{vkey}.start", start_val, f"start of {v.id!r} is outside the field")
        for zone, shape, zkey in areas:
            if shape.covers(p):
                r.fail(f"{vkey}.start", start_val,
                       f"start of {v.id!r} is inside no-fly area {zone.id!r} ({zkey})")
        room = v.min_turn_radius_m
        edge = world.field_shape.exterior.distance(p)
        if edge < room:
            r.fail(f"{vkey}.start", start_val,
                   f"start of {v.id!r} is {edge:.0f} m from the field edge; it needs "
                   f"min_turn_radius_m = {room:g} m to hold there")
        for zone, shape, zkey in areas:
            gap = shape.distance(p)
            if gap < room:
                r.fail(f"{vkey}.start", start_val,
                       f"start of {v.id!r} is {gap:.0f} m from no-fly area {zone.id!r} "
                       f"({zkey}); it needs min_turn_radius_m = {room:g} m to hold there")
    # after every start has been checked on its own: those errors name the nearer cause
    for v, vkey in vehicles:
        if not world.reachable.covers(Point(*v.start_ne)):
            r.fail(f"{vkey}.start", {"lat": v.start.lat, "lon": v.start.lon},
                   f"start of {v.id!r} is walled off from home by no-fly areas")


def _safety(r: Reader, doc: Mapping[str, Any], home: GeoPoint,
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
            return f"expected a number of metres above home, got {type_name(value)}"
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


def _objective(r: Reader, doc: Mapping[str, Any]) -> ObjectiveWeights:
    if "objective" not in doc:
        return ObjectiveWeights()
    ot = r.table(doc["objective"], "objective")
    r.keys(ot, "objective", _OBJECTIVE_KEYS)
    values: dict[str, float] = {}
    for k in _OBJECTIVE_KEYS:
        if k in ot:
            values[k] = r.bounded(ot[k], f"objective.{k}", f"objective.{k}")
    return ObjectiveWeights(**values)

