"""The command-link relay of `ecops-sitl fly`: header parsing, forwarding, blackouts (real UDP)."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2

from testbed.relay import Relay, parse_fix


def _gpi(mod: object, t_ms: int = 12_345, lat: float = 37.7405, lon: float = -92.1402,
         rel_m: float = 120.0) -> object:
    return mod.MAVLink_global_position_int_message(  # type: ignore[attr-defined]
        t_ms, round(lat * 1e7), round(lon * 1e7), int(rel_m * 1000), int(rel_m * 1000), 1800,
        -250, 0, 9000)


@pytest.mark.parametrize("mod", [mavlink1, mavlink2], ids=["v1", "v2"])
def test_parse_fix_reads_global_position_int(mod: object) -> None:
    enc = mod.MAVLink(None, srcSystem=3, srcComponent=1)  # type: ignore[attr-defined]
    hb = mod.MAVLink_heartbeat_message(1, 3, 0, 10, 4, 3).pack(enc)  # type: ignore[attr-defined]
    data = hb + _gpi(mod).pack(enc) + hb  # type: ignore[attr-defined]
    fix = parse_fix(data, 7.0)
    assert fix is not None
    assert fix.boot_s == pytest.approx(12.345) and fix.wall_s == 7.0
    assert fix.lat == pytest.approx(37.7405) and fix.lon == pytest.approx(-92.1402)
    assert fix.rel_alt_m == pytest.approx(120.0)
    assert (fix.vn_mps, fix.ve_mps) == (pytest.approx(18.0), pytest.approx(-2.5))
    assert parse_fix(hb, 0.0) is None
    assert parse_fix(b"\x00garbage\xfd\x01", 0.0) is None


def test_parse_fix_with_trimmed_zero_payload() -> None:
    # MAVLink 2 drops trailing zero bytes of the payload; the parser pads them back.
    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mavlink2.MAVLink_global_position_int_message(1000, 1, 2, 0, 0, 0, 0, 0, 0)
    fix = parse_fix(msg.pack(enc), 0.0)
    assert fix is not None and fix.boot_s == 1.0 and fix.rel_alt_m == 0.0


def _recv(sock: socket.socket, timeout_s: float = 2.0) -> tuple[bytes, tuple[str, int]] | None:
    sock.settimeout(timeout_s)
    try:
        return sock.recvfrom(65535)
    except TimeoutError:
        return None


def test_relay_forwards_both_ways_and_blacks_out(free_port: Callable[[], int]) -> None:
    relay_port, comp_port = free_port(), free_port()
    companion = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    companion.bind(("127.0.0.1", comp_port))
    sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sitl.bind(("127.0.0.1", 0))
    relay = Relay(relay_port, comp_port, "uav1").start()
    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        packet = _gpi(mavlink2).pack(enc)  # type: ignore[attr-defined]
        sitl.sendto(packet, ("127.0.0.1", relay_port))
        got = _recv(companion)
        assert got is not None and got[0] == packet
        assert got[1] == ("127.0.0.1", relay_port)  # the companion answers the relay
        assert relay.fix is not None and relay.fix.boot_s == pytest.approx(12.345)
        companion.sendto(b"answer", got[1])
        back = _recv(sitl)
        assert back is not None and back[0] == b"answer"

        relay.blackout(0.5)
        assert relay.blacked_out
        later = _gpi(mavlink2, t_ms=20_000).pack(enc)  # type: ignore[attr-defined]
        sitl.sendto(later, ("127.0.0.1", relay_port))
        companion.sendto(b"lost", ("127.0.0.1", relay_port))
        assert _recv(companion, 0.2) is None and _recv(sitl, 0.2) is None
        # the orchestrator still sees where the aircraft is during the blackout
        deadline = time.monotonic() + 2.0
        while relay.fix.boot_s != 20.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert relay.fix.boot_s == 20.0 and relay.dropped == 2
        time.sleep(0.5)
        assert not relay.blacked_out
        sitl.sendto(packet, ("127.0.0.1", relay_port))
        assert _recv(companion) is not None
    finally:
        relay.close()
        companion.close()
        sitl.close()
