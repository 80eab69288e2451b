"""Hypothesis strategies for fuzzing the market codec: valid messages of every type built from
the dataclasses' own field types (so a new message or field is fuzzed without edits), and
arbitrary msgpack values for hostile payloads.

`FUZZ_EXAMPLES` (env `ECOPS_FUZZ_EXAMPLES`, default 100) sets each property's example budget:
a few seconds in `make test`; `ECOPS_FUZZ_EXAMPLES=20000 pytest tests/unit/test_fuzz_codec.py`
is the long run.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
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
