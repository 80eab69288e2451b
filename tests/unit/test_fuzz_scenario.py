"""Fuzzing the scenario loader (issue 8, malformed input): random text, random bytes, mutated
lines of the real scenario files and mutated documents either load or raise `ScenarioError`
(one line naming source and key) — never another exception.

`ECOPS_FUZZ_EXAMPLES` raises the budget (see tests/unit/fuzz_strategies.py).
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecops.mission import Mission
from ecops.scenario import ScenarioError, mission_from_document, parse_scenario
from tests.unit.fuzz_strategies import FUZZ_EXAMPLES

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


# TOML fragments a hand edit or a hostile file might put in place of a value.
TOKENS = ["0", "-1", "1e400", "-1e400", "nan", "inf", "-inf", "1e-320", "9" * 40, "true",
          '""', '"x"', "[]", "[[]]", "{}", "[1, 2]", '["a", "a"]', "{ lat = 1 }", "1979-05-27",
          "07:32:00", "0x10", '"\\u0000"', '"' + "y" * 300 + '"', "[[0, 0], [0, 0], [0, 0]]",
          "-0.0", "+90.0000001", "180.0000001", "[37.74, -92.14]"]


@st.composite
def mutated_text(draw: st.DrawFn) -> str:
    lines = draw(st.sampled_from(TEXTS)).splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["value", "delete", "duplicate", "truncate", "junk", "swap"]))
        line = lines[i]
        if op == "value" and "=" in line:
            key = line.split("=", 1)[0]
            lines[i] = f"{key}= {draw(st.sampled_from(TOKENS) | st.text(max_size=12))}"
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, line)
        elif op == "truncate":
            lines[i] = line[: draw(st.integers(0, len(line)))]
        elif op == "junk":
            lines.insert(i, draw(st.text(max_size=30)))
        elif op == "swap" and len(lines) > 1:
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        if not lines:
            break
    return "\n".join(lines)


@FUZZ
@given(mutated_text())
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


# Keys without control characters: those are test_control_characters_in_keys' business.
keys = st.text(alphabet=st.characters(blacklist_categories=("Cc", "Cs")), min_size=1, max_size=8)

toml_values: st.SearchStrategy[Any] = st.recursive(
    st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=20)
    | st.sampled_from([0, -1, 1.0, -90.0, 200.0, math.nan, math.inf, "", "uav1", "t1"]),
    lambda inner: st.lists(inner, max_size=5)
    | st.dictionaries(st.sampled_from(["lat", "lon", "alt_m", "id", "x", "polygon",
                                       "radius_m", "at_s", "kind"]) | keys,
                      inner, max_size=5),
    max_leaves=20,
)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def mutated_document(draw: st.DrawFn) -> dict[str, Any]:
    doc = copy.deepcopy(draw(st.sampled_from(DOCS)))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent: Any = doc
        for step in path[:-1]:
            parent = parent[step]
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        last = path[-1]
        if op == "replace":
            parent[last] = draw(toml_values)
        elif op == "delete":
            del parent[last]
        elif isinstance(parent, dict):
            parent[draw(keys)] = draw(toml_values)
        else:
            parent.append(draw(toml_values))
    return doc


@FUZZ
@given(mutated_document())
def test_mutated_documents(doc: dict[str, Any]) -> None:
    loads_or_scenario_error(mission_from_document, doc, "fuzz.toml")
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return  # not expressible in TOML (e.g. a null): the loader never sees it from a file
    loads_or_scenario_error(parse_scenario, text, "fuzz.toml")


@pytest.mark.xfail(strict=True, reason="found by fuzzing, not fixed yet (ecops/scenario.py is "
                   "the scenario issue's): an unknown key with a newline gives a two-line error")
def test_control_characters_in_keys_still_give_a_one_line_error() -> None:
    text = TEXTS[0].replace("[home]", '[home]\n"\\n" = false', 1)
    assert tomllib.loads(text)["home"]["\n"] is False
    try:
        parse_scenario(text, "evil.toml")
    except ScenarioError as exc:
        assert "\n" not in str(exc), str(exc)
    else:
        raise AssertionError("an unknown key was accepted")
