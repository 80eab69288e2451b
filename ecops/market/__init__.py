"""Market-based task allocation (SPEC 2.3): messages, codec, vehicle and coordinator agents.

Everything here is sans-I/O: agents take `(message, now)` and timer calls, and hand back
messages to send and their next deadline. `MarketNode` bundles the two agents one vehicle runs.
"""

from ecops.market.codec import MAX_PAYLOAD_BYTES, CodecError, decode, encode
from ecops.market.config import MarketConfig
from ecops.market.messages import PROTOCOL_VERSION, Message
from ecops.market.node import MarketNode
from ecops.market.outbox import MarketEvent, Outgoing
from ecops.market.planner_valuer import PlannerValuer
from ecops.market.valuation import TaskValuer, TourValuer

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "PROTOCOL_VERSION",
    "CodecError",
    "MarketConfig",
    "MarketEvent",
    "MarketNode",
    "Message",
    "Outgoing",
    "PlannerValuer",
    "TaskValuer",
    "TourValuer",
    "decode",
    "encode",
]
