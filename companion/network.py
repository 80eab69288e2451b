"""eclipse-zenoh adapter: the only module that imports zenoh.

Peer mode with explicit listen/connect endpoints and multicast scouting off (a field network is
configured, not discovered); every node carries the same tuned lease so a silent peer (radio
loss, hung process) is seen gone after `lease_s`, and a liveliness token per vehicle is the
team's presence feed. Zenoh callbacks run on zenoh's threads: they only hand the sample to the
asyncio loop with `call_soon_threadsafe`. The session must be closed (or the process hangs at
exit), so `Network` is a context manager and the daemon closes it on SIGTERM.

Key space (see docs/companion.md): everything lives under `ecops/<team>/`.

    market/<vehicle>      put   market codec bytes from that vehicle (broadcast to the team)
    presence/<vehicle>    token liveliness: alive while that vehicle's daemon is up and heard
    state/<vehicle>       put+queryable  JSON status (2 Hz sim put; answer to `get`); the peers'
                          separation monitors read it (`on_peer_state`)
    plan/<vehicle>        put   JSON timed waypoints (on each re-commit): for display, and the
                          peers' planners keep clear of its committed part (`on_peer_plan`)
    events/<vehicle>      put   JSON event lines (activation, upload, dropout, ...)
    cmd/<vehicle>         queryable  acknowledged ground-station commands (JSON in, JSON out)
    mission               put   JSON {"scenario": TOML text} (ground station's `mission load`)
    sensor/<target>       put   JSON sensor report of a target (`companion.sensor`)
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from companion import wire
from companion.config import ZenohConfig
from companion.security import READ_ONLY_COMMANDS, Guard
from ecops.market import auth

_PeerItem = TypeVar("_PeerItem", wire.State, wire.Plan)
log = logging.getLogger(__name__)

PREFIX = "ecops"


def key(team: str, *parts: str) -> str:
    return "/".join((PREFIX, team, *parts))


@dataclass(frozen=True)
class MarketBytes:
    sender: str
    payload: bytes


@dataclass(frozen=True)
class PeerPresence:
    vehicle: str
    alive: bool


@dataclass(frozen=True)
class SensorBytes:
    target: str  # from the key; the body must agree
    payload: bytes


@dataclass(frozen=True)
class MissionText:
    sender: str
    scenario: str
    frame: bytes = b""  # the signed frame it came in (relayed to the team as its proof)


_NONCE = re.compile(r"[A-Za-z0-9_-]{1,64}")
VEHICLE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")  # as a scenario's ids


def request_nonce(query: Any) -> str | None:
    """The `nonce` the asking side put in the query's selector (`cmd/uav1?nonce=...`), if it is
    a plausible one. Read from the selector, not the payload, so that even a command refused
    before its payload is parsed is answered with it."""
    value = query.parameters.get("nonce")
    return value if isinstance(value, str) and _NONCE.fullmatch(value) else None


class Command:
    """A ground-station command waiting for this vehicle's answer.

    The answer names this vehicle, carries the request's nonce and is signed with the team key
    for the reply key expression (`ecops/<team>/cmd/<vehicle>`): the ground station can tell it
    from a stranger's, from another vehicle's and from an answer to another request."""

    def __init__(self, query: Any, reply_key: str, body: dict[str, Any], *, vehicle: str,
                 nonce: str | None, seal: Callable[[str, bytes], bytes],
                 frame: bytes = b"") -> None:
        self._query = query
        self._reply_key = reply_key
        self._vehicle = vehicle
        self._nonce = nonce
        self._seal = seal
        self.body = body
        self.frame = frame  # the signed frame it came in (relayed to the team as its proof)
        self.name = str(body.get("cmd", ""))
        self._done = False

    def reply(self, result: dict[str, Any]) -> None:
        if self._done:
            return
        self._done = True
        answer = {**result, "vehicle": self._vehicle}
        if self._nonce is not None:
            answer["nonce"] = self._nonce
        try:
            data = wire.answer_bytes(answer)
        except (TypeError, ValueError, OverflowError) as exc:  # a daemon bug: still answer
            log.error("answer to %s not encodable: %s", self.name or "?", exc)
            data = wire.answer_bytes({"vehicle": self._vehicle, "cmd": self.name, "ok": False,
                                      "error": "internal error: answer not encodable",
                                      **({} if self._nonce is None else {"nonce": self._nonce})})
        try:
            self._query.reply(self._reply_key, self._seal(self._reply_key, data))
        except zenoh.ZError as exc:  # the asking side may be gone: nothing to answer
            log.debug("answer to %s not sent: %s", self.name or "?", exc)
        finally:
            self._query.drop()  # finalise now, so the asking side gets its answer at once


Inbound = MarketBytes | PeerPresence | MissionText | SensorBytes | Command


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    lease_ms = round(cfg.lease_s * 1000)
    conf.insert_json5("transport/link/tx/lease", str(lease_ms))
    # Four keep-alives per lease (zenoh's default ratio), so one lost packet is not a loss.
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    # Keep trying listed peers that are not up yet (other aircraft boot in any order).
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("listen/exit_on_failure", "true")
    conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.gossip))
    if cfg.open_timeout_ms is not None:
        # Bounds one connection attempt (TCP SYN retransmissions back off 1, 2, 4 s inside it).
        conf.insert_json5("transport/unicast/open_timeout", str(cfg.open_timeout_ms))
    if cfg.connect_retry_ms is not None:
        # A flat period: after a heal the next attempt is at most this far away.
        p = cfg.connect_retry_ms
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": p, "period_max_ms": p, "period_increase_factor": 1}))
    if cfg.tls_root_ca is not None:
        tls = "transport/link/tls/"
        conf.insert_json5(tls + "root_ca_certificate", json.dumps(str(cfg.tls_root_ca)))
        for side in ("listen", "connect"):
            conf.insert_json5(f"{tls}{side}_certificate", json.dumps(str(cfg.tls_certificate)))
            conf.insert_json5(f"{tls}{side}_private_key", json.dumps(str(cfg.tls_private_key)))
        conf.insert_json5(tls + "enable_mtls", "true")
    return conf


class Network:
    """One zenoh session for one vehicle's daemon. Inbound traffic lands in `inbox`."""

    def __init__(self, cfg: ZenohConfig, team: str, vehicle_id: str,
                 loop: asyncio.AbstractEventLoop, *, inbox_size: int = 10_000,
                 guard: Guard | None = None) -> None:
        self.cfg = cfg
        self.team = team
        self.vehicle_id = vehicle_id
        self.loop = loop
        # Signs what goes out on market/<me>; verifies market, mission and cmd frames.
        self.guard = guard or Guard(None, vehicle_id, 0)
        self.inbox: asyncio.Queue[Inbound] = asyncio.Queue(maxsize=inbox_size)
        self._session: Any = None
        self._declared: list[Any] = []
        self._state_bytes = b"{}"
        self._pubs: dict[str, Any] = {}
        self._close_lock = threading.Lock()
        self.dropped = 0
        # Peers' states, decoded, straight to the loop (not through `inbox`: the pump may wait
        # seconds for the worker, and a separation monitor needs them at >= 2 Hz).
        self.on_peer_state: Callable[[wire.State], None] | None = None
        # Peers' plans, decoded, straight to the loop too (small, one per re-commit).
        self.on_peer_plan: Callable[[wire.Plan], None] | None = None

    # --- lifecycle ---------------------------------------------------------------------------

    def open(self) -> None:
        self._session = zenoh.open(zenoh_config(self.cfg))
        s = self._session
        me = self.vehicle_id
        self._declared += [
            s.liveliness().declare_token(key(self.team, "presence", me)),
            s.liveliness().declare_subscriber(key(self.team, "presence", "*"),
                                              self._on_presence, history=True),
            s.declare_subscriber(key(self.team, "market", "*"), self._on_market),
            s.declare_subscriber(key(self.team, "mission"), self._on_mission),
            s.declare_subscriber(key(self.team, "sensor", "*"), self._on_sensor),
            s.declare_subscriber(key(self.team, "state", "*"), self._on_peer_state),
            s.declare_subscriber(key(self.team, "plan", "*"), self._on_peer_plan),
            s.declare_queryable(key(self.team, "state", me), self._on_state_query),
            s.declare_queryable(key(self.team, "cmd", me), self._on_command),
        ]
        for name in ("market", "state", "plan", "events"):
            self._pubs[name] = s.declare_publisher(key(self.team, name, me))
        log.info("zenoh peer %s open: listen %s, connect %s, lease %.1f s",
                 s.info.zid(), list(self.cfg.listen) or "auto", list(self.cfg.connect),
                 self.cfg.lease_s)

    def close(self) -> None:
        # May be called from the daemon's hard-stop thread while the loop is stuck: once only.
        with self._close_lock:
            self._close()

    def _close(self) -> None:
        if self._session is None:
            return
        for obj in reversed(list(self._pubs.values()) + self._declared):
            try:
                obj.undeclare()
            except Exception:  # closing anyway; a failed undeclare must not keep it open
                log.debug("undeclare failed", exc_info=True)
        self._pubs.clear()
        self._declared.clear()
        self._session.close()
        self._session = None
        log.info("zenoh session closed")

    def __enter__(self) -> Network:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None

    # --- outbound ----------------------------------------------------------------------------

    def publish_market(self, payload: bytes) -> None:
        self._put("market", self.guard.seal(key(self.team, "market", self.vehicle_id), payload))

    # JSON through `companion.wire`: what the ground station decodes with its schemas
    # (non-finite numbers as null, never Python's `NaN`).

    def publish_state(self, state: dict[str, Any]) -> None:
        data = wire.encode(state)
        self._state_bytes = data  # what a `get` on state/<me> is answered with
        self._put("state", data)

    def publish_plan(self, plan: dict[str, Any]) -> None:
        self._put("plan", wire.encode(plan))

    def publish_event(self, event: dict[str, Any]) -> None:
        self._put("events", wire.encode(event))

    def _put(self, name: str, payload: bytes) -> None:
        pub = self._pubs.get(name)
        if pub is not None:
            pub.put(payload)

    # --- inbound (zenoh threads: hand over, do nothing else) ---------------------------------

    def _hand_over(self, item: Inbound) -> None:
        self.loop.call_soon_threadsafe(self._enqueue, item)

    def _enqueue(self, item: Inbound) -> None:
        try:
            self.inbox.put_nowait(item)
        except asyncio.QueueFull:
            self.dropped += 1
            self.guard.reject("inbox", "overflow", "inbound queue full", "?")
            if isinstance(item, Command):
                item.reply({"ok": False, "vehicle": self.vehicle_id, "error": "busy"})

    def _too_big(self, kind: str, sample: Any, limit: int, origin: str) -> bool:
        """Size first: a payload over `limit` is refused by its length, not copied or read."""
        size = len(sample.payload)
        if size <= limit:
            return False
        self.guard.reject(kind, auth.OVERSIZED, f"{size} bytes, over the {limit}-byte limit",
                          origin)
        return True

    def _on_market(self, sample: Any) -> None:
        channel = str(sample.key_expr)
        sender = channel.rsplit("/", 1)[-1]
        if sender == self.vehicle_id:
            return
        if self._too_big("market", sample, auth.MAX_FRAME_BYTES, f"market/{sender[:64]}"):
            return
        payload = self.guard.verify("market", bytes(sample.payload.to_bytes()),
                                    channels=frozenset({channel}), sender=sender,
                                    origin=f"market/{sender}")
        if payload is not None:
            self._hand_over(MarketBytes(sender, payload))

    def _on_peer_state(self, sample: Any) -> None:
        # Unsigned, like every state (the ground station reads them): see docs/companion.md
        # "Separation" for what a forged one can do.
        self._peer_item("state", sample, wire.MAX_STATE_BYTES, wire.state, self.on_peer_state)

    def _on_peer_plan(self, sample: Any) -> None:
        # Unsigned, like the states: a forged plan can make this planner steer round a
        # phantom, never fly into anything (docs/companion.md "Separation").
        self._peer_item("plan", sample, wire.MAX_PLAN_BYTES, wire.plan, self.on_peer_plan)

    def _peer_item(self, kind: str, sample: Any, max_bytes: int,
                   decode: Callable[[bytes], _PeerItem],
                   callback: Callable[[_PeerItem], None] | None) -> None:
        """A peer's `kind/<vehicle>`: bounded, typed, and on the key of the vehicle it names,
        else refused and counted; handed to `callback` on the event loop."""
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        if sender == self.vehicle_id or callback is None:
            return
        origin = f"{kind}/{sender[:64]}"
        if self._too_big(kind, sample, max_bytes, origin):
            return
        try:
            item = decode(bytes(sample.payload.to_bytes()))
        except wire.WireError as exc:
            self.guard.reject(kind, exc.reason, str(exc), origin)
            return
        if item.vehicle != sender:
            self.guard.reject(kind, auth.MALFORMED, f"vehicle {item.vehicle[:64]!r} on the "
                              f"key of {sender[:64]!r}", origin)
            return
        self.loop.call_soon_threadsafe(callback, item)

    def _on_presence(self, sample: Any) -> None:
        vehicle = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        self._hand_over(PeerPresence(vehicle, alive))

    def query_presence(self) -> None:
        """Ask again who holds a presence token now; each holder arrives as a `PeerPresence`
        (alive). The daemon does this when a mission names its team: before, it kept only a
        bounded number of the names it heard, and strangers may have crowded members out."""
        if self._session is None:
            return
        self._session.liveliness().get(key(self.team, "presence", "*"), self._on_presence_reply)

    def _on_presence_reply(self, reply: Any) -> None:
        if reply.ok is not None:
            self._hand_over(PeerPresence(str(reply.ok.key_expr).rsplit("/", 1)[-1], True))

    def _on_sensor(self, sample: Any) -> None:
        # A forged report moves where the planners think a target is, so it would steer the
        # team: reports are signed like commands (and must be as recent as a command).
        channel = str(sample.key_expr)
        target = channel.rsplit("/", 1)[-1]
        if self._too_big("sensor", sample, auth.MAX_FRAME_BYTES, f"sensor/{target[:64]}"):
            return
        data = self.guard.verify("sensor", bytes(sample.payload.to_bytes()),
                                 channels=frozenset({channel}), operator=True,
                                 origin=f"sensor/{target}")
        if data is not None:
            self._hand_over(SensorBytes(target, data))

    def _on_mission(self, sample: Any) -> None:
        # Size, signature, then the typed parse (as for commands).
        if self._too_big("mission", sample, wire.MAX_COMMAND_BYTES, "mission"):
            return
        frame = bytes(sample.payload.to_bytes())
        data = self.guard.verify("mission", frame,
                                 channels=frozenset({key(self.team, "mission")}), operator=True,
                                 origin="mission")
        if data is None:
            return
        try:
            put = wire.mission_put(data)
        except wire.WireError as exc:
            self.guard.reject("mission", exc.reason, str(exc), "mission")
            return
        self._hand_over(MissionText(put.sender, put.scenario,
                                    frame if self.guard.authenticated else b""))

    def _on_state_query(self, query: Any) -> None:
        query.reply(key(self.team, "state", self.vehicle_id), self._state_bytes)
        query.drop()

    def _on_command(self, query: Any) -> None:
        reply_key = key(self.team, "cmd", self.vehicle_id)
        channels = frozenset({reply_key, key(self.team, "cmd", "*")})
        try:
            body, error = judge_command(self.guard, query.payload, channels=channels)
        except Exception as exc:  # a bug here must still answer, and not unwind into zenoh
            log.debug("judging a command failed", exc_info=True)
            self.guard.reject("cmd", "internal", f"{type(exc).__name__}: {exc}", "cmd")
            body, error = None, f"internal error: {type(exc).__name__}"
        frame = b""
        if body is not None and self.guard.authenticated and query.payload is not None:
            raw = bytes(query.payload.to_bytes())  # judged above: within the size bound
            frame = raw if auth.is_sealed(raw) else b""
        cmd = Command(query, reply_key, body or {}, vehicle=self.vehicle_id,
                      nonce=request_nonce(query), seal=self.guard.seal, frame=frame)
        if body is None:
            cmd.reply({"ok": False, "error": error})
            return
        self._hand_over(cmd)


