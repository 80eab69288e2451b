"""Hypothesis strategies for fuzzing the market codec: valid messages of every type built from
the dataclasses' own field types (so a new message or field is fuzzed without edits), and
arbitrary msgpack values for hostile payloads.

`FUZZ_EXAMPLES` (env `ECOPS_FUZZ_EXAMPLES`, default 100) sets each property's example budget:
a few seconds in `make test`; `ECOPS_FUZZ_EXAMPLES=20000 pytest tests/unit/test_fuzz_codec.py`
is the long run.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import types
import typing
from collections.abc import Sequence
from typing import Any

from hypothesis import reject
from hypothesis import strategies as st
from msgspec import Meta

from ecops.market.messages import MESSAGE_TYPES, PROTOCOL_VERSION, Message

FUZZ_EXAMPLES = int(os.environ.get("ECOPS_FUZZ_EXAMPLES", "100"))

# Fields whose valid range is narrower than their type says (checked in __post_init__).
_FIELD_OVERRIDES: dict[str, st.SearchStrategy[Any]] = {
    "lat": st.floats(-90.0, 90.0),
    "lon": st.floats(-180.0, 180.0),
}

finite = st.floats(allow_nan=False, allow_infinity=False)


def _meta(extras: tuple[Any, ...]) -> Meta | None:
    return next((m for m in extras if isinstance(m, Meta)), None)


def for_type(tp: Any, name: str = "",
             floats: st.SearchStrategy[float] = finite) -> st.SearchStrategy[Any]:
    """A strategy of valid values of annotation `tp` (the subset the messages use)."""
    if name in _FIELD_OVERRIDES:
        return _FIELD_OVERRIDES[name]
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *extras = typing.get_args(tp)
        meta = _meta(tuple(extras))
        if base is str:
            lo = (meta.min_length or 0) if meta else 0
            hi = (meta.max_length or 80) if meta else 80
            return st.text(min_size=lo, max_size=min(hi, 80))
        if base is int:
            lo = meta.ge if meta and meta.ge is not None else -(2**63)
            hi = meta.le if meta and meta.le is not None else 2**63 - 1
            return st.integers(int(lo), int(hi))  # type: ignore[arg-type]
        return for_type(base, name, floats)
    if origin is typing.Literal:
        return st.sampled_from(typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return st.one_of([for_type(a, name, floats) for a in typing.get_args(tp)])
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            # Distinct elements: id lists must be, and nothing is lost for the others.
            return st.lists(for_type(args[0], name, floats), max_size=4,
                            unique_by=repr).map(tuple)
        return st.tuples(*[for_type(a, name, floats) for a in args])
    if tp is type(None):
        return st.none()
    if tp is bool:
        return st.booleans()
    if tp is float:
        return floats
    if tp is int:
        return st.integers(-(2**63), 2**63 - 1)
    if tp is str:
        return st.text(max_size=80)
    if tp is bytes:
        return st.binary(max_size=80)
    if dataclasses.is_dataclass(tp):
        return instances(tp, floats)
    raise TypeError(f"no fuzz strategy for {tp!r} ({name})")


@st.composite
def _instance(draw: st.DrawFn, cls: Any, floats: st.SearchStrategy[float]) -> Any:
    hints = typing.get_type_hints(cls, include_extras=True)
    kwargs = {f.name: draw(for_type(hints[f.name], f.name, floats))
              for f in dataclasses.fields(cls)}
    if "version" in kwargs:
        kwargs["version"] = PROTOCOL_VERSION  # fixed by the protocol, not a free field
    try:
        return cls(**kwargs)
    except ValueError:
        # A cross-field rule of __post_init__ (e.g. an empty trade item): not a valid message.
        reject()


def instances(cls: Any, floats: st.SearchStrategy[float] = finite) -> st.SearchStrategy[Any]:
    return _instance(cls, floats)


def valid_messages(floats: st.SearchStrategy[float] = finite) -> st.SearchStrategy[Message]:
    """Any message the codec accepts; `floats` narrows every float field (not lat/lon)."""
    return st.one_of([instances(cls, floats) for cls in MESSAGE_TYPES.values()])


# Any msgpack-encodable value: what a hostile peer can put on the wire in a few bytes.
msgpack_values: st.SearchStrategy[Any] = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
    | st.floats() | st.text(max_size=40) | st.binary(max_size=40),
    lambda inner: st.lists(inner, max_size=6)
    | st.dictionaries(st.text(max_size=12) | st.integers(-5, 5), inner, max_size=6),
    max_leaves=25,
)


# --- TOML files (scenario, companion config) ---------------------------------------------

# Values that escaped tomllib's own errors, or the loaders' checks after it (issue 13):
# nesting deep enough for a RecursionError, an integer too long for int(), integers beyond
# TOML's 64 bits (float() overflows), numbers past every bound of ecops.limits.
HOSTILE_TOML_VALUES = [
    "[" * 3000 + "]" * 3000, "{a = " * 3000 + "1" + " }" * 3000, "[" * 40 + "]" * 40,
    "1" * 4301, "0x" + "f" * 4000, "1" + "0" * 400, "-1" + "0" * 400, "0b1" + "0" * 1100,
    "9223372036854775808", "1" + "0" * 400 + ".0", "1e308", "-1e308", "2e9", "1e-300",
    "[1e5, 0]", "[0, 1e308]", "1979-02-30",
]

# TOML fragments a hand edit or a hostile file might put in place of a value.
TOKENS = ["0", "-1", "1e400", "-1e400", "nan", "inf", "-inf", "1e-320", "9" * 40, "true",
          '""', '"x"', "[]", "[[]]", "{}", "[1, 2]", '["a", "a"]', "{ lat = 1 }", "1979-05-27",
          "07:32:00", "0x10", '"\\u0000"', '"' + "y" * 300 + '"', "[[0, 0], [0, 0], [0, 0]]",
          "-0.0", "+90.0000001", "180.0000001", "[37.74, -92.14]", *HOSTILE_TOML_VALUES]


@st.composite
def mutated_toml(draw: st.DrawFn, texts: Sequence[str]) -> str:
    """One of `texts` with 1-3 line edits: a value replaced, a line deleted, duplicated,
    truncated or swapped, junk inserted."""
    lines = draw(st.sampled_from(list(texts))).splitlines()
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


# Keys without control characters (the scenario loader echoes them; see its strict xfail).
keys = st.text(alphabet=st.characters(blacklist_categories=("Cc", "Cs")), min_size=1, max_size=8)

def deep_list(n: int) -> list[Any]:
    """`[[[...]]]`, `n` deep (built without recursion)."""
    out: list[Any] = []
    for _ in range(n):
        out = [out]
    return out


toml_values: st.SearchStrategy[Any] = st.recursive(
    st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=20)
    | st.integers() | st.integers(2**63, 2**1100)
    | st.sampled_from([0, -1, 1.0, -90.0, 200.0, math.nan, math.inf, "", "uav1", "t1", 2e9,
                       1e308, -1e308, 1e-300, 10**400, [1e5, 0.0], [0.0, 1e308], deep_list(40)])
    # a fresh copy each draw: mutated_document edits values in place, and a shared list
    # grew across examples (even into itself) until _paths hit the recursion limit
    .map(copy.deepcopy),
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
def mutated_document(draw: st.DrawFn, docs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One of `docs` (decoded TOML) with 1-3 edits: a value replaced, a key deleted or added."""
    doc = copy.deepcopy(draw(st.sampled_from(list(docs))))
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


