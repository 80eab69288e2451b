"""A mission upload on a lossy command link, and the missed-visit rule around it.

At 20 % loss a 4-item upload can time out again and again for tens of seconds. The aircraft
meanwhile flies its old mission: it reaches Next and turns for Home. In a fault-test run the
old mission, sent at last, took it back to a waypoint it had passed half a minute before, the
target after it was given up as "missed" while the aircraft was 118 m away and heading for it,
and the task went from UAV to UAV until the run ended with it unvisited. An upload tried again
is made again for where the vehicle is now, and a vehicle still on its way is not given up on
for being late.

The real `AutopilotLink.upload` and a real `Daemon` (real mission, waypoint generator, planner)
are used; only MAVSDK's mission plugin and the telemetry are stand-ins, so the test can place
the timeouts and the aircraft.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import companion.autopilot as autopilot
from companion.autopilot import AutopilotLink, AutopilotTimeout
from companion.daemon import MISSED_VISIT_S, Daemon
from ecops.waypoints import FourItemMission, Trajectory

from .daemon_helpers import Clock, daemon

SPEED_MPS = 18.0


class MissionPlugin:
    """MAVSDK's MissionRaw as far as an upload goes: the first `hang` uploads never answer."""

    def __init__(self, hang: int, on_hang: Any = None) -> None:
        self.hang = hang
        self.on_hang = on_hang
        self.uploads: list[list[Any]] = []

    async def upload_mission(self, items: list[Any]) -> None:
        self.uploads.append(items)
        if len(self.uploads) <= self.hang:
            if self.on_hang is not None:
                self.on_hang()
            await asyncio.sleep(10.0)  # longer than the upload timeout: no answer

    async def set_current_mission_item(self, seq: int) -> None:
        pass


def link(plugin: MissionPlugin) -> AutopilotLink:
    ap = AutopilotLink("udpin://127.0.0.1:1", system_id=1, component_id=191,
                       upload_timeout_s=0.05, command_timeout_s=0.05)
    ap._mission = plugin  # type: ignore[assignment]
    ap.connected = True
    return ap


def current_lat(items: list[Any]) -> float:
    return float(items[1].x) / 1e7


