"""One well-formed example of every market message (shared by the market tests)."""

from __future__ import annotations

from ecops.market.messages import (
    PROTOCOL_VERSION,
    Activate,
    AddTarget,
    AuctionBid,
    AuctionCall,
    AuctionResult,
    Award,
    BuyBid,
    Confirm,
    CoordinatorClaim,
    EpochNotice,
    FinalResults,
    Heartbeat,
    InitialResults,
    ItemDelta,
    LoadMission,
    MarketItems,
    Member,
    Message,
    OperatorAck,
    Ownership,
    SellBid,
    SellRequest,
    StateReport,
    TaskDone,
    TaskSpec,
    TradeItem,
)

H = {"version": PROTOCOL_VERSION, "sender": "uav1", "epoch": 3, "round": 7, "phase": "sell"}
SPEC = TaskSpec(
    id="t1",
    lat=37.74,
    lon=-92.14,
    north_m=120.5,
    east_m=-40.0,
    reward=100.0,
    window_s=(0.0, 900.0),
    velocity_mps=(1.0, 0.5),
)
ROWS = (
    Ownership(task_id="t1", owner="uav2", epoch=3, seq=4),
    Ownership(task_id="t2", owner=None, epoch=3, seq=5),
)
MEMBERS = (Member(id="uav1", incarnation=0), Member(id="uav2", incarnation=2))
TABLE = {"members": MEMBERS, "table_seq": 5, "table": ROWS, "done": ("t9",), "activated": True}


def samples() -> list[Message]:
    return [
        CoordinatorClaim(**H, members=(), deadline_s=12.5),
        Heartbeat(**H, **TABLE),
        AuctionCall(**H, **TABLE, tasks=(SPEC,), deadline_s=1.0),
        AuctionResult(**H, **TABLE),
        SellRequest(**H, **TABLE, deadline_s=2.0),
        MarketItems(
            **H,
            members=MEMBERS,
            items=(TradeItem(item_id=0, seller="uav2", task_ids=("t1", "t2"), reserve=12.0),),
            tasks=(SPEC,),
            deadline_s=3.0,
        ),
        InitialResults(
            **H,
            members=MEMBERS,
            awards=(Award(item_id=0, buyer="uav1", price=20.0),),
            deadline_s=4.0,
        ),
        FinalResults(**H, **TABLE, transferred=(0,)),
        StateReport(**H, incarnation=2, claims=ROWS[:1], tasks=(SPEC,), done=()),
        AuctionBid(**H, task_id="t1", price=-3.5),
        AuctionBid(**H, task_id=None, price=0.0),
        SellBid(**H, task_ids=("t1",), reserve=4.0),
        BuyBid(**H, item_id=None, price=0.0),
        Confirm(
            **H,
            accept=True,
            delta_j=-2.0,
            singles=(ItemDelta(item_id=0, delta_j=-2.0),),
            holding=("t1",),
        ),
        EpochNotice(**H),
        TaskDone(**H, task_id="t1"),
        LoadMission(**H, name="paper-fig11", tasks=(SPEC,), request=3),
        Activate(**H),
        AddTarget(**H, task=SPEC, request=1),
        OperatorAck(**H, ok=True, detail="activated", request=1),
    ]
