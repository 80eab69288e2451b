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
    state/<vehicle>       put+queryable  JSON status (1 Hz put; answer to `get`)
    plan/<vehicle>        put   JSON waypoints for display (on each re-commit)
    events/<vehicle>      put   JSON event lines (activation, upload, dropout, ...)
    cmd/<vehicle>         queryable  acknowledged ground-station commands (JSON in, JSON out)
    mission               put   JSON {"scenario": TOML text} (ground station's `mission load`)
    sensor/<target>       put   JSON sensor report of a target (`companion.sensor`)
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from companion.config import ZenohConfig
from companion.security import READ_ONLY_COMMANDS, Guard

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


class Command:
    """A ground-station command waiting for this vehicle's acknowledgement."""

    def __init__(self, query: Any, reply_key: str, body: dict[str, Any],
                 frame: bytes = b"") -> None:
        self._query = query
        self._reply_key = reply_key
        self.body = body
        self.frame = frame  # the signed frame it came in (relayed to the team as its proof)
        self.name = str(body.get("cmd", ""))
        self._done = False

    def reply(self, result: dict[str, Any]) -> None:
        if self._done:
            return
        self._done = True
        try:
            self._query.reply(self._reply_key, json.dumps(result).encode())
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

    def publish_state(self, state: dict[str, Any]) -> None:
        data = json.dumps(state, separators=(",", ":")).encode()
        self._state_bytes = data  # what a `get` on state/<me> is answered with
        self._put("state", data)

    def publish_plan(self, plan: dict[str, Any]) -> None:
        self._put("plan", json.dumps(plan, separators=(",", ":")).encode())

    def publish_event(self, event: dict[str, Any]) -> None:
        self._put("events", json.dumps(event, separators=(",", ":")).encode())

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

    def _on_market(self, sample: Any) -> None:
        channel = str(sample.key_expr)
        sender = channel.rsplit("/", 1)[-1]
        if sender == self.vehicle_id:
            return
        payload = self.guard.verify("market", bytes(sample.payload.to_bytes()),
                                    channels=frozenset({channel}), sender=sender,
                                    origin=f"market/{sender}")
        if payload is not None:
            self._hand_over(MarketBytes(sender, payload))

    def _on_presence(self, sample: Any) -> None:
        vehicle = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        self._hand_over(PeerPresence(vehicle, alive))

    def _on_sensor(self, sample: Any) -> None:
        # A forged report moves where the planners think a target is, so it would steer the
        # team: reports are signed like commands (and must be as recent as a command).
        channel = str(sample.key_expr)
        target = channel.rsplit("/", 1)[-1]
        data = self.guard.verify("sensor", bytes(sample.payload.to_bytes()),
                                 channels=frozenset({channel}), operator=True,
                                 origin=f"sensor/{target}")
        if data is not None:
            self._hand_over(SensorBytes(target, data))

    def _on_mission(self, sample: Any) -> None:
        frame = bytes(sample.payload.to_bytes())
        data = self.guard.verify("mission", frame,
                                 channels=frozenset({key(self.team, "mission")}), operator=True,
                                 origin="mission")
        if data is None:
            return
        try:
            body = json.loads(data)
            text = str(body["scenario"])
            sender = str(body.get("sender", "groundstation"))
        except (ValueError, KeyError, TypeError):
            self.guard.reject("mission", "malformed", "not a JSON mission message", "mission")
            return
        self._hand_over(MissionText(sender, text, frame if self.guard.authenticated else b""))

    def _on_state_query(self, query: Any) -> None:
        query.reply(key(self.team, "state", self.vehicle_id), self._state_bytes)
        query.drop()

    def _on_command(self, query: Any) -> None:
        reply_key = key(self.team, "cmd", self.vehicle_id)

        def refuse(error: str) -> None:
            query.reply(reply_key, json.dumps(
                {"ok": False, "vehicle": self.vehicle_id, "error": error}).encode())
            query.drop()

        payload = query.payload
        data = bytes(payload.to_bytes()) if payload is not None else b"{}"
        body = _read_only(data)
        frame = b""
        if body is None:
            # Everything that changes the vehicle must carry the team's signature.
            data_ok, reason = self.guard.check(
                "cmd", data, channels=frozenset({reply_key, key(self.team, "cmd", "*")}),
                operator=True, origin="cmd")
            if data_ok is None:
                refuse(f"refused: {reason}: "
                       + ("not a fresh command signed with this team's key"
                          if self.guard.authenticated else "this vehicle has no team key"))
                return
            try:
                body = json.loads(data_ok)
                if not isinstance(body, dict):
                    raise ValueError("not an object")
            except ValueError as exc:
                self.guard.reject("cmd", "malformed", f"bad command: {exc}", "cmd")
                refuse(f"bad command: {exc}")
                return
            frame = data if self.guard.authenticated else b""
        self._hand_over(Command(query, reply_key, body, frame))


def _read_only(data: bytes) -> dict[str, Any] | None:
    """An unsigned JSON `status` or `ping`: answered without the key (it changes nothing, and
    the same state is published in the clear on state/<vehicle>)."""
    try:
        body = json.loads(data)
    except ValueError:
        return None
    if isinstance(body, dict) and body.get("cmd") in READ_ONLY_COMMANDS:
        return body
    return None


# --- client side, for the ground station and tests -----------------------------------------


def open_client(cfg: ZenohConfig) -> Any:
    """A plain zenoh session with the same network settings (for tools and tests)."""
    return zenoh.open(zenoh_config(cfg))


def ask(session: Any, team: str, vehicle: str, body: dict[str, Any], *,
        timeout_s: float = 5.0, guard: Guard | None = None) -> list[dict[str, Any]]:
    """Send a command to `vehicle` (or '*' for the team) and collect each vehicle's answer.
    With a keyed `guard` the command is signed (read-only ones are sent as they are)."""
    channel = key(team, "cmd", vehicle)
    payload = json.dumps(body).encode()
    if guard is not None and body.get("cmd") not in READ_ONLY_COMMANDS:
        payload = guard.seal(channel, payload)
    replies = session.get(channel, payload=payload, timeout=timeout_s)
    out = []
    for reply in replies:
        if reply.ok is not None:
            out.append(json.loads(bytes(reply.ok.payload.to_bytes())))
    return out


def subscribe(session: Any, team: str, what: str, callback: Callable[[str, bytes], None]) -> Any:
    """Subscribe to `ecops/<team>/<what>/*`; callback(vehicle, payload) on zenoh's thread."""

    def on_sample(sample: Any) -> None:
        callback(str(sample.key_expr).rsplit("/", 1)[-1], bytes(sample.payload.to_bytes()))

    return session.declare_subscriber(key(team, what, "*"), on_sample)
