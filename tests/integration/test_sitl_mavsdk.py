"""MAVSDK 4 flies `ecops-sitl run` (both personalities); MAVProxy reads the mission alongside.

Each case: discover, upload Home/Current/Next/Home, start, read position and progress, replace
the mission in flight, fly it to the end and go home; afterwards the tlog shows every waypoint
passed inside its acceptance radius. About 15 s wall per personality (speed-up 20).
"""

from __future__ import annotations

import asyncio
import math
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mavsdk.asyncio import Configuration, Mavsdk
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mission_raw import MissionItem
from mavsdk.plugins.telemetry import FlightMode

from companion.autopilot import AutopilotLink
from companion.autopilot import FlightMode as CompanionMode
from tests.integration.sitl_process import (
    LineReader,
    ll,
    ne,
    read_tlog,
    run_sitl,
)

pytestmark = pytest.mark.slow

SYSID = 3
ACCEPT_M = 25.0
MISSION_A = [(0.0, 0.0, 0.0), (700.0, 0.0, 100.0), (700.0, 700.0, 110.0), (0.0, 0.0, 100.0)]
MISSION_B = [(0.0, 0.0, 0.0), (1000.0, 300.0, 120.0), (400.0, 800.0, 100.0), (0.0, 0.0, 100.0)]


def _items(plan: list[tuple[float, float, float]]) -> list[MissionItem]:
    out = []
    for seq, (n, e, alt) in enumerate(plan):
        lat, lon = ll(n, e)
        # MAVSDK insists that exactly one item is flagged current.
        out.append(MissionItem(seq, 6, 16, int(seq == 1), 1, 0.0, ACCEPT_M, 0.0, math.nan,
                               lat, lon, alt, 0))
    return out


async def _until(pred: Callable[[], object], timeout_s: float, what: str) -> None:
    async def poll() -> None:
        while not await pred():  # type: ignore[misc]
            await asyncio.sleep(0.1)

    try:
        await asyncio.wait_for(poll(), timeout_s)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


