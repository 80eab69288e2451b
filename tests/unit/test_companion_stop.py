"""The daemon around a stop and around the autopilot's failsafe.

Its 10 Hz coordination tick around a stop (SIGSTOP, a frozen host): the stop may
begin anywhere — after the tick read its time, or while the market step runs on the worker —
and the market must hear of it with the time the process runs again, never with a time from
before it (a node told it resumed "at" a pre-stop time ends its listen-first window at once and
claims a term of its own: seen in a CI run, two coordinators for one team).

A real `Daemon` with a real mission, planner, market node and worker thread; only the clock,
the stall watch, the zenoh side and (for the failsafe) the telemetry are stand-ins, so the
tests can place the stop, the mode change and the upload exactly.
"""

from __future__ import annotations

import asyncio
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.autopilot import FlightMode
from companion.daemon import FAILSAFE_GRACE_S, Daemon

from .daemon_helpers import SPEEDUP, Clock, Net, Stall, daemon


def tick(d: Daemon, clock: Clock, at: float | None = None) -> None:
    """One coordination tick; `at` is the time the tick read before a stop began."""
    asyncio.run(d._coordinate(clock.now() if at is None else at))


def lone_coordinator(tmp_path: Path) -> tuple[Daemon, Clock, Stall, Net]:
    d, clock, stall, net = daemon(tmp_path)
    for _ in range(40):  # alone (uav2 not seen): it listens, then claims the first term
        tick(d, clock)
        clock.t += 0.1
    assert d.market is not None and d.market.node.is_coordinator
    return d, clock, stall, net


def test_a_stop_after_the_tick_read_its_time_is_dated_after_the_stop(tmp_path: Path) -> None:
    d, clock, stall, _net = lone_coordinator(tmp_path)
    assert d.market is not None and d.worker is not None
    node = d.market.node
    try:
        read_at = clock.t
        stall.stop_wall_s = 3.0  # 15 s of mission time, three presence timeouts
        clock.t += 3.0 * SPEEDUP
        tick(d, clock, at=read_at)
        assert not node.is_coordinator  # resigned: the team may follow a newer term
        assert not d._resume_pending  # the market knows
        # ...and it listens for the team's term from the moment it runs again, so it does not
        # claim a term of its own a tick later (it would, dated at `read_at`)
        for _ in range(5):
            clock.t += 0.1
            tick(d, clock)
            assert not node.is_coordinator, clock.t
    finally:
        d.worker.close()


def test_a_stop_during_the_market_step_is_not_published_nor_flown(tmp_path: Path) -> None:
    d, clock, stall, net = lone_coordinator(tmp_path)
    assert d.market is not None and d.worker is not None
    node = d.market.node
    try:
        run = d.worker.run

        async def stopped_inside(fn: Any, *args: Any) -> Any:
            out = await run(fn, *args)
            stall.stop_wall_s = 3.0  # the process stopped while the step ran
            clock.t += 3.0 * SPEEDUP
            return out

        d.worker.run = stopped_inside  # type: ignore[method-assign]
        sent = len(net.market)
        tick(d, clock)
        d.worker.run = run  # type: ignore[method-assign]
        assert len(net.market) == sent  # what it decided before the stop stays unsent
        assert d._resume_pending and d.view.tasks == ()
        assert node.is_coordinator  # the market is told by the next tick
        tick(d, clock)
        assert not node.is_coordinator and not d._resume_pending
    finally:
        d.worker.close()


def test_a_stop_is_said_by_the_first_loop_that_measures_it_not_after_the_worker(
        tmp_path: Path) -> None:
    """The worker may be busy when the process runs again (the market step or the planner
    call it was in when stopped; under load 1-2 s wall): the daemon says it was stopped
    (`resumed`) and flies for nothing from the first loop that measures it — the autopilot
    link's, 10 Hz — not once the coordination tick gets the worker back (6-8 s of mission
    time after SIGCONT in loaded runs). The market is told at its next step, once."""
    d, clock, stall, _net = lone_coordinator(tmp_path)
    assert d.market is not None and d.worker is not None
    node = d.market.node
    said: list[tuple[str, dict[str, Any]]] = []
    event = d.event

    def record(kind: str, **fields: Any) -> None:
        said.append((kind, fields))
        event(kind, **fields)

    d.event = record  # type: ignore[method-assign]
    try:
        stall.stop_wall_s = 3.0  # 15 s of mission time
        clock.t += 3.0 * SPEEDUP
        d._set_link(d.link_up, reason="telemetry")  # the autopilot link's loop, first
        assert [f for k, f in said if k == "resumed"] == [{"stopped_s": 15.0}]
        assert d._resume_pending and node.is_coordinator  # the market is not told yet
        tick(d, clock)  # the worker is free again
        assert not node.is_coordinator and not d._resume_pending  # resigned
        assert [k for k, _ in said].count("resumed") == 1
    finally:
        d.worker.close()


# --- the autopilot's failsafe RTL on a lossy link -----------------------------------------------

def test_a_failsafe_rtl_held_up_by_an_upload_is_taken_back_after_the_grace(tmp_path: Path) -> None:
    """On a lossy command link the autopilot's failsafe fires now and then (it missed our
    heartbeats) and takes the aircraft home; the daemon takes that RTL back. An upload in
    flight holds the take-back up, and at 20 % loss one upload kept failing for longer than the
    grace: the take-back never came and the aircraft circled home with its task for five
    minutes (a fault-test run). What was seen within the grace is taken back when it can be;
    a mode change first seen after the grace is the pilot's."""
    d, _clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None
    try:
        ap = d.autopilot
        ap.telemetry = replace(ap.telemetry, mode=FlightMode.AUTO)
        d._failsafe_check(100.0)
        tel = ap.telemetry
        ap.telemetry = replace(tel, mode=FlightMode.RTL, failsafe_texts=tel.failsafe_texts + 1,
                               last_failsafe_text="Mode RTL (link-loss failsafe)")
        d._pending = object()  # type: ignore[assignment]  # an upload still retrying
        for t in range(101, 101 + int(FAILSAFE_GRACE_S) + 30):
            d._failsafe_check(float(t))
            assert not d._rejoin, t
        d._pending = None  # it got through, long after the grace
        d._failsafe_check(200.0)
        assert d._rejoin  # the failsafe's RTL is taken back now

        # back in AUTO, then RTL again with no failsafe anywhere near: the pilot's, left alone
        d._rejoin = False
        ap.telemetry = replace(ap.telemetry, mode=FlightMode.AUTO)
        d._failsafe_check(201.0)
        ap.telemetry = replace(ap.telemetry, mode=FlightMode.RTL)
        for t in range(202, 240):
            d._failsafe_check(float(t))
        assert not d._rejoin
    finally:
        d.worker.close()
