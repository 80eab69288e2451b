"""The free-port fixture hands out distinct, bindable ports and never the MAVLink defaults."""

from __future__ import annotations

import socket
from collections.abc import Callable

from tests.conftest import RESERVED_PORTS


def test_ports_are_distinct_bindable_and_not_reserved(free_port: Callable[[], int]) -> None:
    ports = [free_port() for _ in range(50)]
    assert len(set(ports)) == len(ports)
    assert not RESERVED_PORTS & set(ports)
    for port in ports[:5]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", port))
