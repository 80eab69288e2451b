"""Fixtures shared by every test: free local ports that never collide with a live MAVLink stack."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from testbed.children import RESERVED_PORTS, free_ports

__all__ = ["RESERVED_PORTS", "free_port"]


@pytest.fixture
def free_port() -> Iterator[Callable[[], int]]:
    """Return a function handing out distinct free local ports (free for both UDP and TCP),
    never a well-known MAVLink or zenoh one (`testbed.children.RESERVED_PORTS`)."""
    taken: set[int] = set()

    def allocate() -> int:
        while True:
            [port] = free_ports(1)
            if port not in taken:
                taken.add(port)
                return port

    yield allocate
