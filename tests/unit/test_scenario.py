"""Scenario TOML: validation errors, shipped scenarios, random generator, TOML writer, frame."""

from __future__ import annotations

import copy
import itertools
import math
import pickle
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyproj import Geod
from shapely.geometry import Point, Polygon

from bench.scenario_gen import random_scenario
from ecops.geo import GeoPoint
from ecops.mission import Mission, ObjectiveWeights
from ecops.scenario import (
    EVENT_KINDS,
    MISSING,
    EventKind,
    ScenarioError,
    dump_scenario,
    mission_from_document,
    mission_to_document,
    parse_scenario,
    scenario_warnings,
    target_from_document,
)

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"
SPEC_EXAMPLE = Path(__file__).with_name("data") / "spec-5.2-example.toml"
GEOD = Geod(ellps="WGS84")


def base_doc() -> dict[str, Any]:
    """The SPEC 5.2 example plus a second vehicle and target, as a mutable document."""
    doc = tomllib.loads(SPEC_EXAMPLE.read_text())
    doc["vehicles"].append({
        "id": "uav2", "start": {"lat": 37.7395, "lon": -92.1420, "alt_m": 130.0},
        "cruise_speed_mps": 18.0, "min_turn_radius_m": 60.0, "endurance_s": 3600.0,
    })
    doc["targets"].append({"id": "t2", "lat": 37.7380, "lon": -92.1300, "reward": 50.0})
    return doc


_STEP = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


def _walk(doc: Any, path: str) -> tuple[Any, str | int]:
    steps: list[str | int] = [
        m.group(1) if m.group(1) is not None else int(m.group(2)) for m in _STEP.finditer(path)
    ]
    node = doc
    for step in steps[:-1]:
        node = node[step]
    return node, steps[-1]


def edit(**changes: Any) -> dict[str, Any]:
    """base_doc() with dotted-path keys (`__` for `.`, `_I_` for `[I]`) set, or deleted if DEL."""
    doc = base_doc()
    for raw, value in changes.items():
        path = re.sub(r"_(\d+)_", r"[\1].", raw.replace("__", ".")).replace("..", ".")
        path = path.rstrip(".")
        node, last = _walk(doc, path)
        if value is DEL:
            del node[last]
        else:
            node[last] = value
    return doc


DEL = object()

NOFLY = [[37.7420, -92.1430], [37.7420, -92.1400], [37.7440, -92.1400], [37.7440, -92.1430]]


def parse_doc(doc: dict[str, Any], source: str = "case.toml") -> Mission:
    return parse_scenario(dump_scenario(doc), source)


