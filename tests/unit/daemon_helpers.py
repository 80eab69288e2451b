"""A real `Daemon` for unit tests: real mission, planner, market node and worker thread; only
the clock, the stall watch and the zenoh side are stand-ins, so a test can place a stop, a mode
change or an upload exactly."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from companion.config import parse_config
from companion.daemon import Daemon
from companion.security import Guard
from ecops.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
SPEEDUP = 5.0
LEASE_S = 1.0


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def wall(self, sim_s: float) -> float:
        return sim_s / SPEEDUP

    async def sleep(self, sim_s: float) -> None:
        await asyncio.sleep(0)


class Stall:
    """Stops to report: `take()` hands out the queued stop once; `peek()` sees it queued."""

    def __init__(self) -> None:
        self.stop_wall_s = 0.0

    def take(self) -> float:
        s, self.stop_wall_s = self.stop_wall_s, 0.0
        return s

    def peek(self) -> float:
        return self.stop_wall_s


class Net:
    is_open = False  # (events go to the log only)

    def __init__(self) -> None:
        self.market: list[bytes] = []
        self.guard = Guard(None, "uav1", 0)  # an unauthenticated team: nothing to verify

    def publish_market(self, payload: bytes) -> None:
        self.market.append(payload)

    def publish_event(self, event: dict[str, Any]) -> None:
        pass


def daemon(tmp_path: Path) -> tuple[Daemon, Clock, Stall, Net]:
    cfg = parse_config(f"""[vehicle]\nid = "uav1"\nteam = "t"\n[mavlink]
url = "udpin://127.0.0.1:1"\nsystem_id = 1\n[runtime]\nspeedup = {SPEEDUP}
state_dir = "{tmp_path / 'state'}"\n[zenoh]\nlease_s = {LEASE_S}\n[security]
authenticate = false\n""", "uav1.toml", env={})
    d = Daemon(cfg)
    clock, stall, net = Clock(), Stall(), Net()
    d.clock, d.stall, d.network = clock, stall, net  # type: ignore[assignment]
    mission = parse_scenario((ROOT / "scenarios" / "paper-fig11.toml").read_text(), "fig11")
    asyncio.run(d.load_mission(mission))
    return d, clock, stall, net