@pytest.fixture(autouse=True)
def quick_retries(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(autopilot, "UPLOAD_BACKOFF_S", (0.0, 0.0, 0.0))


def test_an_upload_tried_again_sends_what_refresh_gives(tmp_path: Path) -> None:
    d, _clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None and d.generator is not None and d.mission is not None
    d.worker.close()
    gen = d.generator
    gen.tick(0.0, (200.0, -900.0), eastward(0.0))
    first = gen.last_upload
    assert first is not None
    later = [gen._mission(0.0)]

    def refresh() -> FourItemMission:
        gen.current_index += 1
        later[0] = gen._mission(1.0)
        return later[0]

    plugin = MissionPlugin(hang=2)
    retried: list[str] = []
    done = asyncio.run(link(plugin).upload(first, refresh=refresh,
                                           on_retry=lambda step, n, e: retried.append(step)))
    assert retried == ["mission upload", "mission upload"] and done.retries == 2
    assert done.mission is later[0]
    lats = [current_lat(u) for u in plugin.uploads]
    assert lats[0] == pytest.approx(first.current.lat, abs=1e-7)
    assert lats[2] == pytest.approx(later[0].current.lat, abs=1e-7) != lats[0]

    with pytest.raises(AutopilotTimeout):  # every attempt timed out: the last error
        asyncio.run(link(MissionPlugin(hang=99)).upload(first))


def eastward(t0_s: float) -> Trajectory:
    """A straight plan 200 m north of home, east at cruise speed for 100 s."""
    times = t0_s + np.arange(0.0, 101.0, 1.0)
    ne = np.stack([np.full(times.shape, 200.0), -900.0 + SPEED_MPS * (times - t0_s)], axis=1)
    return Trajectory.of(times, ne)


def test_the_daemon_resends_a_timed_out_upload_from_where_the_vehicle_is(
        tmp_path: Path) -> None:
    """The old mission's Current is behind the aircraft by the time an attempt gets through:
    the mission sent is the one for its position then, and the plan is re-timed by how late it
    is (the planner and the missed-visit rule follow the re-timing)."""
    d, clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None and d.generator is not None and d.mission is not None
    d.worker.close()
    gen, frame = d.generator, d.mission.frame
    ap = d.autopilot

    def at(north_m: float, east_m: float) -> None:
        lat, lon = frame.to_geo([north_m, east_m])
        ap.telemetry = replace(ap.telemetry, lat=float(lat), lon=float(lon))

    at(200.0, -900.0)
    out = gen.tick(0.0, (200.0, -900.0), eastward(0.0))
    assert out.upload is not None
    stale = out.upload

    def stuck() -> None:
        # While the attempt hangs, 30 s go by: the aircraft flew its old Next and turned back
        # for home, 150 m short of the path and behind where the plan has it now.
        clock.t = 30.0
        at(60.0, -500.0)

    plugin = MissionPlugin(hang=1, on_hang=stuck)
    ap._mission = plugin  # type: ignore[assignment]
    ap.connected = True
    ap.upload_timeout_s = ap.command_timeout_s = 0.05
    d.link_up = True
    d._pending = stale

    async def run() -> None:
        task = asyncio.create_task(d._autopilot_commands())
        d._command_wake.set()
        for _ in range(200):
            await asyncio.sleep(0.01)
            if d._pending is None and len(plugin.uploads) >= 2:
                break
        task.cancel()

    asyncio.run(run())
    assert len(plugin.uploads) == 2 and d._pending is None
    sent_lat = current_lat(plugin.uploads[1])
    sent_ne = frame.to_local(sent_lat, float(plugin.uploads[1][1].y) / 1e7)
    assert float(sent_ne[1]) > -500.0  # ahead of the aircraft, not the waypoint it had passed
    assert sent_lat != pytest.approx(stale.current.lat, abs=1e-7)
    lag_s = gen.lag_s(30.0, (60.0, -500.0))
    assert gen.time_shift_s > 0.0 and abs(lag_s) < gen.params.retime_min_s


def committed_flight(tmp_path: Path, committed_at_s: float
                     ) -> tuple[Daemon, Clock, list[str], Callable[[float, float], None]]:
    """An active daemon flying `eastward` with t1 in its committed part, planned for
    `committed_at_s`; its events' kinds, and a way to place the aircraft."""
    d, clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None and d.generator is not None and d.planning is not None
    assert d.mission is not None
    frame, ap = d.mission.frame, d.autopilot
    events: list[str] = []
    d.event = lambda kind, **kw: events.append(kind)  # type: ignore[method-assign]
    d.network = None  # (no state to publish)
    d.generator.tick(0.0, (200.0, -900.0), eastward(0.0))
    d.active, d.activated_at_s, d.link_up = True, 0.0, True
    valuer = d.planning.valuer
    valuer.owned = frozenset({"t1"})
    valuer.committed, valuer.committed_at = {"t1": 100.0}, {"t1": committed_at_s}

    def at(north_m: float, east_m: float) -> None:
        lat, lon = frame.to_geo([north_m, east_m])
        ap.telemetry = replace(ap.telemetry, lat=float(lat), lon=float(lon),
                               mode=autopilot.FlightMode.AUTO)

    return d, clock, events, at


def test_a_committed_target_is_not_given_up_on_while_the_vehicle_is_late_for_it(
        tmp_path: Path) -> None:
    """Missed means not visited `MISSED_VISIT_S` after the plan's time for it, counting how late
    the vehicle is on its plan now: the plan itself is re-timed only at a re-commit. Here the
    aircraft flies the plan at 2/7 of its speed (held up), and its target's time is 5 s in."""
    d, clock, events, at = committed_flight(tmp_path, 5.0)
    assert d.generator is not None and d.planning is not None and d.worker is not None
    gen, valuer = d.generator, d.planning.valuer
    try:
        recommit_s = gen.params.recommit_ticks * gen.params.tick_period_s
        assert recommit_s - 2.0 > 5.0 + MISSED_VISIT_S  # (the old rule fired before it)
        for t in range(1, int(recommit_s) - 1):
            clock.t = float(t)
            at(200.0, -900.0 + SPEED_MPS * t * 2.0 / 7.0)
            asyncio.run(d._waypoints(float(t)))
            asyncio.run(d._plan_online())
        assert "visit_missed" not in events and "t1" in valuer.committed_at
        # on time, it is given up on as before: the aircraft is where the plan has it
        assert valuer.take_back_overdue(clock.t, MISSED_VISIT_S, frozenset()) == ["t1"]
    finally:
        d.worker.close()


def test_a_committed_target_is_given_up_on_once_the_plan_is_flown(tmp_path: Path) -> None:
    """Lateness counts only while the vehicle is on its way: with its plan flown (Current is
    the last waypoint, home) the lag grows for ever, and a task its committed path never went
    to (counted done from another plan) was held until the time limit."""
    # its time 10 s before the plan's end: late by the lag, "now - lag" stood at the end
    d, clock, events, at = committed_flight(tmp_path, 90.0)
    assert d.generator is not None and d.planning is not None and d.worker is not None
    gen = d.generator
    try:
        assert gen.waypoints is not None
        gen.current_index = len(gen.waypoints) - 1  # flown: Current is the end
        end = gen.waypoints.ne[-1]
        at(float(end[0]), float(end[1]))  # circling there
        clock.t = 200.0
        asyncio.run(d._waypoints(clock.t))
        asyncio.run(d._plan_online())
        assert "visit_missed" in events and "t1" not in d.planning.valuer.committed_at
    finally:
        d.worker.close()


def test_the_waypoint_tick_does_not_wait_for_a_busy_worker(tmp_path: Path) -> None:
    """The worker is busy with a long market step: the 1 Hz waypoint tick still advances
    Current and uploads (it hands planning to its own task), where it used to wait for the
    planner behind the market and come tens of seconds (sim) late."""
    d, clock, _events, at = committed_flight(tmp_path, 50.0)
    assert d.generator is not None and d.worker is not None
    gen = d.generator
    release = threading.Event()
    sent: list[FourItemMission] = []
    d._send = sent.append  # type: ignore[method-assign]
    try:
        first = gen.current_index

        async def run() -> None:
            busy = asyncio.ensure_future(d.worker.run(release.wait, 30.0))  # type: ignore[union-attr]
            await asyncio.sleep(0)
            for t in range(1, 41):
                clock.t = float(t)
                at(200.0, -900.0 + SPEED_MPS * t)
                await asyncio.wait_for(d._waypoints(float(t)), 20.0)
            assert not busy.done()  # every tick ran while the worker was held
            release.set()
            await busy

        asyncio.run(run())
        assert gen.current_index > first and sent
    finally:
        release.set()
        d.worker.close()
