"""Link-loss failsafe and scheduled dropouts of `ecops-sitl run` against a pymavlink controller.

The controller is a raw pymavlink client (system 1, component 191, like a companion) that
sends heartbeats at 10 Hz wall. About 20 s wall for both tests (speed-up 20).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.integration.sitl_process import (
    Heartbeater,
    connect,
    expect,
    ll,
    mavutil,
    ne,
    read_tlog,
    run_sitl,
    upload,
    wait_sim,
)

pytestmark = pytest.mark.slow
ML = mavutil.mavlink
AUTO, RTL = 10, 11
SPEEDUP = "20"
TIMEOUT_S = 70.0  # sim seconds = 3.5 s wall: the floor for a 1 Hz-wall sender at speed-up 20
MISSION = [(*ll(0, 0), 0.0), (*ll(800, 0), 100.0), (*ll(800, 2500), 100.0), (*ll(0, 0), 100.0)]


def _start(conn: object) -> None:
    assert upload(conn, MISSION) == ML.MAV_MISSION_ACCEPTED
    conn.mav.command_long_send(1, 1, ML.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)  # type: ignore[attr-defined]
    expect(conn, "HEARTBEAT", sim_s=10.0, cond=lambda m: m.custom_mode == AUTO)


def _set_auto(conn: object) -> None:
    conn.mav.command_long_send(1, 1, ML.MAV_CMD_DO_SET_MODE, 0,  # type: ignore[attr-defined]
                               ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO, 0, 0, 0, 0, 0)
    ack = expect(conn, "COMMAND_ACK", cond=lambda m: m.command == ML.MAV_CMD_DO_SET_MODE)
    assert ack.result == ML.MAV_RESULT_ACCEPTED


def _heading_home(records: list, t0: float, t1: float) -> None:
    pts = [(r.t_s, ne(r.msg.lat, r.msg.lon), r.msg) for r in records
           if r.msg.get_type() == "GLOBAL_POSITION_INT" and t0 <= r.t_s <= t1]
    assert len(pts) > 20
    assert math.hypot(*pts[-1][1]) < math.hypot(*pts[0][1]) - 100.0
    _, (n, e), msg = pts[-1]
    course = math.atan2(msg.vy, msg.vx)
    to_home = math.atan2(-e, -n)
    assert abs((course - to_home + math.pi) % (2 * math.pi) - math.pi) < math.radians(30)


def test_heartbeat_loss_rtl_then_resume(tmp_path: Path, free_port: Callable[[], int]) -> None:
    port = free_port()
    tlog = tmp_path / "fs.tlog"
    with run_sitl(tmp_path, "--out", f"udpout:127.0.0.1:{port}", "--speedup", SPEEDUP,
                  "--failsafe-timeout", str(TIMEOUT_S), "--tlog", str(tlog)) as sitl:
        conn = connect(port)
        with Heartbeater(conn, rate_hz=10.0) as hb:
            _start(conn)
            expect(conn, "MISSION_CURRENT", sim_s=150.0, cond=lambda m: m.seq == 2)
            wait_sim(conn, 5.0)
            hb.paused.set()  # the companion falls silent
            expect(conn, "HEARTBEAT", sim_s=TIMEOUT_S + 10.0, cond=lambda m: m.custom_mode == RTL)
            wait_sim(conn, 25.0)  # in RTL, flying home
            hb.paused.clear()
            expect(conn, "STATUSTEXT", sim_s=10.0, cond=lambda m: "regained" in m.text)
            cur = expect(conn, "MISSION_CURRENT", sim_s=5.0)
            assert cur.seq == 2 and cur.mission_state == ML.MISSION_STATE_PAUSED
            _set_auto(conn)
            expect(conn, "HEARTBEAT", sim_s=5.0, cond=lambda m: m.custom_mode == AUTO)
            assert expect(conn, "MISSION_CURRENT", sim_s=5.0).seq == 2  # resumed where it was
            reached = expect(conn, "MISSION_ITEM_REACHED", sim_s=400.0)
            assert reached.seq == 2
        assert "Failsafe: GCS long" in sitl.output()

    records = read_tlog(tlog)
    ours = [r for r in records if r.msg.get_srcComponent() == 1]
    t_rtl = next(r.t_s for r in ours
                 if r.msg.get_type() == "HEARTBEAT" and r.msg.custom_mode == RTL)
    t_last_hb = max(r.t_s for r in records if r.msg.get_type() == "HEARTBEAT"
                    and r.msg.get_srcComponent() == 191 and r.t_s < t_rtl)
    assert TIMEOUT_S <= t_rtl - t_last_hb <= TIMEOUT_S + 1.0
    _heading_home(ours, t_rtl + 8.0, t_rtl + 22.0)


def test_scheduled_dropout_blacks_out_both_ways(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    port = free_port()
    tlog = tmp_path / "dropout.tlog"
    start_s, duration_s = 20.0, TIMEOUT_S + 10.0
    with run_sitl(tmp_path, "--out", f"udpout:127.0.0.1:{port}", "--speedup", SPEEDUP,
                  "--failsafe-timeout", str(TIMEOUT_S), "--tlog", str(tlog),
                  "--dropout", f"{start_s}:{duration_s}"):
        conn = connect(port)
        with Heartbeater(conn, rate_hz=10.0):
            _start(conn)
            # The failsafe fires inside the blackout, so RTL is first seen after it ends.
            expect(conn, "HEARTBEAT", sim_s=start_s + duration_s + 20.0,
                   cond=lambda m: m.custom_mode == RTL)
            boot = expect(conn, "SYSTEM_TIME", sim_s=5.0).time_boot_ms / 1000.0
            assert boot >= start_s + duration_s - 1.0
            _set_auto(conn)
            cur = expect(conn, "MISSION_CURRENT", sim_s=5.0, cond=lambda m: m.mission_state == 3)
            reached = expect(conn, "MISSION_ITEM_REACHED", sim_s=400.0)
            assert reached.seq == cur.seq  # rejoined the plan at the item it was flying

    records = read_tlog(tlog)
    # tlog stamps are unix time = SITL start + simulation time; SYSTEM_TIME gives the start.
    st = next(r.msg for r in records if r.msg.get_type() == "SYSTEM_TIME")
    base = st.time_unix_usec / 1e6 - st.time_boot_ms / 1000.0
    sim = [r.t_s - base for r in records]
    assert [t for t in sim if start_s + 0.1 < t < start_s + duration_s - 0.1] == []
    assert min(sim) < start_s and max(sim) > start_s + duration_s