# (document, expected key, expected value, fragment of the problem)
ERROR_CASES: list[tuple[str, dict[str, Any], str, object, str]] = [
    ("missing name", edit(name=DEL), "name", MISSING, "required key is missing"),
    ("missing field", edit(field=DEL), "field", MISSING, "required key is missing"),
    ("missing target lat", edit(targets_0_lat=DEL), "targets[0].lat", MISSING, "missing"),
    ("unknown top key", {**base_doc(), "time_limt_s": 5}, "time_limt_s", 5,
     "did you mean 'time_limit_s'"),
    ("unknown target key", edit(targets_1_rewrd=3.0), "targets[1].rewrd", 3.0,
     "did you mean 'reward'"),
    ("unknown start key", edit(vehicles_0_start__altitude=90.0), "vehicles[0].start.altitude",
     90.0, "unknown key in [vehicles[0].start]"),
    ("unknown objective key", edit(objective__vehicle_valu=1.0), "objective.vehicle_valu", 1.0,
     "did you mean 'vehicle_value'"),
    ("unknown key, no close match", edit(home__zzzz=1), "home.zzzz", 1, "unknown key in [home]"),
    ("string for number", edit(time_limit_s="900"), "time_limit_s", "900",
     "expected a number, got a string"),
    ("bool is not a number", edit(vehicles_0_cruise_speed_mps=True),
     "vehicles[0].cruise_speed_mps", True, "expected a number, got a boolean"),
    ("nan", edit(visit_radius_m=math.nan), "visit_radius_m", math.nan, "finite"),
    ("negative margin", edit(no_fly_margin_m=-5.0), "no_fly_margin_m", -5.0, "must be >= 0"),
    ("margin leaves a target unreachable", edit(no_fly_margin_m=5000.0), "targets[0]",
     {"lat": 37.747, "lon": -92.145}, "no_fly_margin_m = 5000 and visit_radius_m = 50"),
    ("inf reward", edit(targets_0_reward=math.inf), "targets[0].reward", math.inf, "finite"),
    ("lat out of range", edit(targets_0_lat=91.0), "targets[0].lat", 91.0, "[-90, 90]"),
    ("lon out of range", edit(home__lon=-181.0), "home.lon", -181.0, "[-180, 180]"),
    ("field not a table", edit(field=3), "field", 3, "expected a table"),
    ("vehicles not an array", edit(vehicles="uav1"), "vehicles", "uav1", "expected an array"),
    ("no vehicles", edit(vehicles=[]), "vehicles", [], "at least 1"),
    ("polygon of two points", edit(field__polygon=[[37.73, -92.15], [37.75, -92.12]]),
     "field.polygon", [[37.73, -92.15], [37.75, -92.12]], "at least 3"),
    ("polygon vertex not a pair", edit(obstacles_0_polygon=[[37.742, -92.143, 5.0], *NOFLY[1:]]),
     "obstacles[0].polygon[0]", [37.742, -92.143, 5.0], "expected 2 numbers"),
    ("bow-tie polygon", edit(obstacles_0_polygon=[NOFLY[0], NOFLY[2], NOFLY[1], NOFLY[3]]),
     "obstacles[0].polygon", [NOFLY[0], NOFLY[2], NOFLY[1], NOFLY[3]], "not a simple polygon"),
    ("zero-area polygon", edit(obstacles_0_polygon=[[37.742, -92.143], [37.743, -92.142],
                                                    [37.744, -92.141]]),
     "obstacles[0].polygon", [[37.742, -92.143], [37.743, -92.142], [37.744, -92.141]],
     "zero area"),
    ("home outside field", edit(home__lat=37.7600), "home",
     {"lat": 37.76, "lon": -92.1402, "alt_m": 0.0}, "home is outside the field"),
    ("home in no-fly", edit(obstacles_0_polygon=[[37.7400, -92.1410], [37.7400, -92.1395],
                                                 [37.7410, -92.1395], [37.7410, -92.1410]],
                            vehicles_0_start__lat=37.746),
     "home", {"lat": 37.7405, "lon": -92.1402, "alt_m": 0.0}, "inside no-fly area 'o1'"),
    ("target outside field", edit(targets_1_lat=37.7600), "targets[1]",
     {"lat": 37.76, "lon": -92.13}, "target 't2' is outside the field"),
    ("pop-up outside field", edit(targets_0_lon=-92.1600), "targets[0]",
     {"lat": 37.747, "lon": -92.16}, "pop-up target 't1' is outside the field"),
    ("target in no-fly", edit(targets_1_lat=37.7430, targets_1_lon=-92.1415), "targets[1]",
     {"lat": 37.743, "lon": -92.1415}, "inside no-fly area 'o1' (obstacles[0])"),
    ("start in no-fly", edit(vehicles_1_start={"lat": 37.7430, "lon": -92.1415}),
     "vehicles[1].start", {"lat": 37.743, "lon": -92.1415}, "inside no-fly area 'o1'"),
    ("start outside field", edit(vehicles_1_start__lon=-92.1600), "vehicles[1].start",
     {"lat": 37.7395, "lon": -92.16}, "outside the field"),
    ("start too close to edge", edit(vehicles_1_start__lat=37.7353), "vehicles[1].start",
     {"lat": 37.7353, "lon": -92.142}, "from the field edge"),
    ("start too close to no-fly", edit(vehicles_1_start={"lat": 37.7415, "lon": -92.1415}),
     "vehicles[1].start", {"lat": 37.7415, "lon": -92.1415}, "from no-fly area 'o1'"),
    ("duplicate vehicle id", edit(vehicles_1_id="uav1"), "vehicles[1].id", "uav1",
     "duplicate vehicle id"),
    ("duplicate target id", edit(targets_1_id="t1"), "targets[1].id", "t1",
     "duplicate target id"),
    ("duplicate obstacle id", edit(obstacles_1_id="o1"), "obstacles[1].id", "o1",
     "duplicate obstacle id"),
    ("vehicle with no id", edit(vehicles_1_id=DEL), "vehicles[1].id", MISSING, "missing"),
    ("empty id", edit(vehicles_1_id=""), "vehicles[1].id", "", "must not be empty"),
    ("id with space", edit(targets_1_id="t 2"), "targets[1].id", "t 2", "ids are 1-64"),
    ("id with slash", edit(vehicles_1_id="uav/2"), "vehicles[1].id", "uav/2", "ids are 1-64"),
    ("id not a string", edit(obstacles_0_id=3), "obstacles[0].id", 3, "expected a string"),
    ("walled-off target", edit(obstacles=[{"id": "wall", "polygon": [
        [37.7440, -92.1600], [37.7440, -92.1200], [37.7450, -92.1200], [37.7450, -92.1600]]}]),
     "targets[0]", {"lat": 37.747, "lon": -92.145}, "walled off from home"),
    ("negative speed", edit(vehicles_0_cruise_speed_mps=-18.0), "vehicles[0].cruise_speed_mps",
     -18.0, "must be >= 1"),
    ("zero speed", edit(vehicles_1_cruise_speed_mps=0), "vehicles[1].cruise_speed_mps", 0,
     "must be >= 1"),
    ("zero turn radius", edit(vehicles_0_min_turn_radius_m=0.0), "vehicles[0].min_turn_radius_m",
     0.0, "must be >= 1"),
    ("turn too tight", edit(vehicles_0_min_turn_radius_m=10.0), "vehicles[0].min_turn_radius_m",
     10.0, "deg of bank"),
    ("zero endurance", edit(vehicles_0_endurance_s=0.0), "vehicles[0].endurance_s", 0.0,
     "must be > 0"),
    ("start on the ground", edit(vehicles_0_start__alt_m=0.0), "vehicles[0].start.alt_m", 0.0,
     "not above home's ground (home.alt_m = 0)"),
    ("start below a high home", edit(home__alt_m=330.0), "vehicles[0].start.alt_m", 100.0,
     "alt_m is metres AMSL"),
    ("zero time limit", edit(time_limit_s=0), "time_limit_s", 0, "must be > 0"),
    ("window start > end", edit(targets_0_window_s=[300.0, 100.0]), "targets[0].window_s",
     [300.0, 100.0], "opens after it closes"),
    ("window before 0", edit(targets_0_window_s=[-5.0, 100.0]), "targets[0].window_s",
     [-5.0, 100.0], "before t = 0"),
    ("window of 3", edit(targets_0_window_s=[0.0, 1.0, 2.0]), "targets[0].window_s",
     [0.0, 1.0, 2.0], "expected 2 numbers"),
    ("negative reward", edit(targets_1_reward=-1.0), "targets[1].reward", -1.0, "must be >= 0"),
    ("pop-up after time limit", edit(targets_0_appears_at_s=1000.0), "targets[0].appears_at_s",
     1000.0, "after the time limit"),
    ("moving target leaves field", edit(targets_1_velocity_mps=[0.0, 5.0]),
     "targets[1].velocity_mps", [0.0, 5.0], "leaves the field"),
    ("negative sigma", edit(obstacles_1_sigma_m=-1.0), "obstacles[1].sigma_m", -1.0,
     "must be >= 0"),
    ("lethality > 1", edit(obstacles_1_lethality=1.5), "obstacles[1].lethality", 1.5,
     "within [0, 1]"),
    ("lethality < 0", edit(obstacles_1_lethality=-0.1), "obstacles[1].lethality", -0.1,
     "within [0, 1]"),
    ("zero radius", edit(obstacles_1_radius_m=0.0), "obstacles[1].radius_m", 0.0, "must be >= 1"),
    ("threat without radius", edit(obstacles_1_radius_m=DEL), "obstacles[1].radius_m", MISSING,
     "missing"),
    ("obstacle with both", edit(obstacles_1_polygon=NOFLY), "obstacles[1]",
     {**base_doc()["obstacles"][1], "polygon": NOFLY}, "not both"),
    ("obstacle with neither", edit(obstacles_1_center=DEL), "obstacles[1].polygon", MISSING,
     "needs `polygon`"),
    ("polygon obstacle with radius", edit(obstacles_0_radius_m=50.0), "obstacles[0].radius_m",
     50.0, "unknown key in [obstacles[0]]"),
    ("negative weight", edit(objective__fuel_value=-1.0), "objective.fuel_value", -1.0,
     "must be >= 0"),
    ("zero loss scale", edit(objective__loss_scale=0.0), "objective.loss_scale", 0.0,
     "must be > 0"),
    ("unknown event kind", edit(events_0_kind="link_drop"), "events[0].kind", "link_drop",
     "did you mean 'link_dropout'"),
    ("unknown event kind, no match", edit(events_0_kind="meteor"), "events[0].kind", "meteor",
     "known: kill_companion, link_dropout"),
    ("event unknown vehicle", edit(events_0_vehicle="uav3"), "events[0].vehicle", "uav3",
     "no vehicle has this id"),
    ("event before 0", edit(events_0_at_s=-1.0), "events[0].at_s", -1.0, "within [0"),
    ("event after limit", edit(events_0_at_s=901.0), "events[0].at_s", 901.0, "within [0"),
    ("event without duration", edit(events_0_duration_s=DEL), "events[0].duration_s", MISSING,
     "needs a duration"),
    ("event without vehicle", edit(events_0_vehicle=DEL), "events[0].vehicle", MISSING,
     "needs a vehicle"),
    ("kill with duration", edit(events_0_kind="kill_companion"), "events[0].duration_s", 20.0,
     "unknown key in [events[0]]"),
    ("partition of nobody", edit(events_0_kind="partition", events_0_vehicle=DEL),
     "events[0].vehicle", MISSING, "`vehicle` (isolated from the rest) or `groups`"),
    ("partition unknown member", edit(events_0_kind="partition", events_0_vehicle=DEL,
                                      events_0_groups=[["uav1"], ["uav9"]]),
     "events[0].groups[1][0]", "uav9", "no vehicle has this id"),
    ("partition twice", edit(events_0_kind="partition", events_0_vehicle=DEL,
                             events_0_groups=[["uav1"], ["uav1", "uav2"]]),
     "events[0].groups[1][0]", "uav1", "already in events[0].groups[0]"),
    # Bounds (ecops.limits): values the market, the planner or the daemon cannot take.
    ("reward over the market's bound", edit(targets_1_reward=2e9), "targets[1].reward", 2e9,
     "must be <= 1e+09"),
    ("target faster than the market takes",
     edit(targets_1_velocity_mps=[1e5, 0.0], targets_1_window_s=[0.0, 0.0]),
     "targets[1].velocity_mps", [1e5, 0.0], "is over 1000 m/s"),
    ("endless endurance", edit(vehicles_0_endurance_s=1e308), "vehicles[0].endurance_s", 1e308,
     "must be <= 86400 s"),
    ("huge visit radius", edit(visit_radius_m=1e308), "visit_radius_m", 1e308,
     "must be <= 5000 m"),
    ("tiny visit radius", edit(visit_radius_m=1e-300), "visit_radius_m", 1e-300,
     "must be >= 1"),
    ("huge threat", edit(obstacles_1_radius_m=1e308), "obstacles[1].radius_m", 1e308,
     "must be <= 50000 m"),
    ("huge threat sigma", edit(obstacles_1_sigma_m=1e308), "obstacles[1].sigma_m", 1e308,
     "must be <= 50000 m"),
    ("huge time limit", edit(time_limit_s=1e9), "time_limit_s", 1e9, "must be <= 86400 s"),
    ("huge margin", edit(no_fly_margin_m=1e308), "no_fly_margin_m", 1e308, "must be <= 5000 m"),
    ("supersonic UAV", edit(vehicles_0_cruise_speed_mps=1e4, vehicles_0_min_turn_radius_m=1e7),
     "vehicles[0].cruise_speed_mps", 1e4, "must be <= 100 m/s"),
    ("huge turn radius", edit(vehicles_0_min_turn_radius_m=1e308), "vehicles[0].min_turn_radius_m",
     1e308, "must be <= 5000 m"),
    ("home in orbit", edit(home__alt_m=1e7), "home.alt_m", 1e7, "must be <= 9000 m"),
    ("start in orbit", edit(vehicles_0_start__alt_m=1e7), "vehicles[0].start.alt_m", 1e7,
     "more than 5000 m above home"),
    ("huge weight", edit(objective__vehicle_value=1e308), "objective.vehicle_value", 1e308,
     "must be <= 1e+09"),
    ("huge loss scale", edit(objective__loss_scale=1e308), "objective.loss_scale", 1e308,
     "must be <= 1000"),
    ("window to the end of time", edit(targets_1_window_s=[0.0, 1e308]),
     "targets[1].window_s[1]", 1e308, "must be <= 86400 s"),
    ("endless fault", edit(events_0_duration_s=1e308), "events[0].duration_s", 1e308,
     "must be <= 86400 s"),
    ("turn target faster than the market takes",
     edit(events=[{"at_s": 10.0, "kind": "target_turn", "target": "t2",
                   "velocity_mps": [0.0, 2000.0]}]),
     "events[0].velocity_mps", [0.0, 2000.0], "is over 1000 m/s"),
]


