"""Fixtures shared by every test: free local ports that never collide with a live MAVLink stack."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator

import pytest

# Well-known MAVLink ports: other tools on this shared machine may own them.
RESERVED_PORTS = frozenset({14540, 14550, 14556, 14557, 14580})


def _probe_free_port(kind: int, taken: set[int]) -> int:
    while True:
        with socket.socket(socket.AF_INET, kind) as sock:
            sock.bind(("127.0.0.1", 0))
            port = int(sock.getsockname()[1])
        if port not in RESERVED_PORTS and port not in taken:
            taken.add(port)
            return port


@pytest.fixture
def free_port() -> Iterator[Callable[[], int]]:
    """Return a function handing out distinct free local ports (free for both UDP and TCP)."""
    taken: set[int] = set()

    def allocate() -> int:
        while True:
            port = _probe_free_port(socket.SOCK_DGRAM, taken)
            try:
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
                    sock.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port

    yield allocate
