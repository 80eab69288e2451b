"""Command replies that are not answers, over real zenoh sessions (two in this process, on a
free loopback port): a vehicle that does not answer in time is no answer, not a refused one;
an error reply from anyone else is refused and counted."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from companion.config import ZenohConfig
from companion.network import key, open_client, query
from companion.security import Guard

pytestmark = pytest.mark.slow

TEAM = "answers"


def sessions(port: int) -> tuple[Any, Any]:
    a = open_client(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    b = open_client(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    return a, b


def refused(guard: Guard) -> dict[tuple[str, str], int]:
    return dict(guard.items())


def test_a_query_that_times_out_is_no_answer_and_an_error_reply_is_refused(
        free_port: Callable[[], int]) -> None:
    vehicle, client = sessions(free_port())
    held: list[Any] = []
    lock = threading.Lock()

    def silent(q: Any) -> None:
        with lock:
            held.append(q)  # never answered: the query times out

    try:
        qa = vehicle.declare_queryable(key(TEAM, "cmd", "uav1"), silent)
        time.sleep(0.5)  # (the declaration reaches the client)
        guard = Guard(None, "client", 0)
        assert query(client, TEAM, "uav1", {"cmd": "status"}, timeout_s=0.5, guard=guard) == []
        assert held, "the query reached the vehicle"
        assert refused(guard) == {}
        qa.undeclare()

        def erring(q: Any) -> None:
            q.reply_err(b"no such thing")

        qb = vehicle.declare_queryable(key(TEAM, "cmd", "uav1"), erring)
        time.sleep(0.5)
        replies = query(client, TEAM, "uav1", {"cmd": "status"}, timeout_s=2.0, guard=guard)
        assert replies == [] and refused(guard) == {("answer", "malformed"): 1}
        qb.undeclare()
    finally:
        with lock:
            held.clear()
        client.close()
        vehicle.close()