@pytest.mark.parametrize(
    ("doc", "key", "value", "problem"),
    [c[1:] for c in ERROR_CASES],
    ids=[c[0] for c in ERROR_CASES],
)
def test_validation_error_names_source_key_and_value(
    doc: dict[str, Any], key: str, value: object, problem: str
) -> None:
    with pytest.raises(ScenarioError) as info:
        parse_doc(doc)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.source, err.key) == ("case.toml", key), str(err)
    if value is not None:
        same = (
            (isinstance(value, float) and math.isnan(value) and math.isnan(err.value))  # type: ignore[arg-type]
            or err.value == value
        )
        assert same, f"{err.value!r} != {value!r}"
    line = str(err)
    assert "\n" not in line
    assert line.startswith(f"case.toml: {key} = "), line
    if value is not None:
        assert repr(value)[:40] in line or (value is MISSING and "<missing>" in line), line
    assert problem in err.problem, line
    assert line.endswith(err.problem)


def test_error_survives_pickling() -> None:
    err = ScenarioError("a.toml", "targets[0].lat", 91.0, "latitude must be within [-90, 90]")
    again = pickle.loads(pickle.dumps(err))
    assert (again.source, again.key, again.value, again.problem, str(again)) == (
        err.source, err.key, err.value, err.problem, str(err))


