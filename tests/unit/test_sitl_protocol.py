"""Mission-transfer invariants of the SITL's sans-I/O MAVLink server (sitl.protocol), hypothesis.

Two clients interleave uploads (counts, items in any order, repeats, out-of-range sequence
numbers, cancels, clears) and silences long enough for the server's retries and time-out.
Whatever the order, the stored mission is always a complete upload (never a partial one),
changes only with an ACCEPTED ack to the client whose upload it was, and every request and
ack goes to the right client.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from sitl.personality import ARDUPILOT
from sitl.protocol import AutopilotServer, ServerConfig
from sitl.vehicle import Home, Vehicle, VehicleConfig

ML = mavlink
CLIENTS = ((1, 191), (255, 190))
CAPACITY = 6
_VEHICLE: Vehicle | None = None


def _vehicle() -> Vehicle:
    # One JSBSim instance for every example: loading the airframe is the slow part, and the
    # server under test never steps the flight model.
    global _VEHICLE
    if _VEHICLE is None:
        _VEHICLE = Vehicle(VehicleConfig(home=Home(37.7405, -92.1402, 0.0, 0.0)))
    _VEHICLE.replace_mission(())
    _VEHICLE.drain_events()
    return _VEHICLE


def _lat_lon(seq: int) -> tuple[int, int]:
    return 377_405_000 + 10_000 * seq, -921_402_000 + 10_000 * seq


@dataclass
class Client:
    sysid: int
    compid: int
    packer: Any = None
    gen: int = -1  # tag of this client's latest upload (its items carry z = 100 + gen)
    count: int = 0
    acks: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.packer = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)


def _deliver(server: AutopilotServer, client: Client, msg: Any, wall_s: float) -> None:
    buf = msg.pack(client.packer)
    decoded = mavlink.MAVLink(None).decode(bytearray(buf))
    server.receive(decoded, 0, wall_s)


ops = st.lists(
    st.one_of(
        st.tuples(st.just("count"), st.integers(0, 1), st.integers(0, CAPACITY + 1)),
        st.tuples(st.just("item"), st.integers(0, 1), st.integers(0, CAPACITY + 1)),
        st.tuples(st.just("next"), st.integers(0, 1), st.just(0)),  # answer the last request
        # Send the item the server last asked *anyone* for (a confused or hostile client).
        st.tuples(st.just("snoop"), st.integers(0, 1), st.just(0)),
        st.tuples(st.just("cancel"), st.integers(0, 1), st.just(0)),
        st.tuples(st.just("clear"), st.integers(0, 1), st.just(0)),
        st.tuples(st.just("wait"), st.just(0), st.integers(1, 12)),  # tenths of a wall second
    ),
    max_size=60,
)


@settings(max_examples=200, deadline=None)
@given(ops)
def test_stored_mission_is_always_a_complete_upload(script: list[tuple[str, int, int]]) -> None:
    v = _vehicle()
    server = AutopilotServer(v, ServerConfig(system_id=1, personality=ARDUPILOT,
                                             mission_capacity=CAPACITY))
    clients = [Client(*c) for c in CLIENTS]
    uploads: dict[int, tuple[int, int]] = {}  # gen -> (client index, count)
    last_request: dict[int, int] = {}
    last_any: int | None = None
    gen = 0
    wall = 0.0
    installed: int | None = None  # gen of the stored mission; None: empty

    def item(c: Client, seq: int) -> Any:
        lat, lon = _lat_lon(seq)
        return ML.MAVLink_mission_item_int_message(1, 1, seq, 6, 16, int(seq == 1), 1, 0.0,
                                                   0.0, 0.0, 0.0, lat, lon, 100.0 + c.gen, 0)

    for op, who, arg in script:
        c = clients[who]
        wall += 0.05
        if op == "count":
            c.gen, c.count = gen, arg
            uploads[gen] = (who, arg)
            gen += 1
            _deliver(server, c, ML.MAVLink_mission_count_message(1, 1, arg, 0), wall)
        elif op == "item" and c.gen >= 0:
            _deliver(server, c, item(c, arg), wall)
        elif op == "next" and c.gen >= 0 and who in last_request:
            _deliver(server, c, item(c, last_request[who]), wall)
        elif op == "snoop" and c.gen >= 0 and last_any is not None:
            _deliver(server, c, item(c, last_any), wall)
        elif op == "cancel":
            _deliver(server, c, ML.MAVLink_mission_ack_message(
                1, 1, ML.MAV_MISSION_OPERATION_CANCELLED, 0), wall)
        elif op == "clear":
            _deliver(server, c, ML.MAVLink_mission_clear_all_message(1, 1, 0), wall)
        elif op == "wait":
            wall += arg / 10.0
        server.tick(wall)

        for _link, msg in server.take_outgoing():
            mtype = msg.get_type()
            if mtype not in ("MISSION_REQUEST_INT", "MISSION_ACK"):
                continue
            target = [i for i, cl in enumerate(clients)
                      if (cl.sysid, cl.compid) == (msg.target_system, msg.target_component)]
            assert len(target) == 1, f"{mtype} to an unknown client {msg}"
            t = target[0]
            if mtype == "MISSION_REQUEST_INT":
                assert 0 <= msg.seq < clients[t].count
                last_request[t] = msg.seq
                last_any = msg.seq
            else:
                clients[t].acks.append(msg.type)
                last_request.pop(t, None)

        # The stored mission is empty or exactly one client's complete upload.
        items = v.mission
        if not items:
            if installed is not None:
                # Emptied: by a clear or a zero-count upload, both acknowledged.
                assert op == "clear" or (op, arg) == ("count", 0), (op, installed)
            installed = None
            continue
        tags = {it.z for it in items}
        assert len(tags) == 1, f"items from several uploads: {sorted(tags)}"
        g = round(tags.pop() - 100.0)
        owner, count = uploads[g]
        assert len(items) == count
        assert [it.seq for it in items] == list(range(count))
        assert [(it.x, it.y) for it in items] == [_lat_lon(s) for s in range(count)]
        if g != installed:
            # Newly installed: only now, and the uploader got ACCEPTED for it.
            assert op in ("item", "next", "snoop") and who == owner, (op, who, owner)
            assert clients[owner].acks and clients[owner].acks[-1] == ML.MAV_MISSION_ACCEPTED
            installed = g


@settings(max_examples=50, deadline=None)
@given(st.integers(CAPACITY + 1, 500))
def test_a_count_above_capacity_is_refused_and_changes_nothing(count: int) -> None:
    v = _vehicle()
    server = AutopilotServer(v, ServerConfig(mission_capacity=CAPACITY))
    c = Client(*CLIENTS[0])
    _deliver(server, c, ML.MAVLink_mission_count_message(1, 1, count, 0), 0.0)
    acks = [m for _, m in server.take_outgoing() if m.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [ML.MAV_MISSION_NO_SPACE]
    assert v.mission == ()


def test_failsafe_watches_the_configured_system_only() -> None:
    """--controller 1 (any component of system 1): another GCS's heartbeats do not count."""
    from sitl import missions as mi
    from sitl.vehicle import Mode

    v = Vehicle(VehicleConfig(home=Home(37.7405, -92.1402, 0.0, 0.0)))
    server = AutopilotServer(v, ServerConfig(failsafe_timeout_s=5.0, controller=(1, 0)))
    legs = [(0, 0), (3000, 0), (3000, 3000)]
    items = []
    for seq, (n, e) in enumerate(legs):
        lat, lon = v.frame.to_geo(n, e)
        items.append(mi.MissionItem(seq, 6, 16, 0, 1, 0, 0, 0, 0, round(lat * 1e7),
                                    round(lon * 1e7), 100.0))
    v.replace_mission(tuple(items))
    assert v.start_mission()
    companion, other_gcs, companion2 = Client(1, 191), Client(255, 190), Client(1, 192)

    def fly(seconds: float, beating: list[Client]) -> list[tuple[float, Mode]]:
        modes = []
        next_beat = v.t_s
        for _ in range(round(seconds / v.ctrl_dt_s)):
            if v.t_s >= next_beat:
                for c in beating:
                    _deliver(server, c, ML.MAVLink_heartbeat_message(
                        ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3), v.t_s)
                next_beat += 1.0
            v.step()
            server.tick(v.t_s)
            server.take_outgoing()
            modes.append((v.t_s, v.mode))
        return modes

    assert all(m is Mode.AUTO for _, m in fly(20.0, [companion, other_gcs]))
    seq = v.current_seq
    t_silent = v.t_s - 1.0  # the last companion heartbeat went out on the whole second
    modes = fly(10.0, [other_gcs])
    t_rtl = next(t for t, m in modes if m is Mode.RTL)
    assert 5.0 < t_rtl - t_silent <= 5.0 + 2 * v.ctrl_dt_s
    assert server.failsafe
    fly(3.0, [other_gcs, companion2])  # back, from another component of system 1
    assert not server.failsafe and v.mode is Mode.RTL  # waits for the controller's AUTO
    _deliver(server, companion2, ML.MAVLink_command_long_message(
        1, 1, ML.MAV_CMD_DO_SET_MODE, 0, 1, 10, 0, 0, 0, 0, 0), v.t_s)
    assert v.mode is Mode.AUTO and v.current_seq == seq
