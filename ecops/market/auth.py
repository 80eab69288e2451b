"""End-to-end message authentication for the team: HMAC-SHA256 over a team key, with replay
protection (sender id + incarnation + counter). Pure: no I/O, no clock (time is passed in).

Why messages, not only the link (docs/reliability.md): a signed message proves its origin on
every hop (zenoh routes and relays it; a key on each link would only prove the last hop), each
refused message can be named, logged and counted by the receiver, and a replay of a genuine
message is caught by its counter, which a TLS link cannot see.

Frame (bytes): ``MAGIC | msgpack [channel, sender, incarnation, counter, time_ms, payload] |
tag`` with ``tag = HMAC-SHA256(k, MAGIC | packed)`` (32 bytes) and ``k`` derived from the team
key. The tag is checked before a single byte of the rest is parsed. `channel` is the zenoh key
expression the frame was sent on (so a market message cannot be replayed as a command, nor a
command for uav1 to uav2); the receiver says which channels it accepts.

Replay protection (`ReplayGuard`): per sender the highest `(incarnation, counter)` seen and a
64-frame window below it (reordering of a few frames is not an attack). A vehicle's incarnation
is its state directory's start counter, so a restarted daemon's frames are newer than any of
its former life. A restarted *receiver* restores what it saved (`export`/`restore`): the
counters, and per sender the offset of its clock, so frames stamped before the receiver
started are refused too (those heard after the last save included). `time_ms` (the sender's
wall clock) is signed; receivers bound its age (the companion: operator commands to
`command_max_age_s`, market frames to `market_max_age_s`).
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass

import msgspec

MAGIC = b"ECA1"
TAG_BYTES = 32
MIN_KEY_BYTES = 32
MAX_FRAME_BYTES = 64 * 1024 + 1024  # a market payload at its limit plus the frame's fields
WINDOW = 64  # frames a receiver accepts out of order, below the newest one of a sender

# Why a frame was refused; receivers count by these names (`groundstation status`).
UNSIGNED = "unsigned"  # no authentication frame at all (a stranger, or an unkeyed peer)
BAD_SIGNATURE = "bad_signature"  # wrong key or altered bytes
SIGNED_NOT_EXPECTED = "signed"  # a signed frame reached a receiver that has no key
WRONG_CHANNEL = "wrong_channel"  # genuine, but signed for another key expression
WRONG_SENDER = "wrong_sender"  # genuine, but the sender does not match where it was heard
REPLAY = "replay"  # genuine, but seen before (or older than the window)
STALE = "stale"  # genuine, but its time is too far from the receiver's clock
OVERSIZED = "oversized"
MALFORMED = "malformed"


class AuthError(ValueError):
    """A frame that is not a fresh, genuine message for this receiver; `reason` says why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


@dataclass(frozen=True)
class Frame:
    """A verified frame: who sent it, on which channel, and the payload it carries."""

    channel: str
    sender: str
    incarnation: int
    counter: int
    time_ms: int
    payload: bytes


_Fields = tuple[str, str, int, int, int, bytes]
_fields_decoder = msgspec.msgpack.Decoder(_Fields)
_encoder = msgspec.msgpack.Encoder()


class TeamKey:
    """The shared secret. Never printed: `repr` and `fingerprint` show a hash prefix only."""

    __slots__ = ("_mac_key", "fingerprint")

    def __init__(self, secret: bytes) -> None:
        if len(secret) < MIN_KEY_BYTES:
            raise ValueError(f"team key is {len(secret)} bytes; at least {MIN_KEY_BYTES} needed")
        # A derived key, so the file's bytes are used for nothing but this purpose.
        self._mac_key = hmac.new(secret, b"ecops team message authentication v1",
                                 hashlib.sha256).digest()
        self.fingerprint = hashlib.sha256(b"ecops key fingerprint" + secret).hexdigest()[:12]

    def __repr__(self) -> str:
        return f"TeamKey(fingerprint={self.fingerprint})"

    def tag(self, data: bytes) -> bytes:
        return hmac.new(self._mac_key, data, hashlib.sha256).digest()


def seal(key: TeamKey, channel: str, sender: str, incarnation: int, counter: int,
         time_ms: int, payload: bytes) -> bytes:
    """The signed frame for `payload`, sent by `sender` on `channel`."""
    head = MAGIC + _encoder.encode((channel, sender, int(incarnation), int(counter),
                                    int(time_ms), bytes(payload)))
    return head + key.tag(head)