def test_toml_syntax_error_is_one_line() -> None:
    with pytest.raises(ScenarioError) as info:
        parse_scenario('name = "x"\ntime_limit_s = = 3\n', "bad.toml")
    assert str(info.value).startswith("bad.toml: not valid TOML: ")
    assert "line 2" in str(info.value)
    assert "\n" not in str(info.value)


def test_long_values_are_shortened_to_keep_one_line() -> None:
    poly = [[37.742 + i * 1e-5, -92.143] for i in range(40)]
    with pytest.raises(ScenarioError) as info:
        parse_doc(edit(obstacles_0_polygon=poly))
    assert len(str(info.value)) < 250
    assert info.value.value == poly  # the full value stays available to callers


def test_spec_example_parses_exactly_as_written() -> None:
    m = parse_scenario(SPEC_EXAMPLE.read_text(), "spec.toml")
    assert m.name == "paper-fig11" and m.source == "spec.toml"
    assert m.time_limit_s == 900.0 and m.visit_radius_m == 50.0
    assert m.home == GeoPoint(37.7405, -92.1402, 0.0)
    assert m.frame.origin == m.home
    assert len(m.field_polygon) == 4
    assert m.objective == ObjectiveWeights(vehicle_value=500.0, fuel_value=50.0)
    (v,) = m.vehicles
    assert (v.id, v.index, v.system_id, v.cruise_speed_mps, v.min_turn_radius_m) == (
        "uav1", 0, 1, 18.0, 60.0)
    assert v.start.alt_m == 100.0
    (t,) = m.targets
    assert t.is_popup and t.appears_at_s == 120.0 and t.window_s == (0.0, 900.0)
    assert m.known_targets(0.0) == () and m.known_targets(120.0) == (t,)
    assert [z.id for z in m.no_fly] == ["o1"] and [h.id for h in m.threats] == ["o2"]
    assert m.threats[0].sigma_m == 40.0 and m.threats[0].lethality == 0.5
    (e,) = m.events
    assert (e.at_s, e.kind, e.vehicle, e.duration_s) == (60.0, "link_dropout", "uav1", 20.0)


