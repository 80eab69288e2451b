"""What agents hand back: addressed messages and event records for the run record."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from ecops.market.messages import Message


@dataclass(frozen=True)
class Outgoing:
    """A message to send: `to` is a vehicle id, `groundstation`, or None for the whole team."""

    to: str | None
    msg: Message


@dataclass(frozen=True)
class MarketEvent:
    """Something worth a line in `events.jsonl` (allocations, trades, coordinator changes)."""

    t_s: float
    kind: str
    data: Mapping[str, object] = field(default_factory=dict, hash=False, compare=False)
