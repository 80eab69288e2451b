"""MAVSDK mission uploads over a lossy companion<->autopilot link (`ecops-sitl run --loss-pct
20`, issue 8): MAVSDK's own retransmissions do not always suffice (an attempt can end in
TIMEOUT), a retry at the call site gets every mission through, and a reported success is
never false — the autopilot then holds exactly the items sent."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from pathlib import Path

import pytest
from mavsdk.asyncio import Configuration, Mavsdk
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.plugins.mission_raw import MissionItem

from tests.integration.sitl_process import ll, run_sitl

pytestmark = pytest.mark.slow

MISSIONS = 5
ATTEMPTS = 5


def four_items(k: int) -> list[MissionItem]:
    """Home, Current, Next, Home; `k` moves Current so each mission differs."""
    out = []
    for seq, (n, e, alt) in enumerate([(0.0, 0.0, 0.0), (500.0 + 10 * k, 0.0, 100.0),
                                       (500.0, 500.0, 110.0), (0.0, 0.0, 100.0)]):
        lat, lon = ll(n, e)
        out.append(MissionItem(seq, 6, 16, int(seq == 1), 1, 0.0, 25.0, 0.0, math.nan,
                               lat, lon, alt, 0))
    return out


def key(items: list[MissionItem]) -> list[tuple[int, int, float]]:
    return [(i.x, i.y, round(i.z, 3)) for i in items]


async def retry(call: Callable[[], object], what: str) -> tuple[object, int]:
    for attempt in range(1, ATTEMPTS + 1):
        try:
            return await asyncio.wait_for(call(), 15.0), attempt  # type: ignore[arg-type]
        except Exception as exc:  # MissionRawError TIMEOUT / asyncio timeout: try again
            last = exc
    raise AssertionError(f"{what} failed {ATTEMPTS} times: {last!r}")


async def upload_through_loss(port: int) -> list[int]:
    async with Mavsdk(Configuration.create_manual(1, 191, True)) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = await asyncio.wait_for(mavsdk.first_autopilot(timeout_s=30.0), 35.0)
        assert system is not None
        mission = MissionRawAsync(system)
        attempts = []
        for k in range(MISSIONS):
            items = four_items(k)
            _, n = await retry(lambda items=items: mission.upload_mission(items), "upload")
            attempts.append(n)
            got, _ = await retry(mission.download_mission, "download")
            assert key(got) == key(items), f"mission {k}: the autopilot holds something else"
        return attempts


def test_uploads_get_through_twenty_percent_loss(tmp_path: Path,
                                                 free_port: Callable[[], int]) -> None:
    port = free_port()
    with run_sitl(tmp_path, "--out", f"udpout:127.0.0.1:{port}", "--loss-pct", "20",
                  "--seed", "7") as sitl:
        attempts = asyncio.run(upload_through_loss(port))
        assert sitl.proc.poll() is None
    assert len(attempts) == MISSIONS and max(attempts) <= ATTEMPTS