def test_spec_example_copy_matches_the_spec() -> None:
    spec = ROOT.parent.parent / "shared" / "SPEC.md"
    candidates = [spec, Path("/work/shared/SPEC.md")]
    found = next((p for p in candidates if p.exists()), None)
    if found is None:
        pytest.skip("SPEC.md not beside the checkout")
    text = found.read_text()
    start = text.index('```toml\nname = "paper-fig11"') + len("```toml\n")
    assert text[start : text.index("```", start)] == SPEC_EXAMPLE.read_text()


def test_local_coordinates_come_from_the_home_frame() -> None:
    m = parse_scenario(SPEC_EXAMPLE.read_text())
    assert m.home_ne == (0.0, 0.0)
    np.testing.assert_allclose(m.frame.point(m.home), [0.0, 0.0], atol=1e-9)
    v = m.vehicles[0]
    np.testing.assert_allclose(v.start_ne, m.frame.point(v.start), atol=1e-9)
    # 37.741, -92.139 is ~55 m north and ~106 m east of home
    assert 50 < v.start_ne[0] < 60 and 100 < v.start_ne[1] < 110
    for z in m.no_fly:
        np.testing.assert_allclose(
            z.polygon_ne, m.frame.to_local([p.lat for p in z.polygon], [p.lon for p in z.polygon]))


def test_defaults_for_optional_keys() -> None:
    doc = edit(objective=DEL, obstacles=DEL, events=DEL, home__alt_m=DEL,
               vehicles_0_start__alt_m=DEL, targets_0_window_s=DEL, targets_0_appears_at_s=DEL)
    m = parse_doc(doc)
    assert m.objective == ObjectiveWeights()
    assert m.no_fly == () and m.threats == () and m.events == ()
    assert m.home.alt_m == 0.0 and m.vehicles[0].start.alt_m == 100.0
    high = parse_doc(edit(home__alt_m=330.0, vehicles_0_start__alt_m=DEL,
                          vehicles_1_start__alt_m=450.0))
    assert [v.start.alt_m for v in high.vehicles] == [430.0, 450.0]  # AMSL
    t = m.targets[0]
    assert t.window_s is None and not t.is_popup and t.velocity_mps == (0.0, 0.0)


def test_closed_ring_and_description_accepted() -> None:
    ring = [*NOFLY, NOFLY[0]]
    m = parse_doc({**edit(obstacles_0_polygon=ring), "description": "demo"})
    assert len(m.no_fly[0].polygon) == 4 and m.description == "demo"


def test_event_kinds_can_be_extended() -> None:
    doc = edit(events_0_kind="gps_denial")
    with pytest.raises(ScenarioError, match="unknown event kind"):
        parse_doc(doc)
    kinds = {**EVENT_KINDS, "gps_denial": EventKind("GPS jammed", duration="required")}
    m = parse_scenario(dump_scenario(doc), "x.toml", event_kinds=kinds)
    assert m.events[0].kind == "gps_denial"
    assert {"link_dropout", "kill_companion", "restart_companion", "stop_companion",
            "partition"} <= set(EVENT_KINDS)


def test_partition_groups_land_in_params() -> None:
    doc = edit(events_0_kind="partition", events_0_vehicle=DEL,
               events_0_groups=[["uav1"], ["uav2"]])
    (e,) = parse_doc(doc).events
    assert e.vehicle is None and e.params["groups"] == (("uav1",), ("uav2",))
    assert parse_doc(mission_to_document(parse_doc(doc))).events[0].params == e.params


# ---------------------------------------------------------------------------------------------
# Shipped scenarios


def _load(name: str) -> Mission:
    path = SCENARIOS / f"{name}.toml"
    return parse_scenario(path.read_text(), str(path))


@pytest.mark.parametrize("name", ["paper-fig11", "paper-fig12", "paper-fig13"])
def test_shipped_scenario_is_flyable(name: str) -> None:
    m = _load(name)
    assert m.name == name
    assert abs(m.home.lat - 37.74) < 0.02 and abs(m.home.lon + 92.14) < 0.02
    fld = Polygon(m.field_ne)
    assert 2000 < fld.length / 4 < 5000  # a field a few km across
    nofly = [Polygon(z.polygon_ne) for z in m.no_fly]
    threats = [Point(h.center_ne).buffer(h.radius_m) for h in m.threats]
    assert len(nofly) >= 1 and len(threats) >= 1 and len(nofly) + len(threats) == 3
    for v in m.vehicles:
        assert v.cruise_speed_mps == 18.0 and v.min_turn_radius_m == 60.0
    for i, a in enumerate(nofly + threats):
        assert fld.exterior.distance(a) >= 300.0
        for b in (nofly + threats)[i + 1 :]:
            assert a.distance(b) >= 300.0
    for t in m.targets:
        p = Point(t.position_ne)
        assert fld.exterior.distance(p) >= 300.0, t.id
        assert all(a.distance(p) >= 300.0 for a in nofly + threats), t.id
    # Short enough to fly in a few simulated minutes: the farthest target and back is a lower
    # bound on the mission, one vehicle flying every target in order an upper one.
    pts = [(0.0, 0.0), *(t.position_ne for t in m.targets), (0.0, 0.0)]
    tour_s = sum(math.dist(a, b) for a, b in itertools.pairwise(pts)) / 18.0
    farthest_s = max(2 * math.hypot(*t.position_ne) for t in m.targets) / 18.0
    assert farthest_s > 180 and tour_s < 420
    assert m.time_limit_s >= 2 * tour_s


