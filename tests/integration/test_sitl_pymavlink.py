"""Protocol edges of `ecops-sitl run` seen by a raw pymavlink client (a real process, real UDP).

Costs about 15 s wall in total (SITL at speed-up 20). Waits for flying are in simulation
seconds (`sim_s`), so a CPU-starved SITL makes the test slower, not failed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.integration.sitl_process import (
    Heartbeater,
    connect,
    download,
    expect,
    expect_request,
    ll,
    mavutil,
    ne,
    run_sitl,
    upload,
    wait_sim,
)

pytestmark = pytest.mark.slow
ML = mavutil.mavlink

MISSION_A = [(*ll(0, 0), 0.0), (*ll(2500, 0), 100.0), (*ll(2500, 2500), 100.0), (*ll(0, 0), 100.0)]
MISSION_B = [(*ll(0, 0), 0.0), (*ll(-900, 300), 120.0), (*ll(-900, -300), 120.0),
             (*ll(0, 0), 120.0)]


def test_mission_protocol_edges(tmp_path: Path, free_port: Callable[[], int]) -> None:
    port = free_port()
    with run_sitl(tmp_path, "--out", f"udpout:127.0.0.1:{port}", "--speedup", "20",
                  "--mission-capacity", "16"):
        conn = connect(port)
        with Heartbeater(conn):
            # Items sent out of order and repeated: the SITL keeps asking for the one it needs.
            conn.mav.mission_count_send(1, 1, 4, 0)
            expect_request(conn, 0)
            send = lambda seq: conn.mav.mission_item_int_send(  # noqa: E731
                1, 1, seq, 6, 16, int(seq == 1), 1, 0.0, 25.0, 0.0, 0.0, *MISSION_A[seq], 0)
            send(1)  # out of order
            expect_request(conn, 0)
            send(0)
            expect_request(conn, 1)
            send(0)  # repeated
            expect_request(conn, 1)
            for seq in (1, 2, 3):
                send(seq)
                if seq < 3:
                    expect_request(conn, seq + 1)
            ack = expect(conn, "MISSION_ACK")
            assert (ack.type, ack.mission_type) == (ML.MAV_MISSION_ACCEPTED, 0)

            # Download with out-of-order and repeated requests.
            conn.mav.mission_request_list_send(1, 1, 0)
            assert expect(conn, "MISSION_COUNT").count == 4
            for seq in (2, 0, 2, 3, 1):
                conn.mav.mission_request_int_send(1, 1, seq, 0)
                item = expect(conn, "MISSION_ITEM_INT", cond=lambda m, s=seq: m.seq == s)
                assert (item.x, item.y, item.z) == MISSION_A[seq]
            conn.mav.mission_request_int_send(1, 1, 9, 0)
            assert expect(conn, "MISSION_ACK").type == ML.MAV_MISSION_INVALID_SEQUENCE

            # Start it (ArduPilot personality: item 0 is home, flying starts at 1).
            conn.mav.command_long_send(1, 1, ML.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
            ack = expect(conn, "COMMAND_ACK", cond=lambda m: m.command == ML.MAV_CMD_MISSION_START)
            assert ack.result == ML.MAV_RESULT_ACCEPTED
            hb = expect(conn, "HEARTBEAT", cond=lambda m: m.custom_mode == 10)
            assert hb.autopilot == ML.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert expect(conn, "MISSION_CURRENT").seq == 1

            # An upload abandoned half-way: the SITL retries, gives up, keeps the old mission.
            conn.mav.mission_count_send(1, 1, 4, 0)
            for seq in (0, 1):
                expect_request(conn, seq)
                conn.mav.mission_item_int_send(1, 1, seq, 6, 16, int(seq == 1), 1, 0.0, 25.0,
                                               0.0, 0.0, *MISSION_B[seq], 0)
            expect_request(conn, 2)
            assert expect(conn, "MISSION_REQUEST_INT").seq == 2  # retried
            ack = expect(conn, "MISSION_ACK", cond=lambda m: m.type != 0)
            assert ack.type == ML.MAV_MISSION_OPERATION_CANCELLED
            items = download(conn)
            assert [(i.x, i.y, i.z) for i in items] == MISSION_A
            hb = expect(conn, "HEARTBEAT")
            assert hb.custom_mode == 10  # still flying mission A
            cur = expect(conn, "MISSION_CURRENT")
            # Item 1 is 2.5 km out, but a starved test process may see it passed already.
            assert cur.seq in (1, 2) and cur.mission_state == ML.MISSION_STATE_ACTIVE

            # A count above capacity is refused with NO_SPACE; the mission stays.
            conn.mav.mission_count_send(1, 1, 17, 0)
            ack = expect(conn, "MISSION_ACK")
            assert ack.type == ML.MAV_MISSION_NO_SPACE
            assert len(download(conn)) == 4

            # Unknown command: UNSUPPORTED; informational commands answer.
            conn.mav.command_long_send(1, 1, 31337, 0, 0, 0, 0, 0, 0, 0, 0)
            ack = expect(conn, "COMMAND_ACK", cond=lambda m: m.command == 31337)
            assert ack.result == ML.MAV_RESULT_UNSUPPORTED
            conn.mav.command_long_send(1, 1, ML.MAV_CMD_REQUEST_MESSAGE, 0,
                                       ML.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
            assert expect(conn, "COMMAND_ACK",
                          cond=lambda m: m.command == ML.MAV_CMD_REQUEST_MESSAGE).result == 0
            home = expect(conn, "HOME_POSITION")
            assert (home.latitude, home.longitude) == MISSION_A[0][:2]
            conn.mav.command_long_send(1, 1, ML.MAV_CMD_REQUEST_MESSAGE, 0,
                                       ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            ver = expect(conn, "AUTOPILOT_VERSION")
            assert ver.capabilities & ML.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            conn.mav.command_long_send(1, 1, ML.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       ML.MAVLINK_MSG_ID_BATTERY_STATUS, -1, 0, 0, 0, 0, 0)
            assert expect(conn, "COMMAND_ACK", cond=lambda m: m.command == 511).result == 0
            wait_sim(conn, 2.0)  # one may have been in flight
            seen: list[str] = []
            hook = lambda _c, m: seen.append(m.get_type())  # noqa: E731
            conn.message_hooks.append(hook)
            wait_sim(conn, 5.0)  # five periods of the default 1 Hz stream
            conn.message_hooks.remove(hook)
            assert "BATTERY_STATUS" not in seen and "SYS_STATUS" in seen

            # The mission the abandoned upload did not replace is still flown.
            reached = expect(conn, "MISSION_ITEM_REACHED", sim_s=400.0)
            assert reached.seq in (1, 2)
            pos = expect(conn, "GLOBAL_POSITION_INT")
            n, e = ne(*MISSION_A[reached.seq][:2])
            assert math.hypot(*(a - b for a, b in zip(ne(pos.lat, pos.lon), (n, e),
                                                      strict=True))) < 100.0

            # Clear: the mission is gone, ArduPlane falls back to RTL.
            conn.mav.mission_clear_all_send(1, 1, 0)
            assert expect(conn, "MISSION_ACK").type == ML.MAV_MISSION_ACCEPTED
            assert expect(conn, "HEARTBEAT", sim_s=5.0, cond=lambda m: m.custom_mode == 11)
            assert download(conn) == []


def test_second_uploader_is_denied_while_a_transfer_runs(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    port = free_port()
    with run_sitl(tmp_path, "--out", f"udpout:127.0.0.1:{port}", "--speedup", "5",
                  "--instance", "7", "--autopilot", "px4"):
        conn = connect(port, sysid=7)
        hb = expect(conn, "HEARTBEAT")
        assert hb.autopilot == ML.MAV_AUTOPILOT_PX4
        assert conn.target_system == 7
        conn.mav.mission_count_send(7, 1, 4, 0)
        expect_request(conn, 0)
        other = ML.MAVLink(conn, srcSystem=255, srcComponent=190)
        conn.write(other.mission_count_encode(7, 1, 2, 0).pack(other))
        ack = expect(conn, "MISSION_ACK", cond=lambda m: m.target_system == 255)
        assert ack.type == ML.MAV_MISSION_DENIED
        # The first transfer is unaffected.
        for seq in range(4):
            conn.mav.mission_item_int_send(7, 1, seq, 6, 16, int(seq == 1), 1, 0.0, 25.0, 0.0,
                                           0.0, *MISSION_B[seq], 0)
            if seq < 3:
                expect_request(conn, seq + 1, target=7)
        ack = expect(conn, "MISSION_ACK", cond=lambda m: m.target_system == 7)
        assert ack.type == ML.MAV_MISSION_ACCEPTED
        # PX4 personality: current stays 0 after upload, item 0 is flown.
        assert expect(conn, "MISSION_CURRENT").seq == 0
        main_auto, sub_mission = 4, 4
        conn.mav.command_long_send(7, 1, ML.MAV_CMD_DO_SET_MODE, 0, 1, main_auto, sub_mission,
                                   0, 0, 0, 0)
        ack = expect(conn, "COMMAND_ACK", cond=lambda m: m.command == ML.MAV_CMD_DO_SET_MODE)
        assert ack.result == ML.MAV_RESULT_ACCEPTED
        hb = expect(conn, "HEARTBEAT", cond=lambda m: m.custom_mode == (4 << 16) | (4 << 24))
        assert hb.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED
        assert upload(conn, MISSION_B, target=7) == ML.MAV_MISSION_ACCEPTED


def _command(conn: object, cmd: int, *params: float) -> int:
    p = [*params, *[0.0] * (7 - len(params))]
    conn.mav.command_long_send(1, 1, cmd, 0, *p)  # type: ignore[attr-defined]
    return int(expect(conn, "COMMAND_ACK", cond=lambda m: m.command == cmd).result)


def test_takeoff_from_the_ground_then_loiter_and_rtl_commands(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    port = free_port()
    with run_sitl(tmp_path, "--out", f"udpout:127.0.0.1:{port}", "--speedup", "20",
                  "--on-ground"):
        conn = connect(port)
        with Heartbeater(conn):
            state = expect(conn, "EXTENDED_SYS_STATE")
            assert state.landed_state == ML.MAV_LANDED_STATE_ON_GROUND
            hb = expect(conn, "HEARTBEAT")
            assert not hb.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED
            assert _command(conn, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 40.0) \
                == ML.MAV_RESULT_DENIED  # disarmed
            assert _command(conn, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ML.MAV_RESULT_ACCEPTED
            assert _command(conn, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 40.0) \
                == ML.MAV_RESULT_ACCEPTED
            expect(conn, "HEARTBEAT", sim_s=2.0, cond=lambda m: m.custom_mode == 13)
            # ArduPlane: TAKEOFF climbs to the altitude, then loiters there.
            expect(conn, "HEARTBEAT", sim_s=120.0, cond=lambda m: m.custom_mode == 12)
            pos = expect(conn, "GLOBAL_POSITION_INT")
            assert 30_000 <= pos.relative_alt <= 50_000
            assert expect(conn, "EXTENDED_SYS_STATE").landed_state == ML.MAV_LANDED_STATE_IN_AIR
            assert _command(conn, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ML.MAV_RESULT_DENIED

            # Loiter at a commanded point (COMMAND_INT, relative altitude).
            lat, lon = ll(600, 400)
            conn.mav.command_int_send(1, 1, 6, ML.MAV_CMD_NAV_LOITER_UNLIM, 0, 0, 0, 0, 0, 0,
                                      lat, lon, 80.0)
            ack = expect(conn, "COMMAND_ACK",
                         cond=lambda m: m.command == ML.MAV_CMD_NAV_LOITER_UNLIM)
            assert ack.result == ML.MAV_RESULT_ACCEPTED

            def near(n: float, e: float, radius_m: float) -> Callable[[object], bool]:
                def check(m: object) -> bool:
                    pn, pe = ne(m.lat, m.lon)  # type: ignore[attr-defined]
                    return bool(math.hypot(pn - n, pe - e) < radius_m)
                return check

            pos = expect(conn, "GLOBAL_POSITION_INT", sim_s=120.0, cond=near(600, 400, 100.0))
            wait_sim(conn, 30.0)
            pos = expect(conn, "GLOBAL_POSITION_INT", cond=near(600, 400, 100.0))
            assert abs(pos.relative_alt / 1000 - 80.0) < 10.0

            assert _command(conn, ML.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ML.MAV_RESULT_ACCEPTED
            expect(conn, "HEARTBEAT", sim_s=2.0, cond=lambda m: m.custom_mode == 11)
            expect(conn, "GLOBAL_POSITION_INT", sim_s=120.0, cond=near(0, 0, 120.0))
