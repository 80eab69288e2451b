"""`[safety]` in the scenario (issue 21): the separation standard, the altitude limits and the
altitude layers every consumer of the file computes identically."""

from __future__ import annotations

import copy
import itertools
import math
import pickle
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecops.scenario import (
    ScenarioError,
    dump_scenario,
    layer_notes,
    mission_to_document,
    parse_scenario,
    scenario_warnings,
)
from ecops.separation import LayerAssignment, SeparationStandard, assign_layers
from tests.unit.test_scenario import base_doc


def parse(doc: dict[str, Any], source: str = "case.toml") -> Any:
    return parse_scenario(dump_scenario(doc), source)


def with_heights(*heights_m: float, **safety: Any) -> dict[str, Any]:
    """base_doc() with one vehicle per height (home.alt_m = 0) near uav1's start, and
    `[safety]`."""
    doc = base_doc()
    proto = doc["vehicles"][0]
    doc["vehicles"] = []
    for i, h in enumerate(heights_m):
        v = copy.deepcopy(proto)
        v["id"] = f"uav{i + 1}"
        v["start"]["lat"] += 0.0002 * i
        v["start"]["alt_m"] = h
        doc["vehicles"].append(v)
    if safety:
        doc["safety"] = safety
    return doc


def test_defaults_keep_separated_heights_and_give_the_standard() -> None:
    m = parse(base_doc())  # uav1 at 100 m, uav2 at 130 m
    assert m.safety == SeparationStandard(100.0, 30.0)
    assert (m.min_height_m, m.max_height_m) == (30.0, 400.0)
    assert m.layers_m == (100.0, 130.0)
    assert [m.layer_height_m(v.id) for v in m.vehicles] == [100.0, 130.0]
    assert layer_notes(m) == ()


def test_same_heights_get_layers_and_a_note_each() -> None:
    m = parse(with_heights(100.0, 100.0, 100.0), "same.toml")
    assert m.layers_m == (70.0, 100.0, 130.0)
    notes = layer_notes(m)
    assert len(notes) == 2 and all(n.startswith("same.toml: vehicle ") for n in notes)
    assert "'uav1' holds, flies and returns at 70 m above home, not 100 m" in notes[0]
    assert "'uav3' holds, flies and returns at 130 m above home, not 100 m" in notes[1]
    assert all("\n" not in n for n in notes)


def test_keys_are_used() -> None:
    m = parse(with_heights(100.0, 100.0, min_vertical_separation_m=50.0,
                           min_horizontal_separation_m=250.0, min_height_m=60.0,
                           max_height_m=150.0))
    assert m.safety == SeparationStandard(250.0, 50.0)
    assert m.layers_m == (100.0, 150.0)
    low = parse(with_heights(10.0))
    assert low.layers_m == (30.0,)  # lifted to the floor, with a note
    assert "not 10 m" in layer_notes(low)[0]


def test_ceiling_defaults_to_the_highest_start_when_that_is_higher() -> None:
    m = parse(with_heights(500.0, 500.0))
    assert m.max_height_m == 500.0
    assert m.layers_m == (470.0, 500.0)


@pytest.mark.parametrize(("key", "value", "problem"), [
    ("min_horizontal_separation_m", 0.0, "must be > 0 m"),
    ("min_horizontal_separation_m", -5.0, "must be > 0 m"),
    ("min_horizontal_separation_m", 50_000.0, "at most 10000 m"),
    ("min_horizontal_separation_m", "100", "expected a number"),
    ("min_horizontal_separation_m", True, "expected a number"),
    ("min_vertical_separation_m", math.inf, "finite"),
    ("min_vertical_separation_m", math.nan, "finite"),
    ("min_vertical_separation_m", 2000.0, "at most 1000 m"),
    ("min_height_m", 0.0, "must be > 0 m above home"),
    ("min_height_m", [30.0], "expected a number"),
    ("max_height_m", 20_000.0, "not AMSL, not feet"),
    ("max_height_m", 20.0, "is below safety.min_height_m = 30 m"),
    ("min_separation_m", 30.0, "unknown key"),
])
def test_bad_values_are_one_line_naming_file_key_and_value(key: str, value: Any,
                                                           problem: str) -> None:
    with pytest.raises(ScenarioError) as info:
        parse(with_heights(100.0, 130.0, **{key: value}))
    line = str(info.value)
    assert "\n" not in line and line.startswith(f"case.toml: safety.{key} = "), line
    assert problem in line, line
    pickle.loads(pickle.dumps(info.value))


def test_safety_must_be_a_table() -> None:
    doc = with_heights(100.0)
    doc["safety"] = 30.0
    with pytest.raises(ScenarioError, match=r"^case.toml: safety = 30.0: expected a table"):
        parse(doc)


def test_infeasible_layers_are_one_line_naming_the_vehicles() -> None:
    with pytest.raises(ScenarioError) as info:
        parse(with_heights(100.0, 100.0, 100.0, max_height_m=80.0))
    line = str(info.value)
    assert "\n" not in line, line
    assert line.startswith("case.toml: safety.max_height_m = 80.0: cannot give 3 vehicles "
                           "(uav1, uav2, uav3) altitudes 30 m apart between 30 m and 80 m"), line
    assert "need 60 m of height, 50 m is available" in line
    # Without a ceiling given: 14 vehicles do not fit 30-400 m 30 m apart.
    with pytest.raises(ScenarioError) as info:
        parse(with_heights(*[100.0] * 14))
    assert str(info.value).startswith("case.toml: vehicles = '<14 vehicles>': cannot give 14")
    assert len(parse(with_heights(*[100.0] * 13)).layers_m) == 13


def test_overlap_warning_uses_the_standard() -> None:
    # 25 m apart in height used to pass the old 20 m rule; the standard's 30 m does not.
    doc = with_heights(100.0, 125.0)
    w = [x for x in scenario_warnings(parse(doc)) if "holding circles overlap" in x]
    assert len(w) == 1 and "within 30 m of height" in w[0], w
    assert "they hold at 100 m and 130 m above home instead" in w[0]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([40.0, 60.0, 80.0, 100.0, 110.0, 130.0, 250.0]),
                min_size=1, max_size=8),
       st.sampled_from([10.0, 30.0, 45.0]))
def test_layers_deterministic_separated_and_the_same_for_every_consumer(
        heights: list[float], v_m: float) -> None:
    doc = with_heights(*heights, min_vertical_separation_m=v_m)
    text = dump_scenario(doc)
    a = parse_scenario(text, "a.toml")
    b = parse_scenario(text, "b.toml")  # another daemon, fly, plan: same file, same layers
    assert a.layers_m == b.layers_m
    again = parse_scenario(dump_scenario(mission_to_document(a)), "a.toml")
    assert again == a and again.layers_m == a.layers_m
    la = assign_layers({v.id: v.start.alt_m for v in a.vehicles}, a.safety, 30.0, 400.0)
    assert isinstance(la, LayerAssignment) and la.heights_m == a.layers_m
    hs = sorted(a.layers_m)
    assert all(y - x >= v_m - 1e-9 for x, y in itertools.pairwise(hs))
    assert all(30.0 <= h <= 400.0 for h in hs)
