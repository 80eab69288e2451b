"""Bytes <-> messages (msgpack via msgspec). Decoding raises `CodecError` and nothing else.

Wire format: a msgpack array `[version, type_name, body]`, so an unknown version or type is
rejected before its body is interpreted. Payloads above `MAX_PAYLOAD_BYTES` are refused on
both sides (a radio link and a zenoh sample should never carry more).
"""

from __future__ import annotations

import msgspec

from ecops.market.messages import MESSAGE_TYPES, PROTOCOL_VERSION, Message

MAX_PAYLOAD_BYTES = 64 * 1024


class CodecError(ValueError):
    """A payload that is not a well-formed message of this protocol version. `reason` is one
    of `oversized`, `wrong_version`, `unknown_type`, `malformed` (receivers count by it)."""

    def __init__(self, detail: str, reason: str = "malformed") -> None:
        super().__init__(detail)
        self.reason = reason


_envelope = msgspec.msgpack.Decoder(tuple[int, str, msgspec.Raw])
_decoders = {name: msgspec.msgpack.Decoder(cls) for name, cls in MESSAGE_TYPES.items()}
_encoder = msgspec.msgpack.Encoder()


def encode(msg: Message) -> bytes:
    name = type(msg).__name__
    if name not in MESSAGE_TYPES:
        raise CodecError(f"not a protocol message: {name}")
    data = _encoder.encode((msg.version, name, msg))
    if len(data) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"{name} is {len(data)} bytes, over the {MAX_PAYLOAD_BYTES}-byte limit",
                         "oversized")
    return data


def decode(data: bytes) -> Message:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"payload must be bytes, not {type(data).__name__}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"payload of {len(data)} bytes is over the {MAX_PAYLOAD_BYTES}-byte limit",
                         "oversized")
    try:
        version, name, body = _envelope.decode(data)
        if version != PROTOCOL_VERSION:
            raise CodecError(f"unknown protocol version {version}", "wrong_version")
        decoder = _decoders.get(name)
        if decoder is None:
            raise CodecError(f"unknown message type {name[:64]!r}", "unknown_type")
        msg: Message = decoder.decode(body)
    except CodecError:
        raise
    except (msgspec.DecodeError, ValueError, TypeError, RecursionError, OverflowError) as exc:
        raise CodecError(f"malformed payload: {exc}") from None
    if msg.version != version:
        raise CodecError("envelope and body versions differ", "wrong_version")
    return msg
