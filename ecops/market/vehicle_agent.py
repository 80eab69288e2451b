"""The vehicle agent: one vehicle's side of the market (bids, confirmations, its claims).

Ownership model: the active coordinator's allocation table is the only authority. A vehicle's
*claims* are the table rows naming it, taken from the newest table of its current term, minus
tasks it has agreed to sell in an unfinished trade. Claims are *active* only while
(1) the vehicle follows a term and has applied a table of it that lists it as a member
(with its incarnation), and (2) its lease is fresh: a broadcast listing it arrived within
`claim_lease_s`. The lease is no longer than the presence timeout, so by the time a coordinator
gives a silent vehicle's tasks to others, that vehicle has stopped claiming them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TypeVar

from ecops.market.config import MarketConfig
from ecops.market.election import epoch_owner
from ecops.market.messages import (
    PROTOCOL_VERSION,
    AuctionBid,
    AuctionCall,
    BuyBid,
    Confirm,
    CoordinatorBroadcast,
    EpochNotice,
    FinalResults,
    InitialResults,
    ItemDelta,
    MarketItems,
    Member,
    Ownership,
    Phase,
    SellBid,
    SellRequest,
    StateReport,
    TableBroadcast,
    TaskDone,
    TaskPrice,
    TaskSpec,
)
from ecops.market.outbox import Outgoing
from ecops.market.tasks import target_of
from ecops.market.valuation import ScreeningValuer, TaskValuer

_C = TypeVar("_C")

log = logging.getLogger(__name__)


class VehicleAgent:
    def __init__(
        self,
        vehicle_id: str,
        roster: Sequence[str],
        valuer: TaskValuer,
        config: MarketConfig,
        incarnation: int = 0,
    ) -> None:
        if vehicle_id not in roster:
            raise ValueError(f"{vehicle_id} is not in the roster")
        self.id = vehicle_id
        self.roster = tuple(roster)
        self.valuer = valuer
        self.config = config
        self.incarnation = incarnation
        self.epoch = 0  # term followed (0: none yet)
        self.coordinator: str | None = None
        self.coordinator_incarnation = 0  # of the coordinator of the term followed
        self.tasks: dict[str, TaskSpec] = {}
        self.done: set[str] = set()
        self.rows: dict[str, Ownership] = {}  # newest applied table of this term
        self.table_seq = -1  # seq of that table (-1: none in this term)
        self.seen_seq = -1  # newest table version the coordinator of this term announced
        self.last_heard = float("-inf")  # last broadcast of this term
        self.listed = False  # the newest broadcast of this term listed (id, incarnation)
        self.term_members: tuple[str, ...] = ()  # whom that broadcast listed
        self.converged = False  # the newest table of this term said the market converged
        self.lease_until = float("-inf")
        self.pending_release: dict[str, tuple[int, int]] = {}  # task -> (epoch, round) sold in
        self.activated = False
        self.mission = ""  # name of the mission the newest table belongs to
        self._planned: frozenset[str] = frozenset()
        self._market: dict[int, tuple[str, frozenset[str], float]] = {}  # item -> seller, tasks
        self._my_item: frozenset[str] = frozenset()
        self._my_bid: int | None = None
        self._unsent_done: set[str] = set()  # visited, not yet in a table's done list
        self._offered: set[tuple[str, ...]] = set()  # items offered since the last change
        self._offered_for: frozenset[str] = frozenset()  # ... of this holding
        self._noticed: dict[str, float] = {}  # coordinator of an older term -> last notice
        self._carried: dict[str, tuple[int, int]] = {}  # claims from the previous term
        self._out: list[Outgoing] = []

    # --- what the rest of the system reads --------------------------------------------------
    def claims(self) -> frozenset[str]:
        """Tasks the newest table gives this vehicle (ignoring the lease)."""
        if self.table_seq < 0 or not self.listed or self.table_seq < self.seen_seq:
            return frozenset()  # no table of this term, not a member, or a stale table
        mine = {t for t, r in self.rows.items() if r.owner == self.id}
        return frozenset(mine - self.pending_release.keys() - self.done)

    def owned(self, now: float) -> frozenset[str]:
        """Active claims: what this vehicle may count as its own at `now`."""
        return self.claims() if now < self.lease_until else frozenset()

    def _active(self, now: float) -> bool:
        return self.listed and self.table_seq >= 0 and now < self.lease_until

    def claim_versions(self) -> dict[str, tuple[int, int]]:
        return {t: self.rows[t].version for t in self.claims()}

    def messages_to_send(self) -> list[Outgoing]:
        out, self._out = self._out, []
        return out

    def next_deadline(self) -> float | None:
        return self.lease_until if self.claims() and self.lease_until != float("inf") else None

    def handle_timer(self, now: float) -> None:
        """Nothing to do on time but let the lease lapse (`owned` reads it)."""

    # --- inputs -----------------------------------------------------------------------------
    def task_completed(self, task_id: str, now: float) -> None:
        if task_id in self.done:
            return
        self.done.add(task_id)
        self.valuer.remove_target(task_id)
        self._replan()
        # Repeated with every table that does not list it done yet (a TaskDone may be lost).
        self._unsent_done.add(task_id)
        if self.coordinator is not None:
            self._send(self.coordinator, TaskDone, "idle", 0, task_id=task_id)

    def _carry_claims(self) -> None:
        """Suspend this term's claims: carried, to be reported to the next term followed (on
        top of those already carried when no table of this term was seen yet)."""
        keep = self.claim_versions()
        keep.update({t: self.rows[t].version for t in self.pending_release if t in self.rows})
        if self.table_seq >= 0:
            self._carried = keep
        else:
            self._carried.update(keep)

    def forget_term(self) -> None:
        """Stop following the current term: claims are suspended (and carried, to be reported
        to whichever term is followed next), as at the start of a new term."""
        self._carry_claims()
        self.coordinator = None
        self.table_seq = -1
        self.seen_seq = -1
        self.listed = False
        self.term_members = ()
        self.converged = False
        self.lease_until = float("-inf")
        self.pending_release.clear()
        self.rows = {}
        self._replan()

    def restore(
        self, claims: dict[str, tuple[int, int]], done: Sequence[str], activated: bool
    ) -> None:
        """A restarted vehicle's saved claims (task -> table version) and completed tasks, from
        before any term is followed: the claims go out with the first state report (the
        coordinator keeps them only where no newer row names someone else), the completed
        tasks are repeated until a table lists them done."""
        if self.epoch != 0:
            raise ValueError("restore before following any term")
        self.activated = self.activated or activated
        for t in done:
            if t not in self.done:
                self.done.add(t)
                self.tasks.pop(t, None)
                self.valuer.remove_target(t)
                self._unsent_done.add(t)
        self._carried = {t: v for t, v in claims.items() if t not in self.done}

    def learn(self, specs: Sequence[TaskSpec]) -> None:
        for s in specs:
            if s.id not in self.done and self.tasks.get(s.id) != s:
                self.tasks[s.id] = s
                self.valuer.update_target(target_of(s))

    def receive(self, msg: CoordinatorBroadcast, now: float) -> bool:
        """Handle a coordinator broadcast; returns whether it was accepted (not stale)."""
        if not self._accept_term(msg):
            self._notice_stale(msg, now)
            return False
        me = Member(id=self.id, incarnation=self.incarnation)
        self.last_heard = now
        self.seen_seq = max(self.seen_seq, msg.current_seq)
        self.listed = me in msg.members
        self.term_members = tuple(m.id for m in msg.members)
        if self.listed:
            self.lease_until = now + self.config.claim_lease_s
        else:
            self._report(msg)  # new term, lost report, or rejoin: not counted yet
        if isinstance(msg, TableBroadcast):
            self._apply_table(msg)
        if isinstance(msg, AuctionCall):
            self.learn(msg.tasks)
            self._bid_auction(msg, now)
        elif isinstance(msg, SellRequest):
            self._bid_sell(msg, now)
        elif isinstance(msg, MarketItems):
            self.learn(msg.tasks)
            self._bid_buy(msg, now)
        elif isinstance(msg, InitialResults):
            self._confirm(msg, now)
        return True

    # --- terms and tables -------------------------------------------------------------------
    def _notice_stale(self, msg: CoordinatorBroadcast, now: float) -> None:
        """Tell a coordinator of an older term about ours (at most once a heartbeat)."""
        reused = msg.epoch == self.epoch and msg.incarnation != self.coordinator_incarnation
        if msg.epoch == 0 or (msg.epoch >= self.epoch and not reused):
            return
        if epoch_owner(msg.epoch, self.roster) != msg.sender:
            return
        if now < self._noticed.get(msg.sender, float("-inf")) + self.config.heartbeat_s:
            return
        self._noticed[msg.sender] = now
        self._send(msg.sender, EpochNotice, "idle", msg.round, addressee=msg.sender)

    def _accept_term(self, msg: CoordinatorBroadcast) -> bool:
        if msg.epoch == 0 or epoch_owner(msg.epoch, self.roster) != msg.sender:
            return False  # nobody else may speak for this epoch
        if msg.epoch < self.epoch:
            return False
        if msg.epoch == self.epoch and msg.incarnation != self.coordinator_incarnation:
            return False  # our term's epoch, claimed again by a restarted coordinator
        if msg.epoch > self.epoch:
            # New term: claims are suspended until its first table lists us.
            log.debug("%s follows %s in epoch %d", self.id, msg.sender, msg.epoch)
            self._carry_claims()
            self.epoch = msg.epoch
            self.coordinator = msg.sender
            self.coordinator_incarnation = msg.incarnation
            self.table_seq = -1
            self.seen_seq = -1
            self.listed = False
            self.converged = False
            self.pending_release.clear()
            self.rows = {}
        elif self.coordinator is None:
            # The term this vehicle stopped following (`forget_term`, after a long stop) went
            # on: follow it again, or the election would count it leaderless for good.
            log.debug("%s follows %s in epoch %d again", self.id, msg.sender, msg.epoch)
            self.coordinator = msg.sender
        return True

    def _apply_table(self, msg: TableBroadcast) -> None:
        self.activated = self.activated or msg.activated
        if msg.table_seq >= self.table_seq:  # (an older table, reordered, says nothing new)
            self.converged = msg.converged
        for t in msg.done:
            if t not in self.done:
                self.done.add(t)
                self.tasks.pop(t, None)
                self.valuer.remove_target(t)
        self._unsent_done -= set(msg.done)
        for t in sorted(self._unsent_done):
            self._send(msg.sender, TaskDone, "idle", msg.round, task_id=t)
        # A sale we confirmed is settled by that round's final results or any table sent after
        # them (even when the trade fell through and the table did not change).
        settled = msg.phase in ("transfer", "idle")
        if isinstance(msg, FinalResults) and msg.transferred:
            self._offered.clear()  # the market changed: every item is worth offering again
        self.pending_release = {
            t: (e, r)
            for t, (e, r) in self.pending_release.items()
            if (msg.round, settled) < (r, True)
        }
        if msg.table_seq > self.table_seq:  # else: reordered, an older table of this term
            self.table_seq = msg.table_seq
            self.rows = {r.task_id: r for r in msg.table}
            self._carried = {}
            if msg.mission and self.mission and msg.mission != self.mission:
                # A newly loaded mission replaces every task the table does not list.
                for t in sorted(set(self.tasks) - self.rows.keys()):
                    del self.tasks[t]
                    self.valuer.remove_target(t)
            self.mission = msg.mission or self.mission
        self._replan()

    def _replan(self) -> None:
        mine = self.claims() | frozenset(self.pending_release)
        if mine != self._planned:
            self._planned = mine
            self.valuer.set_tasks(mine)

    def _report(self, msg: CoordinatorBroadcast) -> None:
        versions = self.claim_versions() if self.table_seq >= 0 else dict(self._carried)
        claims = tuple(
            Ownership(task_id=t, owner=self.id, epoch=v[0], seq=v[1])
            for t, v in sorted(versions.items())
            if t not in self.done
        )
        known = tuple(self.tasks[t] for t in sorted(self.tasks) if t not in self.done)
        self._send(
            msg.sender,
            StateReport,
            "sync",
            msg.round,
            incarnation=self.incarnation,
            claims=claims,
            tasks=known,
            done=tuple(sorted(self.done)),
            mission=self.mission,
        )
        for t in sorted(self._unsent_done):
            self._send(msg.sender, TaskDone, "idle", msg.round, task_id=t)

    # --- bidding ----------------------------------------------------------------------------
    def _bid_auction(self, msg: AuctionCall, now: float) -> None:
        valued: list[tuple[float, str]] = []
        if self._active(now):
            mine = self.owned(now)
            base = self.valuer.value_of(mine)
            cands = [s.id for s in msg.tasks if s.id not in self.done and s.id not in mine]
            exact, rest = self._shortlist(cands, lambda t: (t,),
                                          lambda t, est: est.get(t, -math.inf))
            for t in exact:
                valued.append((self.valuer.value_of(mine | {t}) - base, t))
            valued.sort(key=lambda g: (-g[0], g[1]))
            # after the best ones the planner valued, the next best by the valuer's estimate
            valued.extend((g, t) for g, t in rest[: self.config.alloc_alternatives]
                          if math.isfinite(g))
        # the best as the bid; the others as alternatives the coordinator may award instead
        # when the best goes to a higher bid
        self._send(
            msg.sender,
            AuctionBid,
            "alloc",
            msg.round,
            task_id=valued[0][1] if valued else None,
            price=valued[0][0] if valued else 0.0,
            also=tuple(TaskPrice(task_id=t, price=g) for g, t in valued[1:]),
        )

    def _shortlist(self, cands: list[_C], tasks_of: Callable[[_C], Iterable[str]],
                   score: Callable[[_C, Mapping[str, float]], float]
                   ) -> tuple[list[_C], list[tuple[float, _C]]]:
        """(the candidates worth valuing exactly, in their given order; the others, best
        first, with their estimated scores). All are worth it unless the valuer is a
        `ScreeningValuer` and there are more than `value_shortlist` of them: then the
        `value_shortlist` best by `score(candidate, estimates)` (ties: the earlier
        candidate), where the estimates are the valuer's cheap per-task insertion gains."""
        k = self.config.value_shortlist
        if k == 0 or len(cands) <= k or not isinstance(self.valuer, ScreeningValuer):
            return cands, []
        est = self.valuer.insertion_gains(sorted({t for c in cands for t in tasks_of(c)}))
        scores = [score(c, est) for c in cands]
        ranked = sorted(range(len(cands)), key=lambda i: (-scores[i], i))
        keep = set(ranked[:k])
        return ([c for i, c in enumerate(cands) if i in keep],
                [(scores[i], cands[i]) for i in ranked[k:]])

    def _bid_sell(self, msg: SellRequest, now: float) -> None:
        self._market.clear()
        self._my_bid = None
        mine = self.owned(now) if self._active(now) else frozenset()
        self._my_item = frozenset()
        if not mine:
            self._send(
                msg.sender, SellBid, "sell", msg.round, task_ids=(), reserve=0.0, exhausted=True
            )
            return
        base = self.valuer.value_of(mine)
        # Items: each task with its nearest own tasks (bundles up to max_bundle), and the whole
        # set (so a team can move from one vehicle doing everything to another doing so).
        cands = {mine}
        for t in sorted(mine):  # sorted: a planner's queries draw on its rng, in call order
            cluster = {t}
            cands.add(frozenset(cluster))
            while len(cluster) < min(self.config.max_bundle, len(mine)):
                cluster.add(self._nearest(t, mine - cluster))
                cands.add(frozenset(cluster))
        ordered = sorted(tuple(sorted(c)) for c in cands)
        screen = (0 < self.config.value_shortlist < len(ordered)
                  and isinstance(self.valuer, ScreeningValuer))
        if screen:
            # ranked by the valuer's cheap estimate; the planner prices only the one offered
            assert isinstance(self.valuer, ScreeningValuer)
            est = self.valuer.removal_losses([frozenset(c) for c in ordered])
            priced = sorted(zip(est, ordered, strict=True))
        else:
            priced = sorted(
                (base - self.valuer.value_of(mine - frozenset(c)), c) for c in ordered
            )
        # Offer each candidate once (cheapest first) since the holding or the market last
        # changed, so every item reaches the market; then rotate.
        if mine != self._offered_for:
            self._offered_for, self._offered = mine, set()
        fresh = [p for p in priced if p[1] not in self._offered]
        if fresh:
            reserve, ids = fresh[0]
        else:
            reserve, ids = priced[(msg.round + self.roster.index(self.id)) % len(priced)]
        if screen:
            reserve = base - self.valuer.value_of(mine - frozenset(ids))
        self._offered.add(ids)
        self._my_item = frozenset(ids)
        self._send(
            msg.sender,
            SellBid,
            "sell",
            msg.round,
            task_ids=ids,
            reserve=reserve,
            exhausted=len(fresh) <= 1,
        )

    def _nearest(self, t: str, others: frozenset[str] | set[str]) -> str:
        a = self.tasks.get(t)

        def dist(o: str) -> tuple[float, str]:
            b = self.tasks.get(o)
            if a is None or b is None:
                return (float("inf"), o)
            return ((a.north_m - b.north_m) ** 2 + (a.east_m - b.east_m) ** 2, o)

        return min(others, key=dist)

    def _bid_buy(self, msg: MarketItems, now: float) -> None:
        mine = self.owned(now)
        base = self.valuer.value_of(mine)
        best: tuple[float, float, int] | None = None
        open_items = []
        for item in msg.items:
            tasks = frozenset(item.task_ids)
            self._market[item.item_id] = (item.seller, tasks, item.reserve)
            if (
                not self._active(now)
                or item.seller == self.id
                or tasks & (mine | self.done)
                or not tasks <= self.tasks.keys()
            ):
                continue
            open_items.append(item)
        # the planner values only the items whose estimated surplus is among the best
        exact, _ = self._shortlist(
            open_items, lambda it: it.task_ids,
            lambda it, est: sum(est.get(t, -math.inf) for t in it.task_ids) - it.reserve,
        )
        for item in exact:
            tasks = frozenset(item.task_ids)
            gain = self.valuer.value_of(mine | tasks) - base
            surplus = gain - item.reserve
            if surplus > self.config.min_gain and (best is None or surplus > best[0]):
                best = (surplus, gain, item.item_id)
        self._my_bid = None if best is None else best[2]
        self._send(
            msg.sender,
            BuyBid,
            "buy",
            msg.round,
            item_id=self._my_bid,
            price=0.0 if best is None else best[1],
        )

    def _confirm(self, msg: InitialResults, now: float) -> None:
        mine = self.owned(now)
        deals: dict[int, tuple[frozenset[str], frozenset[str]]] = {}  # item -> (gets, gives)
        ok = True
        for a in msg.awards:
            item = self._market.get(a.item_id)
            if item is None:
                continue
            seller, tasks, _ = item
            if a.buyer == self.id:
                ok = ok and a.item_id == self._my_bid
                deals[a.item_id] = (tasks, frozenset())
            if seller == self.id:
                deals[a.item_id] = (frozenset(), tasks)
        if not deals:
            return
        gets = frozenset().union(*(g for g, _ in deals.values()))
        gives = frozenset().union(*(g for _, g in deals.values()))
        # Retract when the deal no longer matches what we hold (tasks done, lease lapsed, ...).
        valid = (
            ok
            and self._active(now)
            and gives <= mine
            and not (gets & (mine | self.done))
            and gets <= self.tasks.keys()
        )
        delta = 0.0
        singles: list[ItemDelta] = []
        if valid:
            base = self.valuer.value_of(mine)
            delta = self.valuer.value_of((mine | gets) - gives) - base
            for k, (g, s) in sorted(deals.items()):
                d = self.valuer.value_of((mine | g) - s) - base
                singles.append(ItemDelta(item_id=k, delta_j=d))
        self._send(
            msg.sender,
            Confirm,
            "confirm",
            msg.round,
            accept=valid,
            delta_j=delta,
            singles=tuple(singles),
            holding=tuple(sorted(mine)),
        )
        if valid:
            for t in gives:
                self.pending_release[t] = (msg.epoch, msg.round)

    def _send(self, to: str, cls: type, phase: Phase, rnd: int, **body: object) -> None:
        self._out.append(
            Outgoing(
                to,
                cls(
                    version=PROTOCOL_VERSION,
                    sender=self.id,
                    epoch=self.epoch,
                    round=rnd,
                    phase=phase,
                    **body,
                ),
            )
        )
