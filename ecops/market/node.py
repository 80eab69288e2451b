"""`MarketNode`: the market side of one vehicle's daemon (its vehicle agent + coordinator agent).

This is what the companion daemon and the fleet harness drive. Same sans-I/O shape as the
agents: `receive(msg, now)`, `presence_changed(alive, now)`, `handle_timer(now)`,
`task_completed(task_id, now)`, then `messages_to_send()` and `next_deadline()`. Messages
between the two local agents are delivered inside the node at once (never on the network).
"""

from __future__ import annotations

from collections.abc import Sequence

from ecops.market.config import MarketConfig
from ecops.market.coordinator import CoordinatorAgent
from ecops.market.election import should_claim
from ecops.market.messages import (
    OPERATOR,
    Activate,
    AddTarget,
    CoordinatorBroadcast,
    LoadMission,
    Message,
)
from ecops.market.outbox import MarketEvent, Outgoing
from ecops.market.valuation import TaskValuer
from ecops.market.vehicle_agent import VehicleAgent


class MarketNode:
    def __init__(
        self,
        vehicle_id: str,
        roster: Sequence[str],
        valuer: TaskValuer,
        config: MarketConfig | None = None,
        incarnation: int = 0,
    ) -> None:
        cfg = config or MarketConfig()
        self.id = vehicle_id
        self.roster = tuple(roster)
        self.config = cfg
        self.vehicle = VehicleAgent(vehicle_id, roster, valuer, cfg, incarnation)
        self.coordinator = CoordinatorAgent(vehicle_id, roster, cfg, incarnation)
        self.alive: frozenset[str] = frozenset({vehicle_id})
        self._listen_until: float | None = None  # set by the first presence report
        self._listen_over = False
        self._out: list[Outgoing] = []

    # --- state other parts read -------------------------------------------------------------
    @property
    def is_coordinator(self) -> bool:
        return self.coordinator.active

    @property
    def epoch(self) -> int:
        return self.vehicle.epoch

    @property
    def activated(self) -> bool:
        return self.vehicle.activated or self.coordinator.activated

    def owned(self, now: float) -> frozenset[str]:
        return self.vehicle.owned(now)

    def snapshot(self) -> tuple[object, ...]:
        """Everything that decides this node's future behaviour (for tests: a stale message
        must leave it unchanged)."""
        v, c = self.vehicle, self.coordinator
        return (
            v.epoch,
            v.coordinator,
            v.coordinator_incarnation,
            tuple(sorted(v.rows.items())),
            v.table_seq,
            v.seen_seq,
            v.listed,
            v.lease_until,
            tuple(sorted(v.pending_release.items())),
            tuple(sorted(v.done)),
            tuple(sorted(v.tasks)),
            v.activated,
            tuple(sorted(v._market)),
            v._my_bid,
            c.active,
            c.epoch,
            c.max_epoch_seen,
            tuple(sorted(c.members.items())),
            tuple(sorted(c.rows.items())),
            tuple(sorted(c.specs)),
            tuple(sorted(c.done)),
            c.seq,
            c.round,
            c.phase,
            c.deadline,
            tuple(sorted(c._answers)),
            c.activated,
        )

    # --- inputs -----------------------------------------------------------------------------
    def receive(self, msg: Message, now: float) -> None:
        self._dispatch(msg, now)
        self._settle(now)

    def presence_changed(self, alive: frozenset[str], now: float) -> None:
        self.alive = frozenset(alive) | {self.id}
        if self._listen_until is None:
            # Listen before claiming: a (re)started node must first hear any running term.
            self._listen_until = now + 1.5 * self.config.heartbeat_s
        self.coordinator.presence_changed(self.alive, now)
        self._settle(now)

    def handle_timer(self, now: float) -> None:
        self.vehicle.handle_timer(now)
        self.coordinator.handle_timer(now)
        self._settle(now)

    def task_completed(self, task_id: str, now: float) -> None:
        self.vehicle.task_completed(task_id, now)
        self._settle(now)

    def resumed(self, now: float, stopped_s: float) -> None:
        """The process running this node was stopped (SIGSTOP, a hung host) for `stopped_s`,
        as its adapter measured (a market step that merely took long is not a stop: the
        transport ran on meanwhile). Longer than the presence timeout, the team has seen it gone
        and may follow a newer term with this vehicle's tasks re-auctioned: the node resigns its
        term, suspends its claims (reported, by version, to the next term it hears) and listens
        for two presence timeouts (about one for the transport to see it back, then its
        coordinator speaks within a heartbeat) before it may claim again. So it rejoins instead
        of flying, or handing out, tasks that are someone else's by now."""
        if stopped_s <= self.config.presence_timeout_s:
            return
        self.coordinator.resign(now, stopped_s)
        self.vehicle.forget_term()
        self._listen_until = now + 2.0 * self.config.presence_timeout_s
        self._listen_over = False
        self._settle(now)

    def operator(self, msg: LoadMission | Activate | AddTarget, now: float) -> None:
        """An operator command that reached this node (only an active coordinator acts)."""
        self.receive(msg, now)

    # --- outputs ----------------------------------------------------------------------------
    def messages_to_send(self) -> list[Outgoing]:
        out, self._out = self._out, []
        return out

    def next_deadline(self) -> float | None:
        ds = [
            d
            for d in (self.vehicle.next_deadline(), self.coordinator.next_deadline())
            if d is not None
        ]
        if (
            self._listen_until is not None
            and not self._listen_over
            and self.vehicle.coordinator is None
        ):
            ds.append(self._listen_until)
        c = self.vehicle.coordinator
        if c is not None and c != self.id and not self.coordinator.active:
            ds.append(self.vehicle.last_heard + self.config.term_silence_s)
        return min(ds) if ds else None

    def drain_events(self) -> list[MarketEvent]:
        return self.coordinator.drain_events()

    # --- internals --------------------------------------------------------------------------
    def _dispatch(self, msg: Message, now: float) -> None:
        if isinstance(msg, CoordinatorBroadcast):
            self.coordinator.observe(msg, now)
            self.vehicle.receive(msg, now)
        else:
            self.coordinator.receive(msg, now)

    def _followed(self, now: float) -> str | None:
        """The coordinator this node follows, unless its term has been silent for
        `MarketConfig.term_silence_s` (it restarted faster than the presence feed noticed, or
        hangs): then none."""
        c = self.vehicle.coordinator
        if c is None or c == self.id:
            return c
        if now >= self.vehicle.last_heard + self.config.term_silence_s:
            return None
        return c

    def _listening(self, now: float) -> bool:
        """Still in the listen-first window (only while following no term)."""
        if self._listen_until is None or self.vehicle.coordinator is not None:
            return False
        if now >= self._listen_until:
            self._listen_over = True
        return not self._listen_over

    def _settle(self, now: float) -> None:
        """Run the election rule and deliver local messages until nothing is left."""
        for _ in range(1000):
            if (
                not self.coordinator.active
                and self._listen_until is not None
                and not self._listening(now)
                and should_claim(self.id, self.roster, self.alive, self._followed(now))
            ):
                self.coordinator.learn_specs(list(self.vehicle.tasks.values()))
                self.coordinator.claim(now)
            batch = self.coordinator.messages_to_send() + self.vehicle.messages_to_send()
            if not batch:
                return
            for o in batch:
                if o.to is None:
                    self._out.append(o)
                    self._dispatch(o.msg, now)
                elif o.to == self.id:
                    self._dispatch(o.msg, now)
                elif o.to != OPERATOR or self.coordinator.active:
                    self._out.append(o)
        raise RuntimeError("market node did not settle")  # a protocol bug, never input