# --- JSON payloads of the team's key space (commands, answers, states, plans, events) ------

json_values: st.SearchStrategy[Any] = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=20)
    | st.sampled_from(["x", "", "uav1", "t1", "status", "activate", -1, 1e308, 2**64]),
    lambda inner: st.lists(inner, max_size=5)
    | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=20,
)

# What a daemon answers and publishes (docs/companion.md), one of each, for mutation.
SAMPLE_STATE: dict[str, Any] = {
    "vehicle": "uav1", "team": "alpha", "t": 12.5, "clock_s": 40.2, "mission": "paper-fig11",
    "active": True, "link": "up", "autopilot": "ardupilot", "lat": 37.741, "lon": -92.139,
    "alt_m": 100.0, "ground_speed_mps": 18.0, "heading_deg": 90.0, "mode": "auto",
    "armed": True, "mission_item": 1, "battery_percent": 97.0, "tasks": ["t1", "t2"],
    "visited": [], "coordinator": "uav1", "is_coordinator": True, "epoch": 1,
    "peers": ["uav2"], "roster": ["uav1", "uav2"], "current_waypoint": 3, "uploads": 4,
    "sensor": {"reports": 0, "rejected": 0}, "upload_retries": 0,
    "plan": {"order": ["t1", "t2"], "J": 180.2, "feasible": True, "committed": ["t1"]},
    "planning": {"ticks": 10, "generations": 40, "cpu_s": 0.5, "last_tick_ms": 30.0},
    "incarnation": 2, "auth": "0123456789ab",
    "rejected": {"total": 1, "by_reason": {"unsigned": 1}, "by_channel": {"cmd": 1}},
}
SAMPLE_PLAN: dict[str, Any] = {
    "vehicle": "uav1", "t": 12.5, "phase": "online",
    "waypoints": [[37.741, -92.139], [37.742, -92.138]], "times_s": [12.0, 20.0],
    "current": 1, "marks_s": [20.0], "order": ["t1"], "J": 100.0, "feasible": True}