def _mavproxy_wp_list(port: int, cwd: Path) -> list[tuple[float, float, float]]:
    exe = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))
    assert exe, "mavproxy.py is not installed (test extra)"
    # MAVProxy writes its own tlog and mav.parm: keep them in the test's directory.
    proc = subprocess.Popen([exe, f"--master=udpin:127.0.0.1:{port}", "--source-system=250",
                             f"--state-basedir={cwd}", f"--logfile={cwd / 'mavproxy.tlog'}"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, cwd=cwd)
    try:
        out = LineReader(proc.stdout)
        out.wait_for(lambda line: f"online system {SYSID}" in line, 30.0)
        assert proc.stdin is not None
        proc.stdin.write(b"wp list\n")
        proc.stdin.flush()
        out.wait_for(lambda line: "Saved" in line and "waypoints" in line, 30.0)
        rows = [line.split() for line in out.all if line.startswith("16 6 ")]
        return [(float(r[2]), float(r[3]), float(r[4])) for r in rows]
    finally:
        proc.kill()  # MAVProxy ignores SIGTERM while its console thread runs
        proc.wait(timeout=10)


async def _fly(port: int, mavproxy_port: int | None, autopilot: str, tmp_path: Path) -> None:
    async with Mavsdk(Configuration.create_manual(SYSID, 191, True)) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = await asyncio.wait_for(mavsdk.first_autopilot(timeout_s=20.0), 25.0)
        assert system is not None, "MAVSDK did not discover the SITL"
        mission, telemetry = MissionRawAsync(system), TelemetryAsync(system)

        await asyncio.wait_for(mission.upload_mission(_items(MISSION_A)), 10.0)
        if autopilot == "px4":
            await mission.set_current_mission_item(1)  # PX4 would fly item 0
        await mission.start_mission()

        async def progressed_to_next() -> bool:
            return (await mission.mission_progress()).current >= 2

        await _until(progressed_to_next, 120.0, "waypoint 1 of mission A")
        pos = await telemetry.position()
        n, _e = ne(round(pos.latitude_deg * 1e7), round(pos.longitude_deg * 1e7))
        assert n > 600.0 and abs(pos.relative_altitude_m - 100.0) < 15.0

        # Replace the mission in flight, as the companion does every planning cycle.
        await asyncio.wait_for(mission.upload_mission(_items(MISSION_B)), 10.0)
        if autopilot == "px4":
            await mission.set_current_mission_item(1)

        # Read it back. (That it restarted at item 1 is checked in the tlog below: polling
        # the progress for 1/4 could miss it on a CPU-starved machine at speed-up 20.)
        got = await asyncio.wait_for(mission.download_mission(), 15.0)
        assert [(i.x, i.y, i.z) for i in got] == [(i.x, i.y, i.z) for i in _items(MISSION_B)]
        if mavproxy_port is not None:
            rows = await asyncio.to_thread(_mavproxy_wp_list, mavproxy_port, tmp_path)
            want = [(lat / 1e7, lon / 1e7, alt) for (lat, lon), (_, _, alt)
                    in ((ll(n, e), (n, e, a)) for n, e, a in MISSION_B)]
            assert len(rows) == 4
            for got, exp in zip(rows, want, strict=True):
                assert got == pytest.approx(exp, abs=1e-7)

        async def finished() -> bool:
            p = await mission.mission_progress()
            return p.total == 4 and p.current == 4

        await _until(finished, 120.0, "the end of mission B")

        async def over_home() -> bool:
            pos = await telemetry.position()
            return math.hypot(*ne(round(pos.latitude_deg * 1e7),
                                  round(pos.longitude_deg * 1e7))) < 130.0

        await _until(over_home, 60.0, "the aircraft back over home")
        mode = FlightMode(await telemetry.flight_mode())
        # ArduPlane goes RTL at the end of a mission; PX4 stays in MISSION, loitering.
        assert mode is (FlightMode.RETURN_TO_LAUNCH if autopilot == "ardupilot"
                        else FlightMode.MISSION), mode


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_mavsdk_flies_four_item_missions(
    autopilot: str, tmp_path: Path, free_port: Callable[[], int]
) -> None:
    port = free_port()
    mavproxy_port = free_port() if autopilot == "ardupilot" else None
    tlog = tmp_path / "sitl.tlog"
    outs = ["--out", f"udpout:127.0.0.1:{port}"]
    if mavproxy_port is not None:
        outs += ["--out", f"udpout:127.0.0.1:{mavproxy_port}"]
    with run_sitl(tmp_path, *outs, "--speedup", "20", "--autopilot", autopilot,
                  "--instance", str(SYSID), "--tlog", str(tlog)):
        asyncio.run(_fly(port, mavproxy_port, autopilot, tmp_path))

    records = read_tlog(tlog)
    sent = [r for r in records if r.msg.get_srcSystem() == SYSID and r.msg.get_srcComponent() == 1]
    received = [r for r in records if r.msg.get_srcComponent() == 191]
    assert any(r.msg.get_type() == "MISSION_COUNT" for r in received)
    assert [r.t_s for r in records] == sorted(r.t_s for r in records)
    track = [(r.t_s, ne(r.msg.lat, r.msg.lon)) for r in sent
             if r.msg.get_type() == "GLOBAL_POSITION_INT"]
    reached = [r for r in sent if r.msg.get_type() == "MISSION_ITEM_REACHED"]
    t_replaced = next(r.t_s for r in received if r.msg.get_type() == "MISSION_COUNT"
                      and r.t_s > reached[0].t_s)

    def closest(point: tuple[float, float, float], after: float) -> float:
        return min(math.hypot(p[0] - point[0], p[1] - point[1]) for t, p in track if t >= after)

    assert closest(MISSION_A[1], 0.0) <= ACCEPT_M
    for seq in (1, 2, 3):
        assert closest(MISSION_B[seq], t_replaced) <= ACCEPT_M, seq
    assert [r.msg.seq for r in reached] == [1, 1, 2, 3]
    # After the replacement the current item is 1 (PX4: 0 first, set to 1 by the client).
    # "After" in the tlog's order, not by time: its stamps are 10 ms apart, and the old
    # mission's MISSION_CURRENT 2, sent between two items of the upload, can share the
    # accepting ACK's stamp.
    order = {id(r): i for i, r in enumerate(sent)}
    accepted = next(r for r in sent if r.msg.get_type() == "MISSION_ACK"
                    and r.msg.type == 0 and r.t_s >= t_replaced)  # MAV_MISSION_ACCEPTED
    current = [r.msg.seq for r in sent if r.msg.get_type() == "MISSION_CURRENT"
               and order[id(accepted)] < order[id(r)] and r.t_s < reached[1].t_s]
    assert current and current[-1] == 1 and set(current) <= {0, 1}, current


async def _rtl_altitude(port: int) -> tuple[Any, Any, list[float]]:
    link = AutopilotLink(f"udpin://127.0.0.1:{port}", system_id=SYSID, component_id=191)
    try:
        await link.connect()
        for name, coro in link.coroutines().items():
            asyncio.get_running_loop().create_task(coro, name=name)
        first = await link.set_rtl_altitude(137.0)
        again = await link.set_rtl_altitude(137.0)  # idempotent: before = what was set
        await link.set_mode(CompanionMode.RTL)
        heights: list[float] = []
        for _ in range(400):  # 40 s wall at most; at speed-up 20 the climb takes ~2 s
            await asyncio.sleep(0.1)
            heights.append(link.telemetry.alt_rel_m)
            if len(heights) > 100 and abs(heights[-1] - 137.0) < 3.0:
                break
        return first, again, heights
    finally:
        for task in asyncio.all_tasks():
            if task is not asyncio.current_task():
                task.cancel()
        link.close()


@pytest.mark.parametrize(("autopilot", "param"),
                         [("ardupilot", "RTL_ALTITUDE"), ("px4", "RTL_RETURN_ALT")])
def test_the_adapter_sets_the_rtl_altitude_and_rtl_flies_it(
    autopilot: str, param: str, tmp_path: Path, free_port: Callable[[], int]
) -> None:
    """`AutopilotLink.set_rtl_altitude` (MAVSDK's param plugin) sets the personality's RTL
    altitude parameter, reads it back, and the SITL's RTL then climbs to it (its own default,
    `--rtl-alt`, is 100 m)."""
    port = free_port()
    with run_sitl(tmp_path, "--out", f"udpout:127.0.0.1:{port}", "--speedup", "20",
                  "--autopilot", autopilot, "--instance", str(SYSID), "--rtl-alt", "100"):
        first, again, heights = asyncio.run(_rtl_altitude(port))
    assert (first.param, first.before_m, first.read_m, first.matches) == (param, 100.0, 137.0,
                                                                          True), first
    assert again.before_m == 137.0 and again.matches
    assert abs(heights[-1] - 137.0) < 3.0, heights[-20:]
