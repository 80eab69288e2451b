"""Fault injection and tlog format of the SITL's link layer (sitl.link), no sockets."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl.link import Dropout, EndpointError, LinkFaults, TlogWriter, open_endpoint, parse_dropout


def test_parse_dropout() -> None:
    assert parse_dropout("60:20") == Dropout(60.0, 20.0, None)
    assert parse_dropout("0:1.5:1") == Dropout(0.0, 1.5, 1)
    for bad in ("60", "a:b", "10:0", "-1:5", "1:2:3:4", "1:2:-1"):
        with pytest.raises(ValueError, match="START_S"):
            parse_dropout(bad)


def test_dropout_window_is_half_open_and_per_link() -> None:
    faults = LinkFaults((Dropout(10.0, 5.0, 1),), 0.0, seed=0)
    assert not faults.drop(9.99, 1)
    assert faults.drop(10.0, 1)
    assert faults.drop(14.99, 1)
    assert not faults.drop(15.0, 1)
    assert not faults.drop(12.0, 0)  # another endpoint is unaffected
    assert faults.dropped == 2


def test_random_loss_rate_and_seed() -> None:
    a = LinkFaults((), 20.0, seed=7)
    b = LinkFaults((), 20.0, seed=7)
    da = [a.drop(0.0, 0) for _ in range(20_000)]
    assert da == [b.drop(0.0, 0) for _ in range(20_000)]
    assert 0.19 < sum(da) / len(da) < 0.21
    assert not any(LinkFaults((), 0.0, seed=7).drop(0.0, 0) for _ in range(1000))


def test_tlog_is_readable_by_pymavlink(tmp_path: Path) -> None:
    packer = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    path = tmp_path / "x.tlog"
    w = TlogWriter(path)
    for i in range(3):
        msg = mavlink.MAVLink_heartbeat_message(1, 3, 0, 10 + i, 4, 3)
        w.write(1_700_000_000_000_000 + i * 250_000, bytes(msg.pack(packer)))
    w.close()
    raw = path.read_bytes()
    assert struct.unpack(">Q", raw[:8])[0] == 1_700_000_000_000_000
    log = mavutil.mavlink_connection(str(path))
    got = []
    while (m := log.recv_match()) is not None:
        got.append((m.get_type(), m.custom_mode, round(m._timestamp, 2)))
    assert got == [("HEARTBEAT", 10, 1_700_000_000.0), ("HEARTBEAT", 11, 1_700_000_000.25),
                   ("HEARTBEAT", 12, 1_700_000_000.5)]


@pytest.mark.parametrize("spec", ["serial:/dev/x", "udpout:127.0.0.1", "udpout::14601",
                                  "tcpin:0.0.0.0:99999", "udpin:0.0.0.0:x"])
def test_malformed_endpoints_are_rejected(spec: str) -> None:
    with pytest.raises(EndpointError, match="bad endpoint"):
        open_endpoint(spec, 1, 1)
