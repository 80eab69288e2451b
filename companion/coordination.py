"""Team coordination in the daemon: the market node (vehicle + coordinator agents) fed by zenoh.

`ecops.market.MarketNode` is sans-I/O; this module moves bytes and time in and out of it on the
10 Hz tick (SPEC 2.1): market bytes heard since the last tick are decoded with the codec and
handed in, presence changes (zenoh liveliness) reported, the node's timers run, and what it
wants to send comes back as encoded bytes for the network. Like the planner (its valuer), the
node lives on the worker thread; `step` runs there and returns a plain `MarketView` snapshot
that the event loop may read freely.

Operator commands (mission, activation, pop-up targets) reach the team through the active
coordinator (SPEC 2.3). A daemon that gets one from the ground station hands it to its own node
*and* broadcasts it on the market, and repeats both every heartbeat until the team shows it
took it (tasks known, table activated), so the command lands wherever the coordinator is and
survives an election in between. The coordinator's handling is idempotent.

With a team key, a relayed command carries the operator's own signed frame (`proof`) and the
receiver checks it again (`operator_check`: signature, channel, the operator's 60 s age), so a
relay is never fresher than the operator's command: a recorded vehicle frame holding a
`LoadMission` cannot replace the coordinator's task list after the operator's command has
aged. A command with no such frame (a mission from the config or the state directory) or one
gone stale is handed to this vehicle's own node only, not relayed.

Market time is the daemon's clock (sim seconds since the daemon started): the agents only
compare their own deadlines with it. Time limits are sim seconds, but never shorter than a
fraction of a wall second (`market_config`): on a shared CPU, wall-clock hiccups are
multiplied by the speed-up.
"""

from __future__ import annotations

import json
import logging
import tomllib
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

from ecops.fleet import op
from ecops.market import CodecError, MarketConfig, MarketEvent, MarketNode, decode, encode
from ecops.market.messages import (
    OPERATOR,
    Activate,
    AddTarget,
    LoadMission,
    Message,
    OperatorAck,
    TaskSpec,
)
from ecops.market.tasks import spec_of
from ecops.market.valuation import TaskValuer
from ecops.mission import Mission

log = logging.getLogger(__name__)

OperatorMessage = LoadMission | Activate | AddTarget
# Why a relayed operator command may not be taken (None: it may): `companion.security` reasons,
# or `wrong_proof` (a genuine, fresh operator frame, but not the command relayed).
OperatorCheck = Callable[[OperatorMessage], str | None]
WRONG_PROOF = "wrong_proof"
MATCHES_KEPT = 64  # relayed commands whose proof was matched, remembered


# A trade must raise team J by more than this fraction of the mission's smallest reward. The
# daemons value tasks with a few population members of a still-evolving planner, and in the
# fault runs about half the trades were that noise: gains of 0.01-0.6 (rewards 100), the same
# task sold back a round later for as little, each one re-planning two vehicles.
TRADE_MIN_GAIN_FRACTION = 0.01


def market_config(speedup: float, lease_s: float,
                  mission: Mission | None = None) -> MarketConfig:
    """Trading time limits in sim seconds for this speed-up and zenoh lease (wall seconds);
    with `mission`, the smallest gain a trade must bring (`TRADE_MIN_GAIN_FRACTION`)."""
    presence = max(3.0, lease_s * speedup)  # a silent peer is seen gone after its lease
    heartbeat = max(1.0, 0.1 * speedup)
    rewards = [t.reward for t in mission.targets] if mission is not None else []
    min_gain = (TRADE_MIN_GAIN_FRACTION * min(rewards) if rewards
                else MarketConfig.min_gain)
    return MarketConfig(
        min_gain=max(MarketConfig.min_gain, min_gain),
        # A phase ends as soon as every vehicle has answered, so a generous limit costs
        # nothing; a short one (0.3 s wall at speed-up 10) lost a loaded peer's bids and the
        # initial auction gave one vehicle everything.
        phase_limit_s=max(1.0, 1.0 * speedup),
        round_gap_s=max(0.5, 0.1 * speedup),
        heartbeat_s=heartbeat,
        presence_timeout_s=presence,
        claim_lease_s=min(presence, max(3.0 * heartbeat, 0.5 * speedup)),
    )


@dataclass(frozen=True)
class MarketView:
    """The node as the event loop sees it after a step."""

    tasks: tuple[str, ...] = ()  # what this vehicle flies for (its claims, sorted)
    specs: Mapping[str, TaskSpec] = field(default_factory=dict)  # of those tasks
    coordinator: str | None = None  # the coordinator this vehicle follows
    is_coordinator: bool = False
    epoch: int = 0
    activated: bool = False
    events: tuple[MarketEvent, ...] = ()
    acks: tuple[OperatorAck, ...] = ()
    bad_messages: int = 0
    rejected: Mapping[str, int] = field(default_factory=dict)  # codec refusals by reason
    versions: Mapping[str, tuple[int, int]] = field(default_factory=dict)  # of `tasks`' rows
    # The term this vehicle follows: whom its coordinator's newest broadcast listed as members
    # (this vehicle among them: `listed`) and whether its market had converged.
    term_members: tuple[str, ...] = ()
    listed: bool = False
    converged: bool = False


