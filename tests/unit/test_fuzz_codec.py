"""Fuzzing the market codec (issue 8, hostile input): whatever bytes arrive, `decode` either
returns a well-formed message of a known type or raises `CodecError` — never another
exception; every valid message round-trips.

Two parts: a deterministic corpus (every truncation, byte corruption, wrong version, trailing
junk and oversize of one sample of each message type; well over 10 000 payloads, < 1 s), and
hypothesis properties whose budget `ECOPS_FUZZ_EXAMPLES` raises for a long run:

    ECOPS_FUZZ_EXAMPLES=20000 .venv/bin/python -m pytest tests/unit/test_fuzz_codec.py -q
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Iterator
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from ecops.market.codec import MAX_PAYLOAD_BYTES, CodecError, decode, encode
from ecops.market.messages import MESSAGE_TYPES, PROTOCOL_VERSION, Message
from tests.unit.fuzz_strategies import FUZZ_EXAMPLES, msgpack_values, valid_messages
from tests.unit.market_samples import samples

FUZZ = settings(max_examples=FUZZ_EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

WRONG_VERSIONS: list[Any] = [-1, 0, PROTOCOL_VERSION + 1, 255, 2**32, 2**64 - 1, -(2**63),
                             "1", 1.0, None, True, [1], {"v": 1}, b"\x01"]


def outcome(payload: Any) -> str:
    """'ok' (a valid message that round-trips) or 'rejected'; anything else fails the test."""
    try:
        msg = decode(payload)
    except CodecError:
        return "rejected"
    except Exception as exc:  # the finding this harness exists for
        raise AssertionError(f"decode raised {type(exc).__name__}: {exc!r} "
                             f"on {bytes(payload)[:80]!r}") from exc
    assert type(msg).__name__ in MESSAGE_TYPES and msg.version == PROTOCOL_VERSION
    assert decode(encode(msg)) == msg  # what was accepted is a well-formed message
    return "ok"


def envelope(version: Any, name: Any, body: Any) -> bytes:
    return msgspec.msgpack.encode([version, name, body])


def corpus() -> Iterator[tuple[str, bytes]]:
    for msg in samples():
        good = encode(msg)
        name = type(msg).__name__
        body = msgspec.to_builtins(msg)
        for cut in range(len(good)):
            yield "truncated", good[:cut]
        for i in range(len(good)):
            for value in (0x00, 0xFF, good[i] ^ 0x01, good[i] ^ 0x80, 0xC1):
                if value != good[i]:
                    yield "corrupted", good[:i] + bytes([value]) + good[i + 1:]
            yield "deleted", good[:i] + good[i + 1:]
            yield "duplicated", good[:i + 1] + good[i:]
        for v in WRONG_VERSIONS:
            yield "wrong-version", envelope(v, name, body)
            yield "wrong-version", envelope(PROTOCOL_VERSION, name, {**body, "version": v})
        for other in MESSAGE_TYPES:
            if other != name:
                yield "wrong-type", envelope(PROTOCOL_VERSION, other, body)
        required = {f.name for f in dataclasses.fields(msg) if f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING}
        for key in body:
            yield ("missing-field" if key in required else "missing-optional",
                   envelope(PROTOCOL_VERSION, name, {k: v for k, v in body.items() if k != key}))
            for junk in (None, -1, 2**64 - 1, 1e308, "", "x" * 70, [], {}, b"\x00", [None]):
                yield "bad-field", envelope(PROTOCOL_VERSION, name, {**body, key: junk})
        yield "extra-field", envelope(PROTOCOL_VERSION, name, {**body, "evil": 1})
        yield "trailing", good + b"\x00"
        yield "trailing", good + good
        yield "oversized", good + b"\x00" * (MAX_PAYLOAD_BYTES + 1 - len(good))
        yield "wrapper", memoryview(good).tobytes()
    yield "empty", b""
    yield "deep", b"\x91" * (MAX_PAYLOAD_BYTES - 1) + b"\xc0"
    yield "deep", envelope(PROTOCOL_VERSION, "SellBid", None)[:-1] + b"\x81\xa1a" * 16000 + b"\xc0"
    yield "deep", envelope(PROTOCOL_VERSION, "Heartbeat", None)[:-1] + b"\x91" * 60000 + b"\xc0"
    yield "huge-length", envelope(PROTOCOL_VERSION, "SellBid", None)[:-1] + b"\xdd\xff\xff\xff\xff"
    yield "huge-length", envelope(PROTOCOL_VERSION, "SellBid", None)[:-1] + b"\xdb\xff\xff\xff\xff"
    yield "huge-length", b"\xdc\xff\xff" + b"\x00" * 10


NEVER_VALID = {"truncated", "wrong-version", "missing-field", "trailing",
               "oversized", "empty", "deep", "huge-length"}


def test_deterministic_corpus_of_over_ten_thousand_payloads() -> None:
    kinds: Counter[str] = Counter()
    results: Counter[str] = Counter()
    for kind, payload in corpus():
        kinds[kind] += 1
        result = outcome(payload)
        results[result] += 1
        if kind in NEVER_VALID:
            assert result == "rejected", (kind, payload[:60])
    assert sum(kinds.values()) >= 10_000, kinds
    # Most corruptions must be caught; one in a string or number can still be a valid message.
    assert results["rejected"] > 0.75 * sum(kinds.values()), results


def test_unknown_fields_are_ignored_not_fatal() -> None:
    """A newer peer may add a field: msgspec ignores unknown keys, so it decodes (this pins
    the behaviour the corpus above allows for)."""
    msg = samples()[0]
    body = {**msgspec.to_builtins(msg), "evil": 1}
    assert decode(envelope(PROTOCOL_VERSION, type(msg).__name__, body)) == msg


def test_non_bytes_inputs_are_codec_errors() -> None:
    for value in (None, "text", 42, [b"x"], {"a": 1}):
        with pytest.raises(CodecError):
            decode(value)  # type: ignore[arg-type]
    assert outcome(bytearray(encode(samples()[0]))) == "ok"
    assert outcome(memoryview(encode(samples()[0]))) == "ok"


@FUZZ
@given(valid_messages())
def test_valid_messages_round_trip(msg: Message) -> None:
    try:
        data = encode(msg)
    except CodecError:
        assume(False)  # over the size limit: refused on the sending side, by design
        return
    assert decode(data) == msg
    assert decode(bytearray(data)) == msg


@FUZZ
@given(st.binary(max_size=2048))
def test_random_bytes(data: bytes) -> None:
    outcome(data)


@FUZZ
@given(msgpack_values)
def test_random_msgpack_values(value: Any) -> None:
    outcome(msgspec.msgpack.encode(value))


@FUZZ
@given(version=st.one_of(st.sampled_from(WRONG_VERSIONS), msgpack_values),
       name=st.one_of(st.sampled_from(sorted(MESSAGE_TYPES)), msgpack_values),
       body=msgpack_values)
def test_random_envelopes(version: Any, name: Any, body: Any) -> None:
    result = outcome(envelope(version, name, body))
    if version != PROTOCOL_VERSION or isinstance(version, bool):
        assert result == "rejected"


@FUZZ
@given(msg=valid_messages(), data=st.data())
def test_valid_bodies_with_one_hostile_field(msg: Message, data: st.DataObject) -> None:
    body = msgspec.to_builtins(msg)
    key = data.draw(st.sampled_from(sorted(body)))
    action = data.draw(st.sampled_from(["replace", "delete", "nest"]))
    if action == "replace":
        body[key] = data.draw(msgpack_values)
    elif action == "delete":
        del body[key]
    else:
        body[key] = [body[key]] * data.draw(st.integers(0, 3))
    outcome(envelope(PROTOCOL_VERSION, type(msg).__name__, body))


@FUZZ
@given(msg=valid_messages(), data=st.data())
def test_valid_messages_truncated_or_spliced(msg: Message, data: st.DataObject) -> None:
    try:
        raw = encode(msg)
    except CodecError:
        assume(False)
        return
    cut = data.draw(st.integers(0, len(raw) - 1))
    assert outcome(raw[:cut]) == "rejected"  # a strict prefix of a message is never one
    at = data.draw(st.integers(0, len(raw)))
    junk = data.draw(st.binary(min_size=1, max_size=16))
    outcome(raw[:at] + junk + raw[at:])


@settings(max_examples=max(20, FUZZ_EXAMPLES // 10), deadline=None)
@given(extra=st.integers(1, 4096), fill=st.binary(min_size=1, max_size=8))
def test_oversized_payloads(extra: int, fill: bytes) -> None:
    raw = encode(samples()[1])
    data = (raw + fill * (MAX_PAYLOAD_BYTES // len(fill) + extra))[: MAX_PAYLOAD_BYTES + extra]
    with pytest.raises(CodecError, match="limit"):
        decode(data)

