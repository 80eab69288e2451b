"""Wire messages of the trading protocol: frozen dataclasses, one per message kind.

Every message carries the protocol `version`, its `sender`, the coordinator term (`epoch`),
the trading `round` and the `phase` it belongs to, so a receiver can drop anything stale
without looking further. Field constraints (`Annotated[..., Meta]`) and `__post_init__`
checks are enforced by the codec when decoding, so a decoded message is always well formed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

from msgspec import Meta

from ecops import limits

PROTOCOL_VERSION = 1

Id = Annotated[str, Meta(min_length=1, max_length=64)]
Count = Annotated[int, Meta(ge=0, le=2**53)]
ItemNo = Annotated[int, Meta(ge=0, le=2**31)]

Phase = Literal["idle", "sync", "alloc", "sell", "buy", "confirm", "transfer", "operator"]
"""`sync`: a new coordinator collects state reports; `alloc`: an initial-allocation round;
`sell`/`buy`/`confirm`/`transfer`: the four phases of a trading round (SPEC 2.3)."""

OPERATOR = "groundstation"
"""Sender id of ground-station messages."""


# One set of bounds for the wire and the scenario parser (ecops.limits), so a mission the
# parser accepts is one every peer takes. Re-exported here for the codec's users.
MAX_OFFSET_M = limits.MAX_OFFSET_M
MAX_REWARD = limits.MAX_REWARD
MAX_TARGET_SPEED_MPS = limits.MAX_TARGET_SPEED_MPS


def _finite(*values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError("non-finite number")


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """What a vehicle needs to value a task: where it is, what it is worth, when it counts."""

    id: Id
    lat: float
    lon: float
    north_m: float
    east_m: float
    reward: float
    window_s: tuple[float, float] | None = None
    velocity_mps: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        _finite(self.lat, self.lon, self.north_m, self.east_m, self.reward, *self.velocity_mps)
        if self.window_s is not None:
            _finite(*self.window_s)
            lo, hi = self.window_s
            if not 0.0 <= lo <= hi <= limits.MAX_TIME_S:
                raise ValueError(f"window_s outside 0 <= start <= end <= {limits.MAX_TIME_S:g}")
        if not (-90.0 <= self.lat <= 90.0 and -180.0 <= self.lon <= 180.0):
            raise ValueError("lat/lon out of range")
        # Bounded so that no valuation downstream can overflow to inf (found by fuzzing: a task
        # 1e308 m away made the coordinator's own bid non-finite inside handle_timer).
        if max(abs(self.north_m), abs(self.east_m)) > MAX_OFFSET_M:
            raise ValueError(f"task more than {MAX_OFFSET_M:.0f} m from the origin")
        if not 0.0 <= self.reward <= MAX_REWARD:
            raise ValueError(f"reward outside [0, {MAX_REWARD:g}]")
        speed_problem = limits.target_speed_problem(self.velocity_mps)
        if speed_problem:
            raise ValueError(speed_problem)


@dataclass(frozen=True, kw_only=True)
class Ownership:
    """One row of the allocation table. `(epoch, seq)` is the row's version: issued by the
    coordinator of `epoch`, increasing with `seq`; the higher version wins on reconciliation."""

    task_id: Id
    owner: Id | None
    epoch: Count
    seq: Count

    @property
    def version(self) -> tuple[int, int]:
        return (self.epoch, self.seq)


@dataclass(frozen=True, kw_only=True)
class TradeItem:
    """A sell bid put on the market: a bundle of the seller's tasks and its reserve price."""

    item_id: ItemNo
    seller: Id
    task_ids: tuple[Id, ...]
    reserve: float

    def __post_init__(self) -> None:
        _finite(self.reserve)
        if not self.task_ids or len(set(self.task_ids)) != len(self.task_ids):
            raise ValueError("trade item needs distinct task ids")


@dataclass(frozen=True, kw_only=True)
class Award:
    """Initial result of the buying phase: `buyer` is provisionally given item `item_id`."""

    item_id: ItemNo
    buyer: Id
    price: float

    def __post_init__(self) -> None:
        _finite(self.price)


@dataclass(frozen=True, kw_only=True)
class Member:
    """A vehicle the coordinator counts in its term, with the incarnation it reported (a
    restarted daemon reports a new one, so claims of its former life are void)."""

    id: Id
    incarnation: Count


