"""The market codec: every message survives a round trip; anything else is a CodecError."""

from __future__ import annotations

import contextlib
import dataclasses

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecops.market.codec import MAX_PAYLOAD_BYTES, CodecError, decode, encode
from ecops.market.messages import MESSAGE_TYPES, PROTOCOL_VERSION, SellBid, TaskSpec
from tests.unit.market_samples import SPEC, samples


def test_every_message_type_has_a_sample() -> None:
    assert {type(m).__name__ for m in samples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg: object) -> None:
    data = encode(msg)  # type: ignore[arg-type]
    assert isinstance(data, bytes) and len(data) < 1024
    assert decode(data) == msg


def _raw(version: object, name: object, body: object) -> bytes:
    return msgspec.msgpack.encode((version, name, body))


def test_unknown_version_is_rejected() -> None:
    msg = samples()[0]
    body = msgspec.to_builtins(msg)
    with pytest.raises(CodecError, match="version"):
        decode(_raw(PROTOCOL_VERSION + 1, type(msg).__name__, body))
    body["version"] = PROTOCOL_VERSION + 1
    with pytest.raises(CodecError):  # envelope and body disagree
        decode(_raw(PROTOCOL_VERSION, type(msg).__name__, body))


def test_unknown_type_is_rejected() -> None:
    with pytest.raises(CodecError, match="unknown message type"):
        decode(_raw(PROTOCOL_VERSION, "LaunchMissiles", {}))


def test_oversized_payload_is_rejected_both_ways() -> None:
    with pytest.raises(CodecError, match="limit"):
        decode(b"\x00" * (MAX_PAYLOAD_BYTES + 1))
    many = tuple(dataclasses.replace(SPEC, id=f"t{i}") for i in range(2000))
    from ecops.market.messages import LoadMission

    big = LoadMission(
        version=1, sender="gs", epoch=0, round=0, phase="operator", name="x", tasks=many
    )
    with pytest.raises(CodecError, match="limit"):
        encode(big)


@pytest.mark.parametrize(
    "patch",
    [
        {"reserve": float("nan")},
        {"reserve": "cheap"},
        {"task_ids": ["t1", "t1"]},
        {"sender": ""},
        {"sender": "x" * 65},
        {"epoch": -1},
        {"phase": "lunch"},
        {"round": 2**60},
    ],
)
def test_bad_field_values_are_rejected(patch: dict[str, object]) -> None:
    body = msgspec.to_builtins(
        SellBid(
            version=1, sender="uav1", epoch=1, round=1, phase="sell", task_ids=("t1",), reserve=1.0
        )
    )
    body.update(patch)
    with pytest.raises(CodecError):
        decode(_raw(PROTOCOL_VERSION, "SellBid", body))


def test_missing_field_and_bad_spec_are_rejected() -> None:
    body = msgspec.to_builtins(SPEC)
    body["lat"] = 123.0
    with pytest.raises(CodecError):
        decode(_raw(PROTOCOL_VERSION, "TaskSpec", body))  # not a message type either
    bid = {"version": 1, "sender": "uav1", "epoch": 1, "round": 1, "phase": "sell"}
    with pytest.raises(CodecError):
        decode(_raw(PROTOCOL_VERSION, "SellBid", bid))
    assert TaskSpec  # the spec type itself is only a part of messages


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_random_bytes_only_ever_raise_codec_error(data: bytes) -> None:
    with contextlib.suppress(CodecError):
        decode(data)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_corrupted_messages_only_ever_raise_codec_error(data: st.DataObject) -> None:
    msg = data.draw(st.sampled_from(samples()))
    raw = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(raw)))
    try:
        out = decode(bytes(raw[:cut]))
    except CodecError:
        return
    assert type(out).__name__ in MESSAGE_TYPES  # a corruption that still parses is a valid message
