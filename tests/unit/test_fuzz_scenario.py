"""Fuzzing the scenario loader (issue 8, malformed input): random text, random bytes, mutated
lines of the real scenario files and mutated documents either load or raise `ScenarioError`
(one line naming source and key) — never another exception.

`ECOPS_FUZZ_EXAMPLES` raises the budget (see tests/unit/fuzz_strategies.py).
"""

from __future__ import annotations

import copy
import itertools
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecops.mission import Mission
from ecops.scenario import ScenarioError, mission_from_document, parse_scenario
from tests.unit.fuzz_strategies import (
    FUZZ_EXAMPLES,
    HOSTILE_TOML_VALUES,
    deep_list,
    mutated_document,
    mutated_toml,
)

ROOT = Path(__file__).resolve().parents[2]
FILES = sorted([*ROOT.glob("scenarios/*.toml"), ROOT / "tests/unit/data/spec-5.2-example.toml"])
TEXTS = [p.read_text() for p in FILES]
DOCS = [tomllib.loads(t) for t in TEXTS]

FUZZ = settings(max_examples=max(30, FUZZ_EXAMPLES // 2), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def loads_or_scenario_error(call: Any, *args: Any) -> str:
    try:
        mission = call(*args)
    except ScenarioError as exc:
        text = str(exc)
        assert "\n" not in text and text, repr(text)  # one line, never empty
        assert "Traceback" not in text
        return "rejected"
    except Exception as exc:  # the finding this harness exists for
        raise AssertionError(f"{call.__name__} raised {type(exc).__name__}: {exc!r}") from exc
    assert isinstance(mission, Mission)
    return "ok"


def test_the_seed_files_load() -> None:
    for text, path in zip(TEXTS, FILES, strict=True):
        assert loads_or_scenario_error(parse_scenario, text, str(path)) == "ok"


@FUZZ
@given(mutated_toml(TEXTS))
def test_mutated_scenario_files(text: str) -> None:
    loads_or_scenario_error(parse_scenario, text, "fuzz.toml")


@FUZZ
@given(st.text(max_size=400))
def test_random_text(text: str) -> None:
    assert loads_or_scenario_error(parse_scenario, text, "fuzz.toml") == "rejected"


@FUZZ
@given(st.binary(max_size=400), st.sampled_from(TEXTS))
def test_random_bytes_and_encodings(junk: bytes, text: str) -> None:
    loads_or_scenario_error(parse_scenario, junk, "fuzz.toml")
    raw = text.encode()
    cut = len(junk) % (len(raw) + 1)
    loads_or_scenario_error(parse_scenario, raw[:cut] + junk + raw[cut:], "fuzz.toml")
    loads_or_scenario_error(parse_scenario, text.encode("utf-16"), "fuzz.toml")


@FUZZ
@given(mutated_document(DOCS))
def test_mutated_documents(doc: dict[str, Any]) -> None:
    loads_or_scenario_error(mission_from_document, doc, "fuzz.toml")
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return  # not expressible in TOML (e.g. a null): the loader never sees it from a file
    loads_or_scenario_error(parse_scenario, text, "fuzz.toml")


def test_control_characters_in_keys_still_give_a_one_line_error() -> None:
    text = TEXTS[0].replace("[home]", '[home]\n"\\n" = false', 1)
    assert tomllib.loads(text)["home"]["\n"] is False
    try:
        parse_scenario(text, "evil.toml")
    except ScenarioError as exc:
        assert "\n" not in str(exc), str(exc)
    else:
        raise AssertionError("an unknown key was accepted")


@pytest.mark.parametrize("value", HOSTILE_TOML_VALUES, ids=range(len(HOSTILE_TOML_VALUES)))
def test_hostile_values_in_every_key_of_a_seed_file(value: str) -> None:
    """Each hostile value in place of every `key = value` line of a seed file: one-line
    errors, never RecursionError, ValueError or OverflowError (each did escape before)."""
    lines = TEXTS[0].splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            key = line.split("=", 1)[0]
            text = "\n".join([*lines[:i], f"{key}= {value}", *lines[i + 1:]])
            loads_or_scenario_error(parse_scenario, text, "fuzz.toml")
            loads_or_scenario_error(parse_scenario, text.encode(), "fuzz.toml")


def test_deep_documents_and_huge_integers_from_callers() -> None:
    """A decoded document from elsewhere (not from a file) gets the file's bounds too."""
    for value in (deep_list(3000), deep_list(40), 10**400, -(2**63) - 1, 2**5000):
        for key in ("description", "reward"):
            doc = copy.deepcopy(DOCS[0]) if key == "description" else tomllib.loads(TEXTS[0])
            if key == "description":
                doc["description"] = value
            else:
                doc["targets"][0]["reward"] = value
            assert loads_or_scenario_error(mission_from_document, doc, "doc") == "rejected"


def test_oversized_text_is_refused_before_decoding() -> None:
    from ecops.limits import MAX_SCENARIO_BYTES

    pad = "#" * MAX_SCENARIO_BYTES + "\n"
    for text in (TEXTS[0] + pad, (TEXTS[0] + pad).encode()):
        with pytest.raises(ScenarioError, match=r"^big\.toml: .*1 MiB"):
            parse_scenario(text, "big.toml")
    assert loads_or_scenario_error(parse_scenario, TEXTS[0] + "#" * 1000, "ok.toml") == "ok"
_SAFETY_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
    st.booleans(), st.text(max_size=5), st.lists(st.floats(0, 100), max_size=2),
    st.sampled_from([1e-9, 0.5, 30.0, 100.0, 399.0, 400.0, 1000.0, 10_000.0, 10_001.0]),
)


@FUZZ
@given(st.sampled_from(DOCS),
       st.dictionaries(st.sampled_from(["min_horizontal_separation_m",
                                        "min_vertical_separation_m", "min_height_m",
                                        "max_height_m", "min_horizontal_separation"]),
                       _SAFETY_VALUES, max_size=5),
       st.lists(st.floats(0.5, 5000.0), max_size=6))
def test_safety_tables_and_vehicle_heights(doc: dict[str, Any], safety: dict[str, Any],
                                           heights: list[float]) -> None:
    """`[safety]` with any values, over vehicles at any heights: loads, with layers pairwise
    `min_vertical_separation_m` apart inside the limits, or one line."""
    doc = {**doc, "safety": safety, "vehicles": [dict(v) for v in doc["vehicles"]]}
    for v, h in zip(doc["vehicles"], heights, strict=False):
        v["start"] = {**v["start"], "alt_m": doc["home"].get("alt_m", 0.0) + h}
    try:
        mission = mission_from_document(doc, "fuzz.toml")
    except ScenarioError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("fuzz.toml: "), str(exc)
        return
    hs = sorted(mission.layers_m)
    assert len(hs) == len(mission.vehicles)
    v_m = mission.safety.min_vertical_m
    assert all(b - a >= v_m * (1 - 1e-9) for a, b in itertools.pairwise(hs)), hs
    assert all(mission.min_height_m - 1e-6 <= h <= mission.max_height_m + 1e-6 for h in hs)