@dataclass
class _Pending:
    msg: OperatorMessage
    done: Callable[[MarketNode], bool]
    next_s: float = float("-inf")
    relayed: bool = False  # sent on the market at least once
    expired: bool = False  # its proof went stale before the team took it


def operator_check(verify: Callable[[bytes], tuple[bytes | None, str | None]]
                   ) -> OperatorCheck:
    """The check of relayed operator commands for `MarketCoordination`: `verify(proof)` is the
    operator frame's payload if genuine, fresh and for an operator channel
    (`companion.security.Guard.check_operator`), and that payload must be the command relayed:
    `activate`; `target_add` of the same id; `mission_load` (or a `mission` put) of a
    scenario of the same name."""
    # Whether a proof is the command relayed does not change: kept, as the same proof comes
    # again every heartbeat from every relaying vehicle (parsing a mission's TOML took 8 ms).
    matches: dict[tuple[bytes, str], bool] = {}

    def check(msg: OperatorMessage) -> str | None:
        if not msg.proof:
            return "unsigned"
        payload, why = verify(msg.proof)  # signature and age: every time
        if payload is None:
            return why or "bad_signature"
        what = (msg.name if isinstance(msg, LoadMission) else
                msg.task.id if isinstance(msg, AddTarget) else "")
        key = (msg.proof, f"{type(msg).__name__}:{what}")
        ok = matches.get(key)
        if ok is None:
            ok = matches[key] = _is_command_for(payload, msg)
            while len(matches) > MATCHES_KEPT:
                del matches[next(iter(matches))]
        return None if ok else WRONG_PROOF

    return check


def _is_command_for(payload: bytes, msg: OperatorMessage) -> bool:
    try:
        body = json.loads(payload)
    except ValueError:
        return False
    if not isinstance(body, dict):
        return False
    cmd = body.get("cmd")
    if isinstance(msg, Activate):
        return cmd == "activate"
    if isinstance(msg, AddTarget):
        return cmd == "target_add" and str(body.get("id")) == msg.task.id
    if cmd not in ("mission_load", None) or not isinstance(body.get("scenario"), str):
        return False
    try:
        return bool(tomllib.loads(body["scenario"]).get("name") == msg.name)
    except (tomllib.TOMLDecodeError, RecursionError):
        return False


def _known(node: MarketNode) -> set[str]:
    v, c = node.vehicle, node.coordinator
    return set(v.tasks) | set(v.rows) | v.done | set(c.specs) | c.done


