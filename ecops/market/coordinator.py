"""The coordinator agent: runs the allocation table, the auctions and the trading rounds.

Every vehicle runs one; only the elected one is active (see `election`). A standby keeps a
shadow of the newest table, task specs and completed tasks it has heard, so it can take over.

Active coordinator, per round (every phase has a time limit and closes early once every
expected vehicle has answered):
- `sync` (new term only): collect state reports, merge claims by version, publish the table.
- `alloc`: broadcast the unassigned tasks; each member bids for one; award greedily by price
  (one task per vehicle per round); repeat until nothing is unassigned.
- `sell` -> `buy` -> `confirm` -> `transfer`: sell bids become market items; each member bids on
  at most one; the best bid above reserve is provisionally awarded; every vehicle named
  confirms (or retracts) and reports its exact J_v change; trades are grouped into connected
  groups of vehicles and a group goes through only if all confirmed and the sum of their
  changes exceeds `min_gain`; the table after the transfers is broadcast.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from ecops.market.config import MarketConfig
from ecops.market.election import epoch_owner, next_epoch
from ecops.market.messages import (
    OPERATOR,
    PROTOCOL_VERSION,
    Activate,
    AddTarget,
    AuctionBid,
    AuctionCall,
    AuctionResult,
    Award,
    BuyBid,
    Confirm,
    CoordinatorBroadcast,
    CoordinatorClaim,
    EpochNotice,
    FinalResults,
    Heartbeat,
    InitialResults,
    LoadMission,
    MarketItems,
    Member,
    Message,
    OperatorAck,
    Ownership,
    Phase,
    SellBid,
    SellRequest,
    StateReport,
    TableBroadcast,
    TaskDone,
    TaskSpec,
    TradeItem,
)
from ecops.market.outbox import MarketEvent, Outgoing

log = logging.getLogger(__name__)

VehicleMessage = StateReport | AuctionBid | SellBid | BuyBid | Confirm | TaskDone
OperatorMessage = LoadMission | Activate | AddTarget


class CoordinatorAgent:
    def __init__(
        self,
        vehicle_id: str,
        roster: Sequence[str],
        config: MarketConfig,
        incarnation: int = 0,
    ) -> None:
        self.id = vehicle_id
        self.incarnation = incarnation
        self.roster = tuple(roster)
        self.index = self.roster.index(vehicle_id)
        self.config = config
        self.active = False
        self.epoch = 0
        self.max_epoch_seen = 0
        self.view: frozenset[str] = frozenset({vehicle_id})
        self.members: dict[str, int] = {}
        self.rows: dict[str, Ownership] = {}
        self.specs: dict[str, TaskSpec] = {}
        self.done: set[str] = set()
        self.activated = False
        self.mission = ""
        self.seq = 0
        self.round = 0
        self.phase: Phase = "idle"
        self.deadline: float | None = None
        self.quiet = 0
        self.trading_rounds = 0  # completed trading rounds in this term
        # The last round had no trade and every member had offered all it would sell.
        self.converged = False
        self._exhausted = False
        self._answers: dict[str, VehicleMessage] = {}
        self._expect_confirm: set[str] = set()
        self._items: dict[int, TradeItem] = {}
        self._awards: dict[int, Award] = {}
        self._last_sent = float("-inf")
        self._out: list[Outgoing] = []
        self._events: list[MarketEvent] = []

    # --- outputs ----------------------------------------------------------------------------
    def messages_to_send(self) -> list[Outgoing]:
        out, self._out = self._out, []
        return out

    def drain_events(self) -> list[MarketEvent]:
        ev, self._events = self._events, []
        return ev

    def next_deadline(self) -> float | None:
        if not self.active:
            return None
        beat = self._last_sent + self.config.heartbeat_s
        return beat if self.deadline is None else min(self.deadline, beat)

    def unassigned(self) -> list[str]:
        return sorted(
            t for t in self.live_tasks() if self.rows.get(t) is None or self.rows[t].owner is None
        )

    def live_tasks(self) -> set[str]:
        return set(self.specs) - self.done

    # --- standby: listen to whoever coordinates ---------------------------------------------
    def observe(self, msg: CoordinatorBroadcast, now: float) -> None:
        """A coordinator broadcast was heard (ours included): keep the shadow, step down."""
        if msg.epoch == 0 or epoch_owner(msg.epoch, self.roster) != msg.sender:
            return
        if msg.epoch < self.max_epoch_seen or (self.active and msg.epoch <= self.epoch):
            return
        if self.active and msg.epoch > self.epoch:
            log.info("%s steps down: epoch %d > %d", self.id, msg.epoch, self.epoch)
            self._event(now, "coordinator_stepped_down", epoch=self.epoch, newer=msg.epoch)
            self.active = False
            self.phase, self.deadline = "idle", None
        self.max_epoch_seen = msg.epoch
        self.round = max(self.round, msg.round)
        if isinstance(msg, TableBroadcast):
            self.rows = {r.task_id: r for r in msg.table}
            self.done |= set(msg.done)
            self.activated = self.activated or msg.activated
            self.mission = msg.mission or self.mission
        if isinstance(msg, AuctionCall | MarketItems):
            for s in msg.tasks:
                self.specs.setdefault(s.id, s)

    def resign(self, now: float, silent_s: float) -> None:
        """End this term without a successor in sight: the agent was not running for
        `silent_s` (longer than the team needs to see it gone), so the team may follow a newer
        term already."""
        if not self.active:
            return
        log.info("%s resigns epoch %d: silent for %.1f s", self.id, self.epoch, silent_s)
        self._event(now, "coordinator_resigned", epoch=self.epoch, silent_s=silent_s)
        self.active = False
        self.phase, self.deadline = "idle", None
        self._answers = {}

    @property
    def last_sent(self) -> float:
        """When this agent last broadcast (-inf: never)."""
        return self._last_sent

    def learn_specs(self, specs: Sequence[TaskSpec]) -> None:
        for s in specs:
            self.specs.setdefault(s.id, s)

    # --- membership and election ------------------------------------------------------------
    def presence_changed(self, alive: frozenset[str], now: float) -> None:
        self.view = frozenset(v for v in alive if v in self.roster) | {self.id}
        if not self.active:
            return
        lost = sorted(set(self.members) - self.view)
        for v in lost:
            del self.members[v]
            orphans = sorted(t for t, r in self.rows.items() if r.owner == v)
            for t in orphans:
                self._set_owner(t, None)
            self.converged = False
            self._event(now, "vehicle_lost", vehicle=v, tasks=orphans)
        if lost and self.phase == "idle":
            self.deadline = now  # auction the orphans at once
        self._maybe_close(now)

    def claim(self, now: float) -> None:
        """Become the active coordinator with a fresh epoch (the election rule said so)."""
        self.epoch = next_epoch(self.max_epoch_seen, self.index, len(self.roster))
        self.max_epoch_seen = self.epoch
        self.active = True
        self.members = {}
        self.seq = 0
        self.quiet = 0
        self.trading_rounds = 0
        self.converged = self._exhausted = False
        self._answers = {}
        self.phase = "sync"
        self.deadline = now + self.config.phase_limit_s
        log.info("%s coordinates epoch %d", self.id, self.epoch)
        self._event(now, "coordinator_elected", coordinator=self.id, epoch=self.epoch)
        self._broadcast(now, CoordinatorClaim, deadline_s=self.deadline)

    # --- inputs -----------------------------------------------------------------------------
    def receive(self, msg: Message, now: float) -> None:
        if not self.active:
            return
        if isinstance(msg, LoadMission | Activate | AddTarget):
            self._operator(msg, now)
            return
        if isinstance(msg, EpochNotice):
            if msg.addressee is not None and msg.addressee != self.id:
                return  # meant for another (stale) coordinator
            # (equal: we claimed an epoch a follower saw our former incarnation hold)
            if msg.epoch >= self.epoch and msg.sender in self.view:
                # Part of the team follows a newer term we never heard: start one above it
                # (whoever holds that term steps down when it hears ours).
                log.info("%s re-claims above epoch %d (from %s)", self.id, msg.epoch, msg.sender)
                self.max_epoch_seen = max(self.max_epoch_seen, msg.epoch)
                self.claim(now)
            return
        if not isinstance(msg, VehicleMessage) or msg.epoch != self.epoch:
            return  # stale or foreign: changes nothing
        if msg.sender not in self.view:
            return
        if isinstance(msg, TaskDone):
            self._task_done(msg.task_id, msg.sender, now)
            return
        if isinstance(msg, StateReport):
            self._report(msg, now)
            return
        if msg.round != self.round or msg.phase != self.phase or msg.sender in self._answers:
            return
        if msg.sender not in self.members:
            return
        want: dict[Phase, type] = {
            "alloc": AuctionBid,
            "sell": SellBid,
            "buy": BuyBid,
            "confirm": Confirm,
        }
        if want.get(self.phase) is not type(msg):
            return
        if self.phase == "confirm" and msg.sender not in self._expect_confirm:
            return
        self._answers[msg.sender] = msg
        self._maybe_close(now)

    def handle_timer(self, now: float) -> None:
        if not self.active:
            return
        for _ in range(64):  # every close sets a later deadline or waits for answers
            if self.deadline is None or now < self.deadline:
                break
            self._close(now)
        if self.active and now >= self._last_sent + self.config.heartbeat_s:
            self._broadcast(now, Heartbeat, **self._table())

    # --- phases -----------------------------------------------------------------------------
    def _expected(self) -> set[str]:
        if self.phase == "sync":
            return set(self.view)
        live = set(self.members) & self.view
        if self.phase == "confirm":
            return self._expect_confirm & live
        return live

    def _maybe_close(self, now: float) -> None:
        if self.phase in ("idle", "transfer") or self.deadline is None:
            return
        if self._expected() <= set(self._answers):
            self._close(now)

    def _close(self, now: float) -> None:
        phase = self.phase
        if phase == "sync":
            self._merge_reports(now)
            self._broadcast(now, Heartbeat, **self._table())
            self._start_round(now)
        elif phase == "alloc":
            self._close_alloc(now)
            self._start_round(now)
        elif phase == "sell":
            self._close_sell(now)
        elif phase == "buy":
            self._close_buy(now)
        elif phase == "confirm":
            self._close_confirm(now)
        else:  # idle: the gap is over
            self._start_round(now)

    def _enter(self, phase: Phase, now: float) -> float:
        self.phase = phase
        self._answers = {}
        self.deadline = now + self.config.phase_limit_s
        return self.deadline

    def _start_round(self, now: float) -> None:
        live = set(self.members) & self.view
        if not live or not self.live_tasks():
            if self.phase == "alloc":
                self._broadcast(now, AuctionResult, **self._table())
            self.phase, self.deadline = "idle", now + self.config.round_gap_s
            return
        self.round += 1
        todo = self.unassigned()
        if todo:
            self.converged = False  # new or orphaned tasks: the market changes
            deadline = self._enter("alloc", now)
            tasks = tuple(self.specs[t] for t in todo)
            self._broadcast(now, AuctionCall, tasks=tasks, deadline_s=deadline, **self._table())
        else:
            deadline = self._enter("sell", now)
            self._broadcast(now, SellRequest, deadline_s=deadline, **self._table())

    def _close_alloc(self, now: float) -> None:
        # Greedy by price over every (vehicle, task) price heard: at most one task per
        # vehicle and one owner per task. A vehicle's prices are all from the holding it had
        # when it bid, and it wins at most one task a round, so every award is at the price
        # its winner put on it. With one award a round this is the sequential auction (the
        # best bid of all wins: always a vehicle's own best); with more, a vehicle outbid on
        # its best task may still take its next best.
        bids = sorted(
            (-price, self.roster.index(v), v, t)
            for v, b in self._answers.items()
            if isinstance(b, AuctionBid) and b.task_id is not None
            for t, price in ((b.task_id, b.price), *((a.task_id, a.price) for a in b.also))
        )
        awarded: dict[str, str] = {}
        for _, _, v, t in bids:
            if t is None or t in awarded.values() or v in awarded or t not in self.unassigned():
                continue
            if v not in self.members or v not in self.view:
                continue
            awarded[v] = t
            self._set_owner(t, v)
            if len(awarded) == self.config.alloc_awards_per_round:
                break
        if awarded:
            self._event(now, "allocation", round=self.round, awards=dict(sorted(awarded.items())))

    def _close_sell(self, now: float) -> None:
        self._items = {}
        live = set(self.members) & self.view
        self._exhausted = live <= set(self._answers) and all(
            isinstance(b, SellBid) and b.exhausted for b in self._answers.values()
        )
        for v in sorted(self._answers, key=self.roster.index):
            bid = self._answers[v]
            if not isinstance(bid, SellBid) or not bid.task_ids:
                continue
            if all(self._owner(t) == v for t in bid.task_ids):
                k = len(self._items)
                self._items[k] = TradeItem(
                    item_id=k, seller=v, task_ids=bid.task_ids, reserve=bid.reserve
                )
        if not self._items:
            self._finish_round(now, ())
            return
        deadline = self._enter("buy", now)
        ids = sorted({t for it in self._items.values() for t in it.task_ids})
        self._broadcast(
            now,
            MarketItems,
            items=tuple(self._items.values()),
            tasks=tuple(self.specs[t] for t in ids if t in self.specs),
            deadline_s=deadline,
        )

    def _close_buy(self, now: float) -> None:
        best: dict[int, tuple[float, int, str]] = {}
        for v, bid in self._answers.items():
            if not isinstance(bid, BuyBid) or bid.item_id is None:
                continue
            item = self._items.get(bid.item_id)
            if item is None or item.seller == v or bid.price - item.reserve <= self.config.min_gain:
                continue
            key = (bid.price, -self.roster.index(v), v)
            if bid.item_id not in best or key > best[bid.item_id]:
                best[bid.item_id] = key
        self._awards = {
            k: Award(item_id=k, buyer=b[2], price=b[0]) for k, b in sorted(best.items())
        }
        if not self._awards:
            self._finish_round(now, ())
            return
        self._expect_confirm = {a.buyer for a in self._awards.values()} | {
            self._items[k].seller for k in self._awards
        }
        deadline = self._enter("confirm", now)
        self._broadcast(
            now, InitialResults, awards=tuple(self._awards.values()), deadline_s=deadline
        )

    def _close_confirm(self, now: float) -> None:
        # Group trades that share a vehicle: their J changes are only exact together.
        parent = {v: v for v in self._expect_confirm}

        def find(v: str) -> str:
            while parent[v] != v:
                v = parent[v]
            return v

        for k, a in self._awards.items():
            parent[find(a.buyer)] = find(self._items[k].seller)
        groups: dict[str, list[int]] = {}
        for k, a in sorted(self._awards.items()):
            groups.setdefault(find(a.buyer), []).append(k)
        moved: list[int] = []
        for root in sorted(groups):
            ks = groups[root]
            names = {self._awards[k].buyer for k in ks} | {self._items[k].seller for k in ks}
            answers = [self._answers.get(v) for v in sorted(names)]
            ok = all(
                isinstance(a, Confirm) and self._sound(v, a)
                for v, a in zip(sorted(names), answers, strict=True)
            )
            ok = ok and all(v in self.members and v in self.view for v in names)
            ok = ok and all(
                self._owner(t) == self._items[k].seller for k in ks for t in self._items[k].task_ids
            )
            gain = sum(a.delta_j for a in answers if isinstance(a, Confirm))
            if not ok or gain <= self.config.min_gain:
                # The whole group would not raise J: take the best trades that share no vehicle,
                # each priced exactly by its two parties' stand-alone changes.
                singles = self._single_trades(ks)
                if not singles:
                    self._event(now, "trade_rejected", round=self.round, items=ks, gain=gain)
                    continue
                ks = [k for k, _ in singles]
                gain = sum(g for _, g in singles)
                names = {self._awards[k].buyer for k in ks} | {self._items[k].seller for k in ks}
            before = {
                v: sorted(t for t, r in self.rows.items() if r.owner == v) for v in sorted(names)
            }
            for k in ks:
                for t in self._items[k].task_ids:
                    self._set_owner(t, self._awards[k].buyer)
            after = {
                v: sorted(t for t, r in self.rows.items() if r.owner == v) for v in sorted(names)
            }
            moved.extend(ks)
            self._event(
                now,
                "trade",
                round=self.round,
                gain=gain,
                items=[
                    {
                        "seller": self._items[k].seller,
                        "buyer": self._awards[k].buyer,
                        "tasks": list(self._items[k].task_ids),
                    }
                    for k in ks
                ],
                before=before,
                after=after,
            )
        self._finish_round(now, tuple(sorted(moved)))

    def _sound(self, v: str, a: Message | None) -> bool:
        """An acceptance valued from exactly what the table gives `v` (else its J change is
        not the team's)."""
        if not isinstance(a, Confirm) or not a.accept:
            return False
        return set(a.holding) == {
            t for t, r in self.rows.items() if r.owner == v and t not in self.done
        }

    def _single_trades(self, ks: list[int]) -> list[tuple[int, float]]:
        def single(v: str, k: int) -> float | None:
            a = self._answers.get(v)
            if not isinstance(a, Confirm) or not self._sound(v, a) or v not in self.members:
                return None
            return next((d.delta_j for d in a.singles if d.item_id == k), None)

        cands: list[tuple[float, int]] = []
        for k in ks:
            seller, buyer = self._items[k].seller, self._awards[k].buyer
            ds, db = single(seller, k), single(buyer, k)
            if ds is None or db is None or buyer not in self.view or seller not in self.view:
                continue
            if any(self._owner(t) != seller for t in self._items[k].task_ids):
                continue
            if ds + db > self.config.min_gain:
                cands.append((ds + db, k))
        used: set[str] = set()
        picked: list[tuple[int, float]] = []
        for g, k in sorted(cands, key=lambda c: (-c[0], c[1])):
            pair = {self._items[k].seller, self._awards[k].buyer}
            if not pair & used:
                used |= pair
                picked.append((k, g))
        return sorted(picked)

    def _finish_round(self, now: float, moved: tuple[int, ...]) -> None:
        self.phase = "transfer"
        self._answers = {}
        self.trading_rounds += 1
        self.quiet = 0 if moved else self.quiet + 1
        self.converged = not moved and self._exhausted
        self._broadcast(now, FinalResults, transferred=moved, **self._table())
        self._event(now, "round", round=self.round, trades=len(moved), quiet=self.quiet)
        self.phase = "idle"
        self.deadline = now if moved else now + self.config.round_gap_s

    # --- table ------------------------------------------------------------------------------
    def _owner(self, t: str) -> str | None:
        r = self.rows.get(t)
        return None if r is None or t in self.done else r.owner

    def _set_owner(self, t: str, owner: str | None) -> None:
        self.seq += 1
        self.rows[t] = Ownership(task_id=t, owner=owner, epoch=self.epoch, seq=self.seq)

    def _table(self) -> dict[str, object]:
        return {
            "table_seq": self.seq,
            "table": tuple(self.rows[t] for t in sorted(self.rows) if t not in self.done),
            "done": tuple(sorted(self.done)),
            "activated": self.activated,
            "mission": self.mission,
            "converged": self.converged,
        }

    def _merge_reports(self, now: float) -> None:
        reports = {v: r for v, r in self._answers.items() if isinstance(r, StateReport)}
        best: dict[str, tuple[tuple[int, int], str | None]] = {}
        for t, row in self.rows.items():
            silent = row.owner is not None and row.owner in self.view and row.owner not in reports
            best[t] = (row.version, row.owner) if silent else ((-1, -1), None)
        for v in sorted(reports, key=self.roster.index):
            r = reports[v]
            self.members[v] = r.incarnation
            self.mission = self.mission or r.mission
            if r.mission in ("", self.mission):  # not tasks of an older mission
                self.learn_specs(r.tasks)
            self.done |= set(r.done)
            for c in r.claims:
                if c.version > best.get(c.task_id, ((-1, -1), None))[0]:
                    best[c.task_id] = (c.version, v)
        self.rows = {}
        for t in sorted(self.live_tasks()):
            self._set_owner(t, best.get(t, ((-1, -1), None))[1])
        self._event(now, "term_synced", epoch=self.epoch, members=sorted(self.members))

    def _report(self, msg: StateReport, now: float) -> None:
        if self.phase == "sync":
            if msg.sender not in self._answers:
                self._answers[msg.sender] = msg
                self._maybe_close(now)
            return
        if self.members.get(msg.sender) == msg.incarnation:
            return  # a late duplicate: the member's claims are already in the table
        # A vehicle (re)joins: what it no longer claims is free, its newer claims win.
        self.mission = self.mission or msg.mission
        if msg.mission in ("", self.mission):  # not tasks of an older mission
            self.learn_specs(msg.tasks)
        self.done |= set(msg.done)
        claimed = {c.task_id: c.version for c in msg.claims}
        for t, row in sorted(self.rows.items()):
            if row.owner == msg.sender and t not in claimed:
                self._set_owner(t, None)
        for t, ver in sorted(claimed.items()):
            cur = self.rows.get(t)
            if cur is not None and cur.owner != msg.sender and ver > cur.version:
                self._set_owner(t, msg.sender)
        self.members[msg.sender] = msg.incarnation
        self.converged = False  # a new member: trades with it have not been tried
        self._event(now, "vehicle_joined", vehicle=msg.sender, incarnation=msg.incarnation)
        self._broadcast(now, Heartbeat, **self._table())  # the table changed between rounds
        if self.phase == "idle" and self.unassigned():
            self.deadline = now

    def _task_done(self, t: str, by: str, now: float) -> None:
        if t in self.done:
            return
        self.done.add(t)
        self.rows.pop(t, None)
        self.seq += 1
        self._event(now, "task_done", task=t, vehicle=by)
        self._broadcast(now, Heartbeat, **self._table())  # the table changed between rounds

    # --- operator ---------------------------------------------------------------------------
    def _operator(self, msg: OperatorMessage, now: float) -> None:
        if isinstance(msg, LoadMission) and (
            msg.name == self.mission and {s.id for s in msg.tasks} <= set(self.specs)
        ):
            self._ack(True, f"mission {msg.name} already loaded", msg.request)
            return
        if isinstance(msg, LoadMission):
            self.mission = msg.name
            self.specs = {s.id: s for s in msg.tasks}
            self.done = set()
            self.rows = {}
            for t in sorted(self.specs):
                self._set_owner(t, None)
            detail = f"mission {msg.name}: {len(msg.tasks)} targets"
        elif isinstance(msg, AddTarget):
            if msg.task.id in self.specs:
                self._ack(
                    msg.task == self.specs[msg.task.id], f"target {msg.task.id} known", msg.request
                )
                return
            self.specs[msg.task.id] = msg.task
            self._set_owner(msg.task.id, None)
            detail = f"target {msg.task.id} added"
        elif self.activated:
            # Relays repeat the operator's Activate until it is acknowledged: each copy is
            # answered, but the activation happened once (one event, one table broadcast).
            self._ack(True, "already activated", msg.request)
            return
        else:
            self.activated = True
            detail = "activated"
            self._broadcast(now, Heartbeat, **self._table())
        self._event(now, "operator", detail=detail)
        self._ack(True, detail, msg.request)
        if self.phase == "idle":
            self.deadline = now

    def _ack(self, ok: bool, detail: str, request: int) -> None:
        self._out.append(
            Outgoing(
                OPERATOR,
                OperatorAck(
                    version=PROTOCOL_VERSION,
                    sender=self.id,
                    epoch=self.epoch,
                    round=self.round,
                    phase="operator",
                    ok=ok,
                    detail=detail[:200],
                    request=request,
                ),
            )
        )

    # --- plumbing ---------------------------------------------------------------------------
    def _broadcast(self, now: float, cls: type, **body: object) -> None:
        members = tuple(
            Member(id=v, incarnation=self.members[v])
            for v in self.roster
            if v in self.members and v in self.view
        )
        msg = cls(
            version=PROTOCOL_VERSION,
            sender=self.id,
            epoch=self.epoch,
            round=self.round,
            phase=self.phase,
            members=members,
            current_seq=self.seq,
            incarnation=self.incarnation,
            **body,
        )
        self._last_sent = now
        self._out.append(Outgoing(None, msg))

    def _event(self, now: float, kind: str, **data: object) -> None:
        self._events.append(MarketEvent(now, kind, data))