SAMPLE_EVENT: dict[str, Any] = {"t": 30.0, "kind": "visited", "vehicle": "uav1",
                                "target": "t1"}
SAMPLE_ANSWERS: list[dict[str, Any]] = [
    {"vehicle": "uav1", "cmd": "status", "ok": True, "state": SAMPLE_STATE},
    {"vehicle": "uav1", "cmd": "activate", "ok": True, "t": 0.0},
    {"vehicle": "uav1", "ok": False, "error": "refused: unsigned: ..."},
]
SAMPLE_COMMANDS: list[dict[str, Any]] = [
    {"cmd": "status"}, {"cmd": "ping"}, {"cmd": "activate"},
    {"cmd": "mission_load", "scenario": 'name = "x"\n'},
    {"cmd": "target_add", "id": "t9", "lat": 37.75, "lon": -92.14, "reward": 50.0,
     "window_s": [0.0, 100.0], "velocity_mps": [0.0, 1.0]},
]

DEPTHS = [10, 999, 1_000, 1_001, 5_000, 60_000]


def _mutated(draw: st.DrawFn, doc: dict[str, Any]) -> Any:
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        path = draw(st.sampled_from(paths)) if paths else ()
        parent: Any = doc
        for step in path[:-1]:
            parent = parent[step]
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if not path or op == "add":
            target = parent if isinstance(parent, dict) else doc
            target[draw(st.text(max_size=10))] = draw(json_values)
        elif op == "replace":
            parent[path[-1]] = draw(json_values)
        else:
            del parent[path[-1]]
    return doc


@st.composite
def hostile_json(draw: st.DrawFn, samples: Sequence[dict[str, Any]]) -> bytes:
    """Bytes a stranger (or a member's bug) may send where one of `samples` is expected: one
    of them mutated (a field of the wrong type, missing, added), any JSON value, nesting at
    and past the decoders' depth bound (bare or under an unknown key), a sample cut short or
    spliced with junk, padding around the size limits, random bytes."""
    import json

    kind = draw(st.sampled_from(["mutated", "mutated", "value", "deep", "cut", "junk",
                                 "padded"]))
    sample = draw(st.sampled_from(list(samples)))
    if kind == "mutated":
        return json.dumps(_mutated(draw, sample)).encode()
    if kind == "value":
        return json.dumps(draw(json_values)).encode()
    if kind == "deep":
        n = draw(st.sampled_from(DEPTHS))
        opener = draw(st.sampled_from([b"[", b'{"a":', b'{"vehicle":"uav1","x":']))
        closer = {b"[": b"]", b'{"a":': b"}"}.get(opener, b"}")
        body = opener * n if opener != b'{"vehicle":"uav1","x":' else opener + b"[" * n
        return body + (draw(st.sampled_from([b"", closer * n])))
    good = json.dumps(sample).encode()
    if kind == "cut":
        cut = draw(st.integers(0, len(good)))
        return good[:cut] + draw(st.binary(max_size=8))
    if kind == "padded":
        size = draw(st.sampled_from([1_000, 65_000, 66_560, 70_000, 1_100_000]))
        return good[:-1] + b', "pad": "' + b"x" * size + b'"}'
    return draw(st.binary(max_size=200))