@dataclass(frozen=True, kw_only=True)
class Header:
    version: Count
    sender: Id
    epoch: Count
    round: Count
    phase: Phase


# --- coordinator -> team (broadcast) -----------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class CoordinatorBroadcast(Header):
    """Common part of every coordinator broadcast: who the coordinator counts as members.
    A vehicle renews its ownership lease only from broadcasts that list it."""

    members: tuple[Member, ...]
    # The coordinator's table version when it sent this: a vehicle whose newest table is
    # older holds no active claims until it has a table at least this new.
    current_seq: Count = 0
    # The coordinator's incarnation: a daemon restarted faster than anyone noticed, and so
    # claiming an epoch it already held in its former life, is told to claim a newer one.
    incarnation: Count = 0


@dataclass(frozen=True, kw_only=True)
class TableBroadcast(CoordinatorBroadcast):
    """A broadcast carrying the authoritative allocation table (monotonic `table_seq`)."""

    table_seq: Count
    table: tuple[Ownership, ...]
    done: tuple[Id, ...]
    activated: bool
    mission: Annotated[str, Meta(max_length=64)] = ""  # name of the loaded mission
    # The coordinator's market has converged (a trade-free round in which every member had
    # offered all it would sell): what an operator waits for before activating.
    converged: bool = False


@dataclass(frozen=True, kw_only=True)
class CoordinatorClaim(CoordinatorBroadcast):
    """A newly elected coordinator announces its term and asks for state reports."""

    deadline_s: float


@dataclass(frozen=True, kw_only=True)
class Heartbeat(TableBroadcast):
    """Keep-alive with the table, sent when the market is idle."""


@dataclass(frozen=True, kw_only=True)
class AuctionCall(TableBroadcast):
    """Initial allocation: every unassigned task; each vehicle bids for one. The table it
    carries holds the results of the previous allocation round."""

    tasks: tuple[TaskSpec, ...]
    deadline_s: float


@dataclass(frozen=True, kw_only=True)
class AuctionResult(TableBroadcast):
    """Result of the last initial-allocation round when no round follows at once (otherwise
    the next AuctionCall or SellRequest carries the table)."""


@dataclass(frozen=True, kw_only=True)
class SellRequest(TableBroadcast):
    """Phase 1: request for sell bids; also starts the round with the current table."""

    deadline_s: float


@dataclass(frozen=True, kw_only=True)
class MarketItems(CoordinatorBroadcast):
    """Phase 2: the items on the market (with their tasks' specs); bid on at most one."""

    items: tuple[TradeItem, ...]
    tasks: tuple[TaskSpec, ...]
    deadline_s: float


@dataclass(frozen=True, kw_only=True)
class InitialResults(CoordinatorBroadcast):
    """Phase 3: provisional awards; every vehicle named (as buyer or seller) confirms or
    retracts."""

    awards: tuple[Award, ...]
    deadline_s: float


@dataclass(frozen=True, kw_only=True)
class FinalResults(TableBroadcast):
    """Phase 4: the items actually transferred and the table after the transfers."""

    transferred: tuple[ItemNo, ...]


# --- vehicle -> coordinator ----------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class StateReport(Header):
    """A vehicle's claims (with versions) and the task specs it knows, for a new term."""

    incarnation: Count
    claims: tuple[Ownership, ...]
    tasks: tuple[TaskSpec, ...]  # every unfinished task the sender knows
    done: tuple[Id, ...]
    mission: Annotated[str, Meta(max_length=64)] = ""


@dataclass(frozen=True, kw_only=True)
class TaskPrice:
    """A task and the sender's marginal value for it."""

    task_id: Id
    price: float

    def __post_init__(self) -> None:
        _finite(self.price)


@dataclass(frozen=True, kw_only=True)
class AuctionBid(Header):
    """Bid for one unassigned task (`task_id` None: nothing to bid on). `also`: other tasks
    the sender valued exactly for this round, at their marginal values from the same holding;
    it takes at most one task per round, so the coordinator may award one of these instead
    when its best task goes to a higher bid (older senders leave it empty)."""

    task_id: Id | None
    price: float
    also: tuple[TaskPrice, ...] = ()

    def __post_init__(self) -> None:
        _finite(self.price)