def judge_command(guard: Guard, payload: Any, *, channels: frozenset[str]
                  ) -> tuple[dict[str, Any] | None, str | None]:
    """A command payload (zenoh bytes or bytes, None for none) as (body, None), or (None, the
    error to answer with), every refusal counted by `guard` under `cmd`.

    Size first (a 50 MB payload is refused by its length, never copied whole or parsed), the
    signature second (a stranger's bytes are never parsed: only a small unsigned `status` or
    `ping`, exactly that, is read without one), the typed, depth-bounded parse last. Never
    raises."""
    size = 0 if payload is None else len(payload)
    if size > wire.MAX_COMMAND_BYTES:
        detail = f"a command of {size} bytes is over the {wire.MAX_COMMAND_BYTES}-byte limit"
        guard.reject("cmd", auth.OVERSIZED, detail, "cmd")
        return None, f"refused: {auth.OVERSIZED}: {detail}"
    if payload is None:
        data = b""
    else:
        data = bytes(payload) if isinstance(payload, bytes | bytearray) else bytes(
            payload.to_bytes())
    if not auth.is_sealed(data):
        body = wire.read_only_request(data)  # answered without the key: it changes nothing
        if body is not None:
            return body, None
    opened, reason = guard.check("cmd", data, channels=channels, operator=True, origin="cmd")
    if opened is None:
        return None, (f"refused: {reason}: "
                      + ("not a fresh command signed with this team's key"
                         if guard.authenticated else "this vehicle has no team key"))
    try:
        return wire.command(opened), None
    except wire.WireError as exc:
        guard.reject("cmd", exc.reason, f"bad command: {exc}", "cmd")
        return None, f"bad command: {exc}"