def test_paper_scenarios_differ_as_the_paper_says() -> None:
    f11, f12, f13 = (_load(f"paper-fig1{i}") for i in (1, 2, 3))
    assert len(f11.vehicles) == len(f12.vehicles) == 2 and len(f13.vehicles) == 1
    assert f11.vehicles[0].start.alt_m != f11.vehicles[1].start.alt_m
    assert [t.id for t in f11.targets] == ["t1", "t2", "t3"]
    assert not any(t.is_popup for t in f11.targets)
    assert [t.id for t in f12.targets if t.is_popup] == ["t3"]
    assert 60.0 <= f12.target("t3").appears_at_s <= 120.0
    assert f12.target("t3").position == f11.target("t3").position
    assert f12.no_fly == f11.no_fly and f12.threats == f11.threats
    (e,) = f13.events
    assert (e.kind, e.vehicle, e.duration_s) == ("link_dropout", "uav1", 20.0)
    assert 60.0 <= e.at_s <= 300.0  # mid-mission
    # Target 3 is where the single-vehicle mission ends: of all visiting orders (straight legs at
    # cruise speed, waiting for a window to open), the best (every reward, then shortest) is
    # t1, t2, t3, and no order that starts at t3 (the reversed tour) scores every reward.
    v = f13.vehicles[0]
    scored: list[tuple[float, float, tuple[str, ...]]] = []
    for order in itertools.permutations(f13.targets):
        here, t_s, score, length = v.start_ne, 0.0, 0.0, 0.0
        for t in order:
            length += math.dist(here, t.position_ne)
            t_s = max(t_s + math.dist(here, t.position_ne) / v.cruise_speed_mps,
                      (t.window_s or (0.0, 0.0))[0])
            score += t.reward if t_s <= (t.window_s or (0.0, math.inf))[1] else 0.0
            here = t.position_ne
        length += math.hypot(*here)
        scored.append((-score, length, tuple(t.id for t in order)))
    best = min(scored)
    assert best[2] == ("t1", "t2", "t3") and -best[0] == 300.0
    assert all(-s < 300.0 for s, _, o in scored if o[0] == "t3")


def test_docs_cover_every_key_and_event_kind() -> None:
    import importlib
    import pkgutil

    from ecops import scenario

    doc = (ROOT / "docs" / "scenario-format.md").read_text()
    modules = [importlib.import_module(f"ecops.scenario.{m.name}")
               for m in pkgutil.iter_modules(scenario.__path__)]
    keys = {k for module in modules for name in dir(module)
            if name.endswith("_KEYS") and name.startswith("_") for k in getattr(module, name)}
    assert len(keys) > 25
    missing = [k for k in sorted(keys | set(EVENT_KINDS) | {"groups"}) if f"`{k}" not in doc]
    assert not missing, f"docs/scenario-format.md does not mention {missing}"


# ---------------------------------------------------------------------------------------------
# Random scenarios and the TOML writer


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n_vehicles=st.integers(1, 4),
    n_targets=st.integers(1, 8),
    n_nofly=st.integers(0, 4),
    n_threats=st.integers(0, 3),
    popups=st.integers(0, 2),
    moving=st.integers(0, 2),
    windows=st.booleans(),
    events=st.lists(st.sampled_from(sorted(EVENT_KINDS)), max_size=3),
)
def test_random_scenario_round_trips(
    seed: int, n_vehicles: int, n_targets: int, n_nofly: int, n_threats: int,
    popups: int, moving: int, windows: bool, events: list[str],
) -> None:
    doc = random_scenario(
        np.random.default_rng(seed), n_vehicles, n_targets, n_nofly, n_threats,
        n_popups=min(popups, n_targets), n_moving=min(moving, n_targets), windows=windows,
        events=events,
    )
    text = dump_scenario(doc)
    assert tomllib.loads(text) == doc
    m = parse_scenario(text, f"random-{seed}.toml")
    assert len(m.vehicles) == n_vehicles and len(m.targets) == n_targets
    assert len(m.no_fly) == n_nofly and len(m.threats) == n_threats
    assert sum(t.is_popup for t in m.targets) == min(popups, n_targets)
    assert len(m.events) == len(events)
    for t, td in zip(m.targets, doc["targets"], strict=True):
        assert (t.position.lat, t.position.lon, t.reward) == (td["lat"], td["lon"], td["reward"])
    # Nothing covers home, a start or a target; corridors of 300 m are left.
    keep = [Point(0.0, 0.0), *(Point(v.start_ne) for v in m.vehicles),
            *(Point(t.position_ne) for t in m.targets)]
    areas = [Polygon(z.polygon_ne) for z in m.no_fly]
    areas += [Point(h.center_ne).buffer(h.radius_m + 2 * h.sigma_m) for h in m.threats]
    fld = Polygon(m.field_ne)
    for i, a in enumerate(areas):
        assert min(a.distance(p) for p in keep) >= 299.0
        assert fld.exterior.distance(a) >= 299.0
        assert all(a.distance(b) >= 299.0 for b in areas[i + 1 :])
    # And the model writes back to the same mission.
    assert parse_scenario(dump_scenario(mission_to_document(m)), m.source) == m