class MarketCoordination:
    """One vehicle's market node and its plumbing. Every method runs on the worker thread."""

    def __init__(self, mission: Mission, vehicle_id: str, valuer: TaskValuer,
                 config: MarketConfig, *, incarnation: int = 0,
                 operator_check: OperatorCheck | None = None) -> None:
        self.mission = mission
        # None: an unauthenticated team, where relayed commands are taken as they come.
        self.operator_check = operator_check
        self.vehicle_id = vehicle_id
        self.roster = tuple(v.id for v in mission.vehicles)
        self.node = MarketNode(vehicle_id, self.roster, valuer, config, incarnation)
        self.config = config
        self._pending: list[_Pending] = []
        self._request = 0
        self.bad_messages = 0
        self.rejected: Counter[str] = Counter()  # by CodecError.reason
        self.sent = 0
        self.received = 0

    # --- operator commands -------------------------------------------------------------------
    # `proof`: the operator's signed frame the command came in (relayed with it).
    def load_mission(self, proof: bytes = b"") -> None:
        specs = tuple(spec_of(t) for t in self.mission.targets if not t.is_popup)
        ids = {s.id for s in specs}
        self._queue(op(LoadMission, name=self.mission.name, tasks=specs, proof=proof),
                    lambda n: ids <= _known(n))

    def activate(self, proof: bytes = b"") -> None:
        self._queue(op(Activate, proof=proof), lambda n: n.activated)

    def add_target(self, spec: TaskSpec, proof: bytes = b"") -> None:
        self._queue(op(AddTarget, task=spec, proof=proof), lambda n: spec.id in _known(n))

    def restore(self, claims: dict[str, tuple[int, int]], visited: list[str]) -> None:
        """Claims and visits saved before a restart (`companion.state.Progress`)."""
        self.node.vehicle.restore(claims, visited, activated=True)

    def knows(self, task_id: str) -> bool:
        """Whether this vehicle has heard of `task_id` (or is still passing it on)."""
        queued = any(isinstance(p.msg, AddTarget) and p.msg.task.id == task_id
                     for p in self._pending)
        return queued or task_id in _known(self.node)

    def _queue(self, msg: OperatorMessage, done: Callable[[MarketNode], bool]) -> None:
        self._request += 1
        self._pending.append(_Pending(replace(msg, request=self._request), done))

    # --- the 10 Hz step ----------------------------------------------------------------------
    def step(self, inbox: Sequence[bytes | tuple[str, bytes]], alive: frozenset[str] | None,
             visited: list[str], now: float, stopped_s: float = 0.0
             ) -> tuple[list[bytes], MarketView]:
        """`inbox`: market payloads heard since the last step, each with the vehicle it was
        heard from (the key expression market/<vehicle>, authenticated by its signature);
        `stopped_s`: how long this process was stopped (SIGSTOP) since the last step."""
        node = self.node
        if stopped_s > 0.0:  # first: what was heard or decided before the stop is stale
            node.resumed(now, stopped_s)
        if alive is not None:
            node.presence_changed(frozenset(a for a in alive if a in self.roster), now)
        for item in inbox:
            heard_from, data = item if isinstance(item, tuple) else (None, item)
            try:
                msg = decode(data)
            except CodecError as exc:
                self._refuse(exc.reason, str(exc))
                continue
            if heard_from is not None and msg.sender not in (heard_from, OPERATOR):
                # A member speaks for itself; only operator commands are relayed for others.
                self._refuse("wrong_sender", f"{type(msg).__name__} from {msg.sender[:64]!r} "
                             f"heard on market/{heard_from}")
                continue
            if (heard_from is not None and msg.sender == OPERATOR
                    and self.operator_check is not None):
                # (only operator commands speak for the operator)
                why = (self.operator_check(msg) if isinstance(msg, LoadMission | Activate
                                                              | AddTarget) else "wrong_sender")
                if why is not None:
                    self._refuse(why, f"{type(msg).__name__} relayed by {heard_from}: not a "
                                 "fresh operator command signed with the team key")
                    continue
            self.received += 1
            if msg.sender == self.vehicle_id:
                continue
            node.receive(msg, now)
        for t in visited:
            node.task_completed(t, now)
        out: list[bytes] = []
        self._operator(now, out)
        d = node.next_deadline()
        if d is not None and d <= now:
            node.handle_timer(now)
        acks: list[OperatorAck] = []
        for o in node.messages_to_send():
            if o.to == OPERATOR:
                if isinstance(o.msg, OperatorAck):
                    acks.append(o.msg)
                continue
            out.append(encode(o.msg))
        self.sent += len(out)
        return out, self._view(acks)

    def _refuse(self, reason: str, detail: str) -> None:
        self.bad_messages += 1
        self.rejected[reason] += 1
        n = self.rejected[reason]
        if n <= 20 or n & (n - 1) == 0:  # a flood must not flood the journal
            log.warning("refused market message: %s: %s (%d so far)", reason, detail[:160], n)

    def _operator(self, now: float, out: list[bytes]) -> None:
        keep = []
        for p in self._pending:
            if p.done(self.node):
                continue
            keep.append(p)
            if now >= p.next_s:
                p.next_s = now + self.config.heartbeat_s
                self.node.operator(p.msg, now)
                if self._relayable(p):
                    out.append(encode(p.msg))  # for the coordinator, wherever it is
        self._pending = keep

    def _relayable(self, p: _Pending) -> bool:
        """Whether the team would take this relay: always in an unauthenticated team; with a
        key only with the operator's fresh frame (a command gone stale is said once)."""
        if self.operator_check is None:
            return True
        why = self.operator_check(p.msg)
        if why is not None and p.relayed and not p.expired:
            p.expired = True
            log.warning("operator command %s not taken by the team while fresh (%s): no longer "
                        "relayed; send it again", type(p.msg).__name__, why)
        p.relayed = p.relayed or why is None
        return why is None

    def _view(self, acks: list[OperatorAck]) -> MarketView:
        node = self.node
        v = node.vehicle
        tasks = tuple(sorted(v.claims() | v.pending_release.keys()))
        specs = {t: v.tasks[t] for t in tasks if t in v.tasks}
        return MarketView(
            tasks=tasks, specs=specs, coordinator=v.coordinator,
            is_coordinator=node.is_coordinator, epoch=node.epoch, activated=node.activated,
            events=tuple(node.drain_events()), acks=tuple(acks), bad_messages=self.bad_messages,
            rejected=dict(self.rejected),
            versions={t: v.rows[t].version for t in tasks if t in v.rows},
            term_members=v.term_members, listed=v.listed, converged=v.converged)


__all__ = ["MarketCoordination", "MarketView", "Message", "market_config", "operator_check"]
