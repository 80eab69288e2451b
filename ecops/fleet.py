"""In-memory fleet harness: N market nodes on a simulated network and clock, deterministic.

Used by the tests, the benchmark and `groundstation plan`. Messages really go through the
codec (bytes are counted); each delivery gets a random delay and may be lost; partitions and
crashes cut links; every node gets a presence feed that reports a lost peer after
`presence_timeout_s` (silent: partition) or `crash_detect_s` (killed process), like zenoh
liveliness. Optional idealised kinematics move each vehicle along its valuer's route and
report visited targets. Optional plan sharing (`enable_plan_sharing`) does what the daemons'
`plan/<vehicle>` does: each flying vehicle publishes its plan with a committed part, the
peers' books (`ecops.separation.PeerPlanBook`) take or refuse it, and each planner keeps clear
of the committed parts it holds (in mission time, each vehicle's own since its activation).
Same seed, same run.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, TypeVar

import numpy as np

from ecops.geo import FloatArray
from ecops.market.codec import decode, encode
from ecops.market.config import MarketConfig
from ecops.market.messages import (
    OPERATOR,
    PROTOCOL_VERSION,
    Activate,
    AddTarget,
    LoadMission,
    Message,
    OperatorAck,
    TaskSpec,
)
from ecops.market.node import MarketNode
from ecops.market.outbox import MarketEvent
from ecops.market.valuation import TaskValuer
from ecops.mission import NE
from ecops.separation.plans import PeerPlan, PeerPlanBook

OpMsg = TypeVar("OpMsg", LoadMission, Activate, AddTarget)


@dataclass(frozen=True)
class NetConfig:
    delay_s: tuple[float, float] = (0.002, 0.02)  # uniform one-way delay
    loss: float = 0.0  # probability that one delivery is lost
    presence_timeout_s: float = 3.0  # a silent peer is reported gone this late
    crash_detect_s: float = 0.002  # a killed process is reported gone this late
    join_detect_s: float = 0.01  # a (re)appearing peer is reported this late
    fifo: bool = True  # keep each link's order (zenoh over TCP does); False: may reorder
    # Deliver addressed messages to every node, as the daemons do (one zenoh key per sender,
    # every member subscribed): a node must ignore what is meant for another.
    broadcast_all: bool = False


class Route(Protocol):
    """A valuer that can also say where the vehicle flies (for the kinematics)."""

    def route(
        self, task_ids: Iterable[str] | None = None
    ) -> tuple[tuple[str, ...], FloatArray]: ...

    def set_start(self, start_ne: NE) -> None: ...


@dataclass
class Stats:
    messages: int = 0
    bytes: int = 0
    lost: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


@dataclass(order=True)
class _Item:
    t: float
    seq: int
    kind: str = field(compare=False)
    args: tuple[object, ...] = field(compare=False)


class Fleet:
    def __init__(
        self,
        roster: Sequence[str],
        make_valuer: Callable[[str], TaskValuer],
        rng: np.random.Generator,
        config: MarketConfig | None = None,
        net: NetConfig | None = None,
    ) -> None:
        self.roster = tuple(roster)
        self.make_valuer = make_valuer
        self.rng = rng
        self.config = config or MarketConfig()
        self.net = net or NetConfig()
        self.now = 0.0
        self.valuers: dict[str, TaskValuer] = {v: make_valuer(v) for v in self.roster}
        self.nodes: dict[str, MarketNode] = {
            v: MarketNode(v, self.roster, self.valuers[v], self.config, 0) for v in self.roster
        }
        self.incarnation = dict.fromkeys(self.roster, 0)
        self.crashed: set[str] = set()
        self.frozen: set[str] = set()  # SIGSTOPped: alive, holding state, running nothing
        self._frozen_at: dict[str, float] = {}
        self._busy_until: dict[str, float] = {}  # node not running; present (see `busy`)
        self.groups: list[frozenset[str]] | None = None
        self.views: dict[str, set[str]] = {v: set() for v in self.roster}
        self.stats = Stats()
        self.events: list[tuple[str, MarketEvent]] = []
        self.acks: list[OperatorAck] = []
        self.pending_requests: set[int] = set()  # operator commands not yet acknowledged
        self.completed: dict[str, str] = {}  # task -> vehicle that visited it
        self._heap: list[_Item] = []
        self._seq = itertools.count()
        self._timer_at: dict[str, float] = {}
        self._link_t: dict[tuple[str, str], float] = {}
        self._down_since: dict[tuple[str, str], float] = {}  # link -> cut since
        self._kin: tuple[float, float, dict[str, float]] | None = None
        self._planning: tuple[float, int] | None = None
        self._flight_t: dict[str, float] = {}  # mission time of each flying vehicle
        self._sharing: tuple[float, float] | None = None
        self.plan_books: dict[str, PeerPlanBook] = {}
        self._positions: dict[str, NE] = {}
        self._specs: dict[str, TaskSpec] = {}
        self._observers: list[Callable[[Fleet, str], None]] = []
        self._taps: list[Callable[[str, Message, float], None]] = []
        self._push(0.0, "presence_all", ())
        self._requests = itertools.count(1)

    # --- scripting --------------------------------------------------------------------------
    def at(self, t: float, action: Callable[[], None]) -> None:
        self._push(t, "action", (action,))

    def crash(self, t: float, vehicle: str) -> None:
        self.at(t, lambda: self._crash(vehicle))

    def restart(self, t: float, vehicle: str) -> None:
        self.at(t, lambda: self._restart(vehicle))

    def freeze(self, t: float, vehicle: str) -> None:
        """At `t` the vehicle's process stops (SIGSTOP): it runs, hears and sends nothing; the
        others see it gone after the presence timeout. `thaw` continues it (SIGCONT)."""

        def go() -> None:
            self.frozen.add(vehicle)
            self._frozen_at[vehicle] = self.now
            self._refresh_presence()

        self.at(t, go)

    def busy(self, t: float, vehicle: str, busy_s: float) -> None:
        """From `t` for `busy_s` the vehicle's market node does not run (its daemon's worker is
        busy with a long step: planning, its own valuations) while its process and transport
        run on: the others keep seeing it present, and what is sent to it waits for the end."""

        def go() -> None:
            self._busy_until[vehicle] = self.now + busy_s

        self.at(t, go)

    def thaw(self, t: float, vehicle: str) -> None:
        def go() -> None:
            if vehicle not in self.frozen:
                return
            self.frozen.discard(vehicle)
            self._refresh_presence()
            node = self.nodes[vehicle]
            # What the daemon does: it measures the stop and tells the node, first thing.
            node.resumed(self.now, self.now - self._frozen_at.pop(vehicle, self.now))
            d = node.next_deadline()
            if d is not None and d <= self.now:
                node.handle_timer(self.now)
            self._after(vehicle)

        self.at(t, go)

    def partition(self, t: float, groups: Iterable[Iterable[str]]) -> None:
        gs = [frozenset(g) for g in groups]
        self.at(t, lambda: self._set_groups(gs))

    def heal(self, t: float) -> None:
        self.at(t, lambda: self._set_groups(None))

    def visit(self, t: float, vehicle: str, task_id: str | None = None) -> None:
        """At `t`, `vehicle` (if alive) reports it visited `task_id` (default: the first task
        it owns, if any), as its daemon does when it flies over a target."""

        def go() -> None:
            if vehicle in self.crashed:
                return
            mine = sorted(self.nodes[vehicle].owned(self.now))
            tid = task_id if task_id is not None else (mine[0] if mine else None)
            if tid is None:
                return
            self.completed.setdefault(tid, vehicle)
            self.nodes[vehicle].task_completed(tid, self.now)
            self._after(vehicle)

        self.at(t, go)

    def set_loss(self, t: float, loss: float) -> None:
        def go() -> None:
            self.net = NetConfig(
                self.net.delay_s,
                loss,
                self.net.presence_timeout_s,
                self.net.crash_detect_s,
                self.net.join_detect_s,
            )

        self.at(t, go)

    def operator(
        self, t: float, msg: LoadMission | Activate | AddTarget, retry_s: float | None = None
    ) -> None:
        """The ground station broadcasts a command to every node it can reach, and repeats it
        every `retry_s` (default: one heartbeat) until the active coordinator acknowledges."""
        req = next(self._requests)
        self.pending_requests.add(req)
        msg = replace(msg, request=req)
        every = retry_s if retry_s is not None else self.config.heartbeat_s

        def go() -> None:
            acked = {a.request for a in self.acks if a.ok}
            if req in acked:
                return
            if not set(range(1, req)) <= acked:
                # An operator sends its commands in order: wait for the earlier ones.
                self.at(self.now + every, go)
                return
            if isinstance(msg, LoadMission):
                self._specs.update({s.id: s for s in msg.tasks})
            if isinstance(msg, AddTarget):
                self._specs[msg.task.id] = msg.task
            data = encode(msg)
            for v in self.roster:
                if v not in self.crashed:
                    self._count(msg, data)
                    self._push(self.now + self._delay(), "deliver", (v, data, OPERATOR))
            self.at(self.now + every, go)

        self.at(t, go)

    def load(self, t: float, name: str, tasks: Sequence[TaskSpec]) -> None:
        self.operator(t, op(LoadMission, name=name, tasks=tuple(tasks)))

    def observe(self, fn: Callable[[Fleet, str], None]) -> None:
        """Call `fn(fleet, kind)` after every processed event (for invariant checks)."""
        self._observers.append(fn)

    def tap(self, fn: Callable[[str, Message, float], None]) -> None:
        """Call `fn(receiver, message, now)` for every message delivered to a live node."""
        self._taps.append(fn)

    def enable_kinematics(
        self, speed_mps: Mapping[str, float], visit_radius_m: float, dt_s: float = 1.0
    ) -> None:
        """Vehicles fly their valuer's route at `speed_mps` once the team is activated."""
        self._kin = (visit_radius_m, dt_s, dict(speed_mps))
        self._push(self.now + dt_s, "kinematics", ())

    def enable_planning(self, every_s: float, generations: int) -> None:
        """Every `every_s` of simulated time, each live vehicle's planner (a valuer with
        `step`, e.g. `PlannerValuer`) runs `generations` generations, as the daemon's planning
        cycle does between market messages."""
        self._planning = (every_s, generations)
        self._push(self.now + every_s, "plan", ())

    def enable_plan_sharing(self, every_s: float, commit_s: float) -> None:
        """Every `every_s` each flying vehicle whose valuer has `published_plan` (e.g.
        `PlannerValuer`) sends its plan, committed for `commit_s`, to every peer it can reach
        (with the network's delay and loss); each planner (`set_peers`) is handed the
        committed parts its book holds before it evolves (`enable_planning`). The harness's
        vehicles fly their best plan as it evolves, not a committed trajectory: the committed
        part is a promise the daemons keep (their waypoint generator) and this harness does
        not check."""
        self._sharing = (every_s, commit_s)
        self.plan_books = {v: PeerPlanBook(v) for v in self.roster}
        self._push(self.now + every_s, "share", ())

    def send_plan(self, t: float, to: str, plan: PeerPlan) -> None:
        """Deliver `plan` to `to`'s book at `t` (a test's forged, stale or malformed one)."""
        self._push(t, "plan_deliver", (to, plan))

    # --- running ----------------------------------------------------------------------------
    def run_until(self, t_end: float, stop: Callable[[Fleet], bool] | None = None) -> None:
        while self._heap and self._heap[0].t <= t_end:
            item = heapq.heappop(self._heap)
            self.now = max(self.now, item.t)
            self._process(item)
            for fn in self._observers:
                fn(self, item.kind)
            if stop is not None and stop(self):
                return
        self.now = max(self.now, t_end)

    def run_until_quiet(
        self,
        t_max: float,
        quiet_rounds: int | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> bool:
        """Run until the market has converged: nothing unassigned, no operator command pending,
        and the active coordinator has seen `quiet_rounds` rounds without a trade, the last of
        them with every member's sell offers exhausted. False if `t_max` came first, or if
        `stop()` (asked after every event, e.g. a planning budget) said to stop first."""
        q = quiet_rounds or self.config.quiet_rounds

        def done(f: Fleet) -> bool:
            c = f.coordinator()
            return (
                c is not None
                and not f.pending_requests
                and (
                    (c.coordinator.quiet >= q and c.coordinator.converged)
                    or not c.coordinator.live_tasks()
                )
                and not c.coordinator.unassigned()
                and c.coordinator.phase == "idle"
            )

        self.run_until(t_max, done if stop is None else (lambda f: done(f) or stop()))
        return done(self)

    # --- observation ------------------------------------------------------------------------
    def live(self) -> list[str]:
        return [v for v in self.roster if v not in self.crashed]

    def coordinators(self) -> list[MarketNode]:
        return [self.nodes[v] for v in self.live() if self.nodes[v].is_coordinator]

    def coordinator(self) -> MarketNode | None:
        """The active coordinator with the highest epoch (None if there is none)."""
        cs = self.coordinators()
        return max(cs, key=lambda n: n.coordinator.epoch) if cs else None

    def owners(self) -> dict[str, list[str]]:
        """task -> live vehicles actively claiming it."""
        out: dict[str, list[str]] = {}
        for v in self.live():
            for t in self.nodes[v].owned(self.now):
                out.setdefault(t, []).append(v)
        return out

    def allocation(self) -> dict[str, frozenset[str]]:
        return {v: self.nodes[v].owned(self.now) for v in self.live()}

    def team_value(self) -> float:
        """Team J by the agents' own valuations (SPEC 2.4 eq. 10)."""
        return sum(self.valuers[v].value_of(self.nodes[v].owned(self.now)) for v in self.live())

    def reachable(self, a: str, b: str) -> bool:
        if a in self.crashed or b in self.crashed:
            return False
        if a != b and (a in self.frozen or b in self.frozen):
            return False
        if self.groups is None or a == b:
            return True
        return any(a in g and b in g for g in self.groups)

    # --- internals --------------------------------------------------------------------------
    def _push(self, t: float, kind: str, args: tuple[object, ...]) -> None:
        heapq.heappush(self._heap, _Item(t, next(self._seq), kind, args))

    def _delay(self) -> float:
        lo, hi = self.net.delay_s
        return float(self.rng.uniform(lo, hi)) if hi > lo else lo

    def _count(self, msg: Message, data: bytes) -> None:
        self.stats.messages += 1
        self.stats.bytes += len(data)
        name = type(msg).__name__
        self.stats.by_type[name] = self.stats.by_type.get(name, 0) + 1

    def _process(self, item: _Item) -> None:
        if item.kind == "action":
            fn = item.args[0]
            assert callable(fn)
            fn()
        elif item.kind == "deliver":
            to, data, sender = item.args
            assert isinstance(to, str) and isinstance(data, bytes) and isinstance(sender, str)
            if sender != OPERATOR and not self.reachable(sender, to):
                return
            if to == OPERATOR:
                msg = decode(data)
                if isinstance(msg, OperatorAck):
                    self.acks.append(msg)
                    if msg.ok:
                        self.pending_requests.discard(msg.request)
                return
            if to in self.crashed or to in self.frozen:
                return
            if self._held(to, item):
                return
            msg = decode(data)
            for tap in self._taps:
                tap(to, msg, self.now)
            self.nodes[to].receive(msg, self.now)
            self._after(to)
        elif item.kind == "timer":
            (v,) = item.args
            assert isinstance(v, str)
            if v in self.crashed or v in self.frozen or self._held(v, item):
                return
            node = self.nodes[v]
            d = node.next_deadline()
            if d is not None and d <= self.now:
                node.handle_timer(self.now)
            self._after(v)
        elif item.kind == "presence":
            v, peer, present = item.args
            assert isinstance(v, str) and isinstance(peer, str)
            if v in self.crashed or v in self.frozen or self.reachable(v, peer) != present:
                return
            if not present:
                # Only a link down for the whole detection lag counts (a report scheduled by
                # an earlier, healed cut must not shorten a new one).
                lag = (
                    self.net.crash_detect_s if peer in self.crashed else self.net.presence_timeout_s
                )
                since = self._down_since.get((v, peer), self.now)
                if self.now < since + lag - 1e-9:
                    return
            view = self.views[v]
            if present == (peer in view):
                return
            (view.add if present else view.discard)(peer)
            self.nodes[v].presence_changed(frozenset(view), self.now)
            self._after(v)
        elif item.kind == "presence_all":
            self._refresh_presence(initial=True)
        elif item.kind == "kinematics":
            self._fly()
        elif item.kind == "plan":
            assert self._planning is not None
            every, gens = self._planning
            self._push(self.now + every, "plan", ())
            for v in self.live():
                step = getattr(self.valuers[v], "step", None)
                if step is None:
                    continue
                set_peers = getattr(self.valuers[v], "set_peers", None)
                if self._sharing is not None and set_peers is not None and v in self._flight_t:
                    set_peers(self.plan_books[v].paths(self._flight_t[v]))
                step(gens)
        elif item.kind == "share":
            assert self._sharing is not None
            every, commit = self._sharing
            self._push(self.now + every, "share", ())
            for v in self.live():
                publish = getattr(self.valuers[v], "published_plan", None)
                if publish is None or v not in self._flight_t or v in self.frozen:
                    continue
                plan = publish(commit)
                assert isinstance(plan, PeerPlan)
                for u in self.roster:
                    if u == v:
                        continue
                    if self.rng.random() < self.net.loss:
                        self.stats.lost += 1
                        continue
                    self._push(self.now + self._delay(), "plan_deliver", (u, plan))
        elif item.kind == "plan_deliver":
            to, plan = item.args
            assert isinstance(to, str) and isinstance(plan, PeerPlan)
            cut = plan.vehicle in self.roster and not self.reachable(plan.vehicle, to)
            if to in self.crashed or to in self.frozen or to not in self.plan_books or cut:
                return
            if to in self._flight_t:  # before its activation a vehicle takes no commitments
                self.plan_books[to].offer(plan, self._flight_t[to])

    def _held(self, v: str, item: _Item) -> bool:
        """Whether `item` for a busy node (`busy`) waits: then it is queued for the end."""
        until = self._busy_until.get(v)
        if until is None or self.now >= until:
            return False
        self._push(until, item.kind, item.args)
        return True

    def _after(self, v: str) -> None:
        node = self.nodes[v]
        for o in node.messages_to_send():
            data = encode(o.msg)
            if o.to is None or (self.net.broadcast_all and o.to != OPERATOR):
                targets = [u for u in self.roster if u != v]
            else:
                targets = [o.to]
            for u in targets:
                self._count(o.msg, data)
                if self.rng.random() < self.net.loss:
                    self.stats.lost += 1
                    continue
                t = self.now + self._delay()
                if self.net.fifo:
                    t = max(t, self._link_t.get((v, u), t))
                    self._link_t[(v, u)] = t
                self._push(t, "deliver", (u, data, v))
        for ev in node.drain_events():
            self.events.append((v, ev))
        d = node.next_deadline()
        if d is not None and self._timer_at.get(v) != d:
            self._timer_at[v] = d
            self._push(max(d, self.now), "timer", (v,))

    def _refresh_presence(self, initial: bool = False) -> None:
        for a in self.roster:
            for b in self.roster:
                if a == b or self.reachable(a, b):
                    self._down_since.pop((a, b), None)
                else:
                    self._down_since.setdefault((a, b), self.now)
        for v in self.live():
            truth = {u for u in self.roster if self.reachable(v, u)}
            if initial and not self.views[v]:
                self.views[v] = truth
                self.nodes[v].presence_changed(frozenset(truth), self.now)
                self._after(v)
                continue
            for u in sorted(truth - self.views[v]):
                self._push(self.now + self.net.join_detect_s, "presence", (v, u, True))
            for u in sorted(self.views[v] - truth):
                lag = self.net.crash_detect_s if u in self.crashed else self.net.presence_timeout_s
                self._push(self.now + lag, "presence", (v, u, False))

    def _crash(self, v: str) -> None:
        if v in self.crashed:
            return
        self.crashed.add(v)
        self._refresh_presence()

    def _restart(self, v: str) -> None:
        if v not in self.crashed:
            return
        self.crashed.discard(v)
        self.incarnation[v] += 1
        self.valuers[v] = self.make_valuer(v)
        self.nodes[v] = MarketNode(
            v, self.roster, self.valuers[v], self.config, self.incarnation[v]
        )
        self.views[v] = set()
        self._timer_at.pop(v, None)
        self._refresh_presence(initial=True)
        self._refresh_presence()

    def _set_groups(self, groups: list[frozenset[str]] | None) -> None:
        self.groups = groups
        self._refresh_presence()

    def _fly(self) -> None:
        assert self._kin is not None
        radius, dt, speeds = self._kin
        self._push(self.now + dt, "kinematics", ())
        for v in self.live():
            node = self.nodes[v]
            val = self.valuers[v]
            if not node.activated:
                continue
            advance = getattr(val, "advance_to", None)
            if advance is not None:
                # A real planner: the vehicle flies its best plan (re-rooted as it goes), in
                # mission time (0 at activation, as target windows count).
                self._flight_t[v] = self._flight_t.get(v, 0.0) + dt
                for t in advance(self._flight_t[v]):
                    if t in node.owned(self.now):
                        self.completed.setdefault(t, v)
                        node.task_completed(t, self.now)
                self._after(v)
                continue
            if not hasattr(val, "route"):
                continue
            route_fn: Route = val  # type: ignore[assignment]
            _, path = route_fn.route(node.owned(self.now))
            if len(path) < 2:
                continue
            pos = self._advance(path, speeds[v] * dt)
            route_fn.set_start((float(pos[0]), float(pos[1])))
            for t in sorted(node.owned(self.now)):
                spec = node.vehicle.tasks.get(t)
                if (
                    spec is not None
                    and np.hypot(spec.north_m - pos[0], spec.east_m - pos[1]) <= radius
                ):
                    self.completed.setdefault(t, v)
                    node.task_completed(t, self.now)
            self._after(v)

    @staticmethod
    def _advance(path: FloatArray, dist: float) -> FloatArray:
        for a, b in itertools.pairwise(path):
            seg = float(np.hypot(*(b - a)))
            if seg >= dist and seg > 0.0:
                return np.asarray(a + (b - a) * (dist / seg), float)
            dist -= seg
        return np.asarray(path[-1], float)


def op(cls: type[OpMsg], **body: Any) -> OpMsg:
    """Build an operator message (sender = groundstation, no epoch)."""
    msg = cls(
        version=PROTOCOL_VERSION, sender=OPERATOR, epoch=0, round=0, phase="operator", **body
    )
    return msg