def test_random_scenario_is_deterministic_and_seed_dependent() -> None:
    a = random_scenario(np.random.default_rng(7), 3, 5)
    b = random_scenario(np.random.default_rng(7), 3, 5)
    c = random_scenario(np.random.default_rng(8), 3, 5)
    assert a == b and a != c


def test_random_scenario_refuses_impossible_requests() -> None:
    with pytest.raises(ValueError, match="no room"):
        random_scenario(np.random.default_rng(0), 2, 3, n_nofly=40, field_size_m=(2000, 2200))
    with pytest.raises(ValueError, match="unknown event kind"):
        random_scenario(np.random.default_rng(0), 1, 1, events=["meteor"])


_toml_scalars = (
    st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=False)
    | st.text()
)
_keys = st.text(min_size=1, max_size=12)
_values = st.recursive(
    _toml_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_keys, inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=150, deadline=None)
@given(doc=st.dictionaries(_keys, _values, max_size=6))
def test_dump_scenario_writes_toml_that_reads_back(doc: dict[str, Any]) -> None:
    assert tomllib.loads(dump_scenario(doc)) == doc


def test_dump_scenario_takes_numpy_and_drops_none() -> None:
    doc = {"a": np.float64(1.5), "b": np.arange(3), "c": None, "t": {"x": np.bool_(True)}}
    assert tomllib.loads(dump_scenario(doc)) == {"a": 1.5, "b": [0, 1, 2], "t": {"x": True}}


def test_mission_document_round_trip_of_shipped_scenarios() -> None:
    for path in sorted(SCENARIOS.glob("*.toml")):
        m = parse_scenario(path.read_text(), path.name)
        again = mission_from_document(
            tomllib.loads(dump_scenario(copy.deepcopy(mission_to_document(m)))), path.name)
        assert again == m


# ---------------------------------------------------------------------------------------------
# Local frame accuracy


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1),
       lat=st.floats(-70.0, 70.0), lon=st.floats(-179.0, 179.0))
def test_frame_round_trip_is_better_than_a_centimetre(seed: int, lat: float, lon: float) -> None:
    doc = random_scenario(np.random.default_rng(seed), 2, 3, origin=GeoPoint(lat, lon, 10.0))
    m = parse_scenario(dump_scenario(doc))
    rng = np.random.default_rng(seed)
    field = Polygon(m.field_ne)
    minx, miny, maxx, maxy = field.bounds
    ne = rng.uniform([minx, miny], [maxx, maxy], size=(200, 2))
    geo = m.frame.to_geo(ne)
    back = m.frame.to_local(geo[:, 0], geo[:, 1])
    assert np.max(np.hypot(*(back - ne).T)) < 0.01
    # Distances from home are true geodesic distances (azimuthal equidistant frame).
    _, _, dist = GEOD.inv(np.full(len(geo), m.home.lon), np.full(len(geo), m.home.lat),
                          geo[:, 1], geo[:, 0])
    assert np.max(np.abs(np.hypot(*ne.T) - dist)) < 0.01
    # And every stored local position is the frame's image of the stored lat/lon.
    for t in m.targets:
        p = m.frame.point(t.position)
        assert math.dist(p, t.position_ne) < 0.01
        lat2, lon2 = m.frame.to_geo(t.position_ne)
        _, _, err = GEOD.inv(t.position.lon, t.position.lat, lon2, lat2)
        assert err < 0.01


# ---------------------------------------------------------------------------------------------
# Other entry points