# --- client side, for the ground station and tests -----------------------------------------


def open_client(cfg: ZenohConfig) -> Any:
    """A plain zenoh session with the same network settings (for tools and tests)."""
    return zenoh.open(zenoh_config(cfg))


MAX_REPLIES = 4096  # replies to one query kept; more are counted and dropped


@dataclass(frozen=True)
class Reply:
    """One reply to a command: a genuine answer, or a refused one and why."""

    vehicle: str  # the vehicle its key expression names
    answer: dict[str, Any] | None = None  # genuine: the decoded answer (without the nonce)
    refused: str | None = None  # otherwise the reason (counted by the guard)
    detail: str = ""


def read_answer(guard: Guard, team: str, reply_key: str, data: bytes, *, nonce: str,
                cmd: str) -> Reply:
    """Judge one reply to a request sent with `nonce`: genuine only if it comes on a vehicle's
    key, is signed with the team key by that vehicle for that key (when `guard` has the key;
    a keyless reader can check nothing but the shape), decodes as an answer, names that vehicle
    and carries `nonce`. Every refusal is counted by `guard` under `answer`. Never raises."""
    prefix = key(team, "cmd", "")
    vehicle = reply_key[len(prefix):] if reply_key.startswith(prefix) else ""
    if not VEHICLE_ID.fullmatch(vehicle):
        vehicle = "?"  # (no vehicle's key: a name that is printed must be a plain id)
    origin = f"cmd/{vehicle}"

    def refuse(reason: str, detail: str) -> Reply:
        guard.reject("answer", reason, detail, origin)
        return Reply(vehicle, refused=reason, detail=detail)

    if vehicle == "?":
        return refuse(auth.WRONG_CHANNEL, f"a reply on {reply_key[:120]!r}")
    if len(data) > wire.MAX_ANSWER_BYTES:
        return refuse(auth.OVERSIZED, f"{len(data)} bytes, over {wire.MAX_ANSWER_BYTES}")
    if guard.authenticated:
        payload, reason = guard.check("answer", data, channels=frozenset({reply_key}),
                                      sender=vehicle, origin=origin)
        if payload is None:
            return Reply(vehicle, refused=reason, detail="not signed by it with the team key")
    elif auth.is_sealed(data):
        try:
            channel, sender, payload = wire.frame_unverified(data)
        except wire.WireError as exc:
            return refuse(exc.reason, str(exc))
        if channel != reply_key:
            return refuse(auth.WRONG_CHANNEL, f"signed for {channel[:120]!r}")
        if sender != vehicle:
            return refuse(auth.WRONG_SENDER, f"signed by {sender[:64]!r}")
    else:
        payload = data
    try:
        answer = wire.answer(payload)
    except wire.WireError as exc:
        return refuse(exc.reason, str(exc))
    if answer.vehicle != vehicle:
        return refuse(auth.WRONG_SENDER, f"an answer of {answer.vehicle[:64]!r}")
    if answer.nonce != nonce or (answer.cmd and answer.cmd != cmd):
        return refuse(auth.REPLAY, "an answer to another request")
    body = wire.plain(answer)
    body.pop("nonce", None)
    return Reply(vehicle, answer=body)


