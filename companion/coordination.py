"""Team coordination as the daemon sees it: which tasks this vehicle has, and market traffic.

The daemon talks to a `Coordination`: market bytes and presence changes in, market bytes out
on the 10 Hz tick, the vehicle's current tasks out. `MarketCoordination` wraps the sans-I/O
vehicle and coordinator agents of `ecops.market`; `SoloCoordination` is what a vehicle uses
when no market is available (it takes every known target), so one aircraft can fly alone.
"""

from __future__ import annotations

import logging
from typing import Protocol

from ecops.mission import Mission

log = logging.getLogger(__name__)


class Coordination(Protocol):
    def receive(self, sender: str, payload: bytes, now_s: float) -> None: ...

    def presence(self, vehicle: str, alive: bool, now_s: float) -> None: ...

    def tick(self, now_s: float) -> list[bytes]:
        """Run the protocol's timers; return the messages to broadcast."""
        ...

    def tasks(self) -> tuple[str, ...]:
        """This vehicle's tasks (target ids), not yet visited."""
        ...

    def coordinator(self) -> str | None:
        """The vehicle whose coordinator agent is active, as far as this vehicle knows."""
        ...

    def activate(self, now_s: float) -> None: ...

    def visited(self, target_id: str, now_s: float) -> None: ...

    def add_target(self, target_id: str, now_s: float) -> None: ...


class SoloCoordination:
    """No market: this vehicle does every known target (a one-vehicle team)."""

    def __init__(self, mission: Mission, vehicle_id: str) -> None:
        self.mission = mission
        self.vehicle_id = vehicle_id
        self.active_since: float | None = None
        self.done: set[str] = set()
        self.extra: list[str] = []
        if len(mission.vehicles) > 1:
            log.warning("no market available: %s takes every target of a %d-vehicle mission",
                        vehicle_id, len(mission.vehicles))

    def receive(self, sender: str, payload: bytes, now_s: float) -> None:
        return None

    def presence(self, vehicle: str, alive: bool, now_s: float) -> None:
        return None

    def tick(self, now_s: float) -> list[bytes]:
        return []

    def tasks(self) -> tuple[str, ...]:
        t = 0.0 if self.active_since is None else 1e18  # once active, pop-ups are known as added
        known = [x.id for x in self.mission.known_targets(t) if x.appears_at_s <= 0.0]
        return tuple(x for x in [*known, *self.extra] if x not in self.done)

    def coordinator(self) -> str | None:
        return self.vehicle_id

    def activate(self, now_s: float) -> None:
        self.active_since = now_s

    def visited(self, target_id: str, now_s: float) -> None:
        self.done.add(target_id)

    def add_target(self, target_id: str, now_s: float) -> None:
        if target_id not in self.extra:
            self.extra.append(target_id)
