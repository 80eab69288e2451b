"""Presence tokens at the daemon (issue 13): they cannot be signed, so a stranger can declare
hundreds. With a mission only its vehicles are peers (the rest counted as `presence:
stranger`, logged at powers of two); before one, at most `MAX_PEERS` names are kept and the
`peer` lines are rate-limited; when a mission comes, the set is cut to its roster and the
daemon asks again who is present (a member crowded out before is found).

A real `Daemon` with a real mission (tests/unit/daemon_helpers.py); the presence changes are
handed to it as the zenoh pump hands them."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import Any

import pytest

from companion.daemon import MAX_PEERS, PEER_LOG_MAX, Daemon
from companion.network import PeerPresence
from companion.security import Guard
from ecops.scenario import parse_scenario

from .daemon_helpers import ROOT, daemon

GHOSTS = 300


class Net:
    """Counts the daemon's calls to ask again who is present."""

    is_open = True

    def __init__(self) -> None:
        self.asked = 0
        self.events: list[dict[str, Any]] = []
        self.guard = Guard(None, "uav1", 0)

    def query_presence(self) -> None:
        self.asked += 1

    def publish_event(self, event: dict[str, Any]) -> None:
        self.events.append(event)


def ghosts(d: Daemon, alive: bool = True) -> None:
    for i in range(GHOSTS):
        d._on_presence(PeerPresence(f"ghost{i:03d}", alive))


def lines(caplog: pytest.LogCaptureFixture, needle: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if needle in r.getMessage()]


def test_with_a_mission_only_its_vehicles_are_peers(tmp_path: Path,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    d, _clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None
    d.worker.close()
    d.network = None
    d._on_presence(PeerPresence("uav2", True))
    ghosts(d)
    ghosts(d, alive=False)
    assert d.peers == {"uav2"}
    state = d.state()
    assert state["peers"] == ["uav2"] and state["roster"] == ["uav1", "uav2"]
    assert state["rejected"]["by_channel"] == {"presence": GHOSTS}
    assert state["rejected"]["by_reason"] == {"stranger": GHOSTS}
    logged = lines(caplog, "ghost")
    assert 1 <= len(logged) <= 10, logged  # 1, 2, 4, ... 256
    assert lines(caplog, "peer peer=uav2 alive=True")
    # A name that is no vehicle id (here one that would forge a log line) is never a peer.
    d._on_presence(PeerPresence("uav3\npeer peer=uav9 alive=True", True))
    assert d.peers == {"uav2"} and d.rejected()["by_reason"]["malformed"] == 1
    assert not lines(caplog, "peer peer=uav3")


def test_before_a_mission_the_set_and_the_log_are_bounded(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    d, _clock, _stall, _net = daemon(tmp_path)  # (its config and state directory)
    assert d.worker is not None
    d.worker.close()
    fresh = Daemon(d.cfg)
    net = Net()
    fresh.network = net  # type: ignore[assignment]
    ghosts(fresh)
    fresh._on_presence(PeerPresence("uav2", True))  # crowded out by the strangers
    assert len(fresh.peers) == MAX_PEERS and "uav2" not in fresh.peers
    assert fresh.rejected()["by_reason"] == {"overflow": GHOSTS + 1 - MAX_PEERS}
    assert len(lines(caplog, "peer peer=")) == PEER_LOG_MAX
    assert len(lines(caplog, "ignored the presence token")) <= 10
    fresh._flush_peer_lines()
    assert lines(caplog, f"{MAX_PEERS - PEER_LOG_MAX} more presence changes not logged")
    assert len(net.events) == PEER_LOG_MAX  # the events on zenoh are the same lines

    # A mission names the team: the strangers go, and the daemon asks who is present again;
    # the answer brings uav2 back (its token was there all along).
    mission = parse_scenario((ROOT / "scenarios" / "paper-fig11.toml").read_text(), "fig11")
    asyncio.run(fresh.load_mission(mission))
    assert fresh.worker is not None
    fresh.worker.close()
    assert fresh.peers == set() and net.asked == 1
    fresh._on_presence(PeerPresence("uav2", True))
    ghosts(fresh)  # the re-query's answer has them too
    assert fresh.peers == {"uav2"}