@dataclass(frozen=True, kw_only=True)
class SellBid(Header):
    """Tasks offered for sale (empty: none) at reserve price = the J_v the seller gives up."""

    task_ids: tuple[Id, ...]
    reserve: float
    # The seller has now offered every item it would sell since the last trade anywhere:
    # a trade-free round in which every member says so is a converged market.
    exhausted: bool = False

    def __post_init__(self) -> None:
        _finite(self.reserve)
        if len(set(self.task_ids)) != len(self.task_ids):
            raise ValueError("duplicate task ids")


@dataclass(frozen=True, kw_only=True)
class BuyBid(Header):
    """Bid on at most one item (`item_id` None: no bid) at the buyer's marginal value."""

    item_id: ItemNo | None
    price: float

    def __post_init__(self) -> None:
        _finite(self.price)


@dataclass(frozen=True, kw_only=True)
class ItemDelta:
    """The sender's J_v change if only item `item_id` of the provisional awards went through."""

    item_id: ItemNo
    delta_j: float

    def __post_init__(self) -> None:
        _finite(self.delta_j)


@dataclass(frozen=True, kw_only=True)
class Confirm(Header):
    """Confirm (`accept`) or retract; `delta_j` is the sender's exact J_v change if all the
    provisional awards naming it go through, `singles` the change for each alone."""

    accept: bool
    delta_j: float
    singles: tuple[ItemDelta, ...] = ()
    holding: tuple[Id, ...] = ()  # the tasks the changes were valued from

    def __post_init__(self) -> None:
        _finite(self.delta_j)


@dataclass(frozen=True, kw_only=True)
class EpochNotice(Header):
    """A vehicle that follows a newer term heard a broadcast of an older one: it tells that
    broadcast's sender its `epoch`, so a coordinator cut off from the newer term (it never
    heard its claim) re-claims above it instead of coordinating vehicles that ignore it."""

    # The stale coordinator the notice is for (None from older senders: whoever hears it).
    # The daemons broadcast every market message, so the coordinator of the newest term hears
    # notices meant for a stale one too, and must not take them as its own.
    addressee: Id | None = None


@dataclass(frozen=True, kw_only=True)
class TaskDone(Header):
    """The sender visited `task_id`; it leaves the market."""

    task_id: Id


# --- ground station -> coordinator ------------------------------------------------------

MAX_PROOF_BYTES = 64 * 1024 + 1024
"""An operator message relayed by a vehicle carries the operator's own signed frame as its
`proof` (`ecops.market.auth` format): receivers check that frame's signature and age again,
so a relay is never fresher than what the operator sent. Empty: not relayed from a signed
command (an unauthenticated team, or a mission the vehicle loaded itself)."""

Proof = Annotated[bytes, Meta(max_length=MAX_PROOF_BYTES)]


@dataclass(frozen=True, kw_only=True)
class LoadMission(Header):
    """Operator: the mission's (known) targets; replaces any earlier mission."""

    name: Id
    tasks: tuple[TaskSpec, ...]
    request: Count = 0  # echoed in the OperatorAck
    proof: Proof = b""


@dataclass(frozen=True, kw_only=True)
class Activate(Header):
    """Operator: start flying the plan (on-line planning starts, SPEC 2.2)."""

    request: Count = 0
    proof: Proof = b""


@dataclass(frozen=True, kw_only=True)
class AddTarget(Header):
    """Operator: a pop-up target, auctioned at once."""

    task: TaskSpec
    request: Count = 0
    proof: Proof = b""


@dataclass(frozen=True, kw_only=True)
class OperatorAck(Header):
    """Active coordinator -> operator: the command was taken (`ok`) or why not."""

    ok: bool
    detail: Annotated[str, Meta(max_length=200)]
    request: Count = 0


Message = (
    CoordinatorClaim
    | Heartbeat
    | AuctionCall
    | AuctionResult
    | SellRequest
    | MarketItems
    | InitialResults
    | FinalResults
    | StateReport
    | AuctionBid
    | SellBid
    | BuyBid
    | Confirm
    | EpochNotice
    | TaskDone
    | LoadMission
    | Activate
    | AddTarget
    | OperatorAck
)

MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        CoordinatorClaim,
        Heartbeat,
        AuctionCall,
        AuctionResult,
        SellRequest,
        MarketItems,
        InitialResults,
        FinalResults,
        StateReport,
        AuctionBid,
        SellBid,
        BuyBid,
        Confirm,
        EpochNotice,
        TaskDone,
        LoadMission,
        Activate,
        AddTarget,
        OperatorAck,
    )
}