def is_sealed(data: bytes) -> bool:
    return bytes(data[:len(MAGIC)]) == MAGIC


def unseal(key: TeamKey, data: bytes) -> Frame:
    """Verify the tag and read the frame. Raises `AuthError` (never anything else)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise AuthError(MALFORMED, f"frame must be bytes, not {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_FRAME_BYTES:
        raise AuthError(OVERSIZED, f"frame of {len(data)} bytes is over {MAX_FRAME_BYTES}")
    if not is_sealed(data):
        raise AuthError(UNSIGNED, "not a signed frame")
    if len(data) < len(MAGIC) + TAG_BYTES + 1:
        raise AuthError(BAD_SIGNATURE, "signed frame too short")
    head, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
    if not hmac.compare_digest(key.tag(head), tag):
        raise AuthError(BAD_SIGNATURE, "signature does not match the team key")
    # Only a team member gets past the tag: a bad layout is a bug, or a newer frame format.
    return _fields(head)


def peek(data: bytes) -> Frame:
    """Read a signed frame **without** checking its tag: for a reader with no key (it can
    trust nothing it hears anyway). Raises `AuthError` (never anything else)."""
    data = bytes(data)
    if len(data) > MAX_FRAME_BYTES:
        raise AuthError(OVERSIZED, f"frame of {len(data)} bytes is over {MAX_FRAME_BYTES}")
    if not is_sealed(data) or len(data) < len(MAGIC) + TAG_BYTES + 1:
        raise AuthError(UNSIGNED, "not a signed frame")
    return _fields(data[:-TAG_BYTES])


def _fields(head: bytes) -> Frame:
    try:
        channel, sender, inc, ctr, t_ms, payload = _fields_decoder.decode(head[len(MAGIC):])
    except (msgspec.DecodeError, RecursionError, ValueError, TypeError, OverflowError) as exc:
        raise AuthError(MALFORMED, f"signed frame unreadable: {str(exc)[:200]}") from None
    if inc < 0 or ctr < 0:
        raise AuthError(MALFORMED, "negative incarnation or counter")
    return Frame(channel, sender, inc, ctr, t_ms, payload)


OFFSET_RENEW_MS = 10_000  # a sender's clock offset: the largest of the last ~10 s of frames


@dataclass
class _Window:
    incarnation: int
    highest: int
    seen: int  # bit i set: counter highest - i was seen
    # The sender's clock minus the receiver's, as the frames show it (the largest recent value:
    # transit only ever makes it look smaller); None before a frame with times was checked.
    offset_ms: int | None = None
    offset_at_ms: int = 0  # receiver time the offset was last renewed
    # Frames stamped before this (sender's clock) are refused: set when restored after a
    # restart, to the receiver's start in the sender's clock.
    not_before_ms: int | None = None

    def note_clock(self, time_ms: int, now_ms: int) -> None:
        off = time_ms - now_ms
        if (self.offset_ms is None or off >= self.offset_ms
                or now_ms - self.offset_at_ms > OFFSET_RENEW_MS):
            self.offset_ms, self.offset_at_ms = off, now_ms


@dataclass(frozen=True)
class SenderRecord:
    """What a receiver must remember of one sender across its own restart."""

    sender: str
    incarnation: int
    counter: int  # the highest seen in that incarnation
    offset_ms: int | None  # sender clock minus receiver clock, None if never measured


ALL_SEEN = (1 << WINDOW) - 1


class ReplayGuard:
    """Per sender: accept each `(incarnation, counter)` once, newer incarnations always, older
    ones never, and counters up to `WINDOW` below the newest in any order. Only frames whose
    tag was verified may be shown to it (a stranger must not be able to move the window).

    Across a restart of the receiver (`export`, then `restore` in the new process): every
    counter up to the saved one is taken as seen, and frames a known sender stamped before the
    receiver started (in that sender's clock, by the offset its frames showed) are refused, so
    frames heard after the last save are not accepted again either. A sender's clock needs no
    agreement with the receiver's for this, only to run steadily."""

    def __init__(self, max_senders: int = 4096) -> None:
        self.max_senders = max_senders
        self._w: dict[str, _Window] = {}
        self.changes = 0  # accepted frames so far (what a saved copy lags behind)
        self.senders_added = 0  # senders first heard (save those soon: they have no floor)

    def check(self, sender: str, incarnation: int, counter: int,
              time_ms: int | None = None, now_ms: int | None = None) -> bool:
        """True (and remembered) if fresh, False if a replay."""
        return self.admit(sender, incarnation, counter, time_ms, now_ms) is None

    def admit(self, sender: str, incarnation: int, counter: int,
              time_ms: int | None = None, now_ms: int | None = None) -> str | None:
        """None (and remembered) if fresh, else why it is a replay. `time_ms` (the frame's,
        sender clock) and `now_ms` (the receiver's clock) let it learn the sender's offset."""
        w = self._w.pop(sender, None)
        why: str | None = None
        try:
            if (w is not None and w.not_before_ms is not None and time_ms is not None
                    and time_ms < w.not_before_ms):
                why = f"stamped {(w.not_before_ms - time_ms) / 1000:.1f} s before this " \
                      "receiver started"
            elif w is None:
                w = _Window(incarnation, counter, 1)
                self.senders_added += 1
            elif incarnation > w.incarnation:
                w.incarnation, w.highest, w.seen = incarnation, counter, 1
            elif incarnation < w.incarnation:
                why = f"incarnation {incarnation} is older than {w.incarnation}"
            elif counter > w.highest:
                shift = counter - w.highest
                w.seen = ((w.seen << shift) | 1) & ALL_SEEN if shift < WINDOW else 1
                w.highest = counter
            else:
                back = w.highest - counter
                if back >= WINDOW or w.seen >> back & 1:
                    why = "seen before"
                else:
                    w.seen |= 1 << back
            if why is None:
                self.changes += 1
                if time_ms is not None and now_ms is not None:
                    w.note_clock(time_ms, now_ms)
            return why
        finally:
            if w is not None:
                self._w[sender] = w  # most recently heard last: the oldest is evicted first
                while len(self._w) > self.max_senders:
                    del self._w[next(iter(self._w))]

    def export(self, limit: int | None = None) -> list[SenderRecord]:
        """The senders to remember (the most recently heard `limit`), oldest first."""
        items = list(self._w.items())
        if limit is not None:
            items = items[-limit:] if limit > 0 else []
        return [SenderRecord(s, w.incarnation, w.highest, w.offset_ms) for s, w in items]

    def restore(self, records: list[SenderRecord], start_ms: int) -> None:
        """What a former life of this receiver saved (`export`); `start_ms`: this life's start
        on the receiver's clock. Senders heard since are kept as heard."""
        for r in records:
            if r.sender in self._w:
                continue
            floor = None if r.offset_ms is None else start_ms + r.offset_ms
            self._w[r.sender] = _Window(r.incarnation, r.counter, ALL_SEEN, r.offset_ms,
                                        start_ms, floor)
        while len(self._w) > self.max_senders:
            del self._w[next(iter(self._w))]


def open_frame(key: TeamKey, guard: ReplayGuard, data: bytes, *, channels: frozenset[str],
               sender: str | None = None, now_ms: int | None = None,
               max_age_ms: int | None = None) -> Frame:
    """`unseal`, then check channel, sender (if the transport names one), age (if bounded) and
    replay, in that order, so a genuine frame meant for someone else does not consume a slot.
    `now_ms` (the receiver's clock) also lets the replay guard learn the sender's offset."""
    f = unseal(key, data)
    if f.channel not in channels:
        raise AuthError(WRONG_CHANNEL, f"signed for {f.channel[:80]!r}")
    if sender is not None and f.sender != sender:
        raise AuthError(WRONG_SENDER, f"signed by {f.sender[:64]!r}, heard from {sender!r}")
    if max_age_ms is not None and now_ms is not None and abs(now_ms - f.time_ms) > max_age_ms:
        raise AuthError(STALE, f"{(now_ms - f.time_ms) / 1000:.0f} s from this clock "
                        f"(at most {max_age_ms / 1000:g} s)")
    why = guard.admit(f.sender, f.incarnation, f.counter, f.time_ms, now_ms)
    if why is not None:
        raise AuthError(REPLAY, f"{f.sender[:64]} incarnation {f.incarnation} counter "
                        f"{f.counter}: {why}")
    return f