def test_every_numeric_key_has_a_documented_range() -> None:
    """docs/scenario-format.md's Bounds table is ecops.limits.SCENARIO_RANGES, row for row."""
    from ecops.limits import SCENARIO_RANGES

    doc = (ROOT / "docs" / "scenario-format.md").read_text()
    bounds = doc.split("## Bounds", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in bounds.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = cells[1].strip("`")
    assert rows == {k: r.text() for k, r in SCENARIO_RANGES.items()}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(reward=st.floats(0.0, 1e12), speed=st.floats(0.0, 1e6), angle=st.floats(0.0, 6.3),
       w0=st.floats(0.0, 1e6), w1=st.floats(0.0, 1e6))
def test_a_target_the_parser_accepts_is_a_task_the_market_accepts(
    reward: float, speed: float, angle: float, w0: float, w1: float
) -> None:
    """The scenario's bounds are the wire's: `spec_of` never refuses a target the parser took
    (a reward of 2e9 used to pass the parser and crash `groundstation plan` in `TaskSpec`)."""
    from ecops.market.tasks import spec_of

    m = _load("paper-fig11")
    table = {"id": "t9", "lat": m.targets[2].position.lat, "lon": m.targets[2].position.lon,
             "reward": reward, "window_s": [min(w0, w1), max(w0, w1)],
             "velocity_mps": [speed * math.cos(angle), speed * math.sin(angle)]}
    try:
        target = target_from_document(m, table)
    except ScenarioError:
        return  # refused by the parser: nothing reaches the market
    spec = spec_of(target)
    assert spec.reward == reward


def test_integers_beyond_64_bits_are_refused_not_overflowed() -> None:
    """TOML integers are 64-bit: 10^400 (Python takes it, float() overflows) is an error."""
    text = SPEC_EXAMPLE.read_text().replace("reward = 100.0", "reward = 1" + "0" * 400)
    with pytest.raises(ScenarioError, match=r"targets\[0\]\.reward = .*64-bit"):
        parse_scenario(text, "big.toml")
    doc = base_doc()
    doc["targets"][0]["reward"] = 10**400
    with pytest.raises(ScenarioError, match="64-bit"):
        mission_from_document(doc, "big.toml")


def test_bytes_input_utf8_bom_and_bad_encoding() -> None:
    raw = SPEC_EXAMPLE.read_bytes()
    assert parse_scenario(raw, "a.toml") == parse_scenario(raw.decode(), "a.toml")
    assert parse_scenario(b"\xef\xbb\xbf" + raw, "a.toml").name == "paper-fig11"
    with pytest.raises(ScenarioError, match=r"^b\.toml: not UTF-8 text \(byte 8\)"):
        parse_scenario(b'name = "\xff"\n', "b.toml")


def test_too_many_vehicles() -> None:
    doc = base_doc()
    doc["vehicles"] = [
        {**doc["vehicles"][0], "id": f"uav{i}"} for i in range(251)
    ]
    with pytest.raises(ScenarioError, match="at most 250 vehicles"):
        mission_from_document(doc)


def test_pop_up_target_added_at_run_time_is_checked_against_the_world() -> None:
    m = _load("paper-fig11")
    t3 = m.target("t3")
    new = target_from_document(
        m, {"id": "t9", "lat": t3.position.lat, "lon": t3.position.lon - 0.002,
            "reward": 80.0, "appears_at_s": 95.0})
    assert new.id == "t9" and new.is_popup and new.reward == 80.0
    assert math.dist(new.position_ne, m.frame.point(new.position)) < 1e-6
    z = m.no_fly[0]
    inside = np.mean([[p.lat, p.lon] for p in z.polygon], axis=0)
    cases: list[tuple[dict[str, Any], str, str]] = [
        ({"id": "t1", "lat": t3.position.lat, "lon": t3.position.lon, "reward": 1.0},
         "target.id", "duplicate target id"),
        ({"id": "t9", "lat": float(inside[0]), "lon": float(inside[1]), "reward": 1.0},
         "target", "inside no-fly area 'o1'"),
        ({"id": "t9", "lat": 38.0, "lon": -92.14, "reward": 1.0}, "target", "outside the field"),
        ({"id": "t9", "lat": t3.position.lat, "lon": t3.position.lon}, "target.reward",
         "missing"),
        ({"id": "t9", "lat": t3.position.lat, "lon": t3.position.lon, "reward": 1.0,
          "colour": "red"}, "target.colour", "unknown key"),
    ]
    for table, key, problem in cases:
        with pytest.raises(ScenarioError) as info:
            target_from_document(m, table, "target add")
        assert info.value.key == key and problem in info.value.problem, str(info.value)
        assert str(info.value).startswith(f"target add: {key} = ")


WARNING_CASES: list[tuple[str, dict[str, Any], str]] = [
    ("short endurance", edit(vehicles_0_endurance_s=600.0), "vehicle 'uav1': endurance_s = 600"),
    ("holding circles overlap", edit(vehicles_1_start={"lat": 37.7412, "lon": -92.1384,
                                                       "alt_m": 110.0}),
     "'uav1' and 'uav2' hold"),
    ("target near no-fly", edit(targets_1_lat=37.7416, targets_1_lon=-92.1415),
     "target 't2' is 44 m from no-fly area 'o1'"),
    ("target in threat", edit(targets_1_lat=37.7461, targets_1_lon=-92.1331),
     "target 't2' lies inside threat 'o2'"),
    ("window closes too early", edit(targets_1_window_s=[0.0, 10.0]),
     "target 't2': its window closes at 10 s"),
    ("time limit short", edit(time_limit_s=61.0, targets_0_appears_at_s=DEL),
     "time_limit_s = 61 is probably too short"),
    ("event past the end", edit(events_0_at_s=890.0), "events[0] (link_dropout) lasts past"),
    ("holding low", edit(vehicles_1_start__alt_m=20.0), "'uav2' holds only 20 m above home"),
]


def test_clean_scenarios_have_no_warnings() -> None:
    assert scenario_warnings(parse_doc(base_doc())) == ()
    for path in sorted(SCENARIOS.glob("*.toml")):
        assert scenario_warnings(parse_scenario(path.read_text(), path.name)) == ()
    for seed in range(20):
        doc = random_scenario(np.random.default_rng(seed), 1 + seed % 4, 1 + seed % 8,
                              seed % 5, seed % 4, windows=seed % 2 == 0, events=["partition"])
        assert scenario_warnings(parse_scenario(dump_scenario(doc))) == (), seed


@pytest.mark.parametrize(("doc", "fragment"), [c[1:] for c in WARNING_CASES],
                         ids=[c[0] for c in WARNING_CASES])
def test_warnings(doc: dict[str, Any], fragment: str) -> None:
    warnings = scenario_warnings(parse_doc(doc, "w.toml"))
    assert any(fragment in w for w in warnings), warnings
    assert all(w.startswith("w.toml: ") and "\n" not in w for w in warnings)