def query(session: Any, team: str, vehicle: str, body: dict[str, Any], *,
          timeout_s: float = 5.0, guard: Guard | None = None) -> list[Reply]:
    """Send a command to `vehicle` (or '*' for the team) and judge every reply
    (`read_answer`). A keyed `guard` signs the command (read-only ones go as they are) and
    checks the answers' signatures; it counts what it refuses."""
    guard = guard if guard is not None else Guard(None, "client", 0)
    channel = key(team, "cmd", vehicle)
    name = str(body.get("cmd", ""))
    payload = wire.encode(body)
    if name not in READ_ONLY_COMMANDS:
        payload = guard.seal(channel, payload)
    nonce = secrets.token_hex(8)
    out: list[Reply] = []
    # Every reply, not zenoh's default (the latest one per key expression): a stranger's reply
    # on a vehicle's key expression would hide the vehicle's own.
    replies = session.get(f"{channel}?nonce={nonce}", payload=payload, timeout=timeout_s,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if len(out) >= MAX_REPLIES:
            guard.reject("answer", "overflow", f"more than {MAX_REPLIES} replies", "cmd")
            continue
        sample = reply.ok
        if sample is None:
            if not _is_timeout(reply):  # a timeout is no answer (the caller says who gave none)
                guard.reject("answer", auth.MALFORMED, "an error reply", "cmd")
            continue
        rkey = str(sample.key_expr)
        if len(sample.payload) > wire.MAX_ANSWER_BYTES:  # (not copied)
            guard.reject("answer", auth.OVERSIZED, f"{len(sample.payload)} bytes", rkey[-64:])
            name = rkey.rsplit("/", 1)[-1]
            out.append(Reply(name if VEHICLE_ID.fullmatch(name) else "?",
                             refused=auth.OVERSIZED))
            continue
        out.append(read_answer(guard, team, rkey, bytes(sample.payload.to_bytes()),
                               nonce=nonce, cmd=name))
    return out


def _is_timeout(reply: Any) -> bool:
    """An error reply that is zenoh's own "the query timed out" (payload `Timeout...`)."""
    err = getattr(reply, "err", None)
    if err is None:
        return False
    try:
        text = bytes(err.payload.to_bytes()[:32]).decode("utf-8", "replace")
    except Exception:  # (whatever the error carries: not a timeout we can recognise)
        return False
    return text.startswith("Timeout")


def ask(session: Any, team: str, vehicle: str, body: dict[str, Any], *,
        timeout_s: float = 5.0, guard: Guard | None = None) -> list[dict[str, Any]]:
    """Send a command to `vehicle` (or '*' for the team) and collect each vehicle's genuine
    answer (`query` for the refused ones too). With a keyed `guard` the command is signed
    (read-only ones are sent as they are) and only answers signed by their vehicle count."""
    return [r.answer for r in query(session, team, vehicle, body, timeout_s=timeout_s,
                                    guard=guard) if r.answer is not None]


def subscribe(session: Any, team: str, what: str, callback: Callable[[str, bytes], None]) -> Any:
    """Subscribe to `ecops/<team>/<what>/*`; callback(vehicle, payload) on zenoh's thread.
    What the callback raises (a payload it chokes on) is logged, at most at powers of two, and
    goes no further: an exception must not unwind into zenoh's thread."""
    failures = [0]

    def on_sample(sample: Any) -> None:
        try:
            callback(str(sample.key_expr).rsplit("/", 1)[-1], bytes(sample.payload.to_bytes()))
        except Exception as exc:
            failures[0] += 1
            n = failures[0]
            if n & (n - 1) == 0:
                log.warning("subscriber of %s/* failed on a sample from %s: %s: %s (%d so far)",
                            what, str(sample.key_expr)[-64:], type(exc).__name__,
                            str(exc)[:120], n)

    return session.declare_subscriber(key(team, what, "*"), on_sample)
