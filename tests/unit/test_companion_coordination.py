"""The daemon's market settings (`companion.coordination.market_config`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.coordination import TRADE_MIN_GAIN_FRACTION, market_config
from ecops.market import MarketConfig
from ecops.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]


def test_a_trade_must_gain_more_than_the_planners_noise() -> None:
    """Trades of 0.01-0.6 (rewards 100) were half of all in the fault runs, the same task
    sold back a round later: the daemons want 1 % of the smallest reward."""
    text = (ROOT / "scenarios" / "paper-fig11.toml").read_text()
    mission = parse_scenario(text, "fig11")
    assert market_config(5.0, 1.0, mission).min_gain == pytest.approx(
        TRADE_MIN_GAIN_FRACTION * 100.0) == pytest.approx(1.0)
    cheap = parse_scenario(text.replace("reward = 100.0", "reward = 5.0", 1), "fig11")
    assert sorted(t.reward for t in cheap.targets)[0] == 5.0
    assert market_config(5.0, 1.0, cheap).min_gain == pytest.approx(0.05)
    assert market_config(5.0, 1.0).min_gain == MarketConfig.min_gain  # no mission: the library's
    # the time limits do not depend on it
    a, b = market_config(5.0, 1.0, mission), market_config(5.0, 1.0)
    assert (a.phase_limit_s, a.presence_timeout_s) == (b.phase_limit_s, b.presence_timeout_s)


class _Wall:
    """A wall clock that advances by `per_read_s` every time it is read: each message the
    step reads costs that much (a loaded machine's valuations)."""

    def __init__(self, per_read_s: float) -> None:
        self.t = 0.0
        self.per_read_s = per_read_s

    def __call__(self) -> float:
        self.t += self.per_read_s
        return self.t


def test_a_long_inbox_is_read_over_several_steps_and_the_term_is_heard_meanwhile() -> None:
    """A coordinator's broadcasts go out when its step returns. Reading a long inbox (bids to
    value) took its daemons 1-2.4 s wall per step under load, longer than its followers wait
    for a word from the term: the step now reads for its budget, leaves the rest for the next
    one and sends the heartbeat meanwhile; nothing heard is lost or read twice."""
    from companion.coordination import MarketCoordination
    from companion.planning import make_planner
    from ecops.market import decode
    from ecops.market.messages import Heartbeat

    mission = parse_scenario((ROOT / "scenarios" / "paper-fig11.toml").read_text(), "fig11")
    cfg = market_config(5.0, 1.0, mission)
    wall = _Wall(0.1)
    nodes = {v: MarketCoordination(mission, v, make_planner(mission, v, 7), cfg,
                                   clock=wall if v == "uav1" else _Wall(0.0))
             for v in ("uav1", "uav2")}
    boxes: dict[str, list[tuple[str, bytes]]] = {"uav1": [], "uav2": []}
    heard: list[tuple[str, bytes]] = []  # what uav2 sent
    alive = frozenset(nodes)
    now = 0.0
    for i in range(200):  # both run, hearing each other; uav1 (lowest index) coordinates
        for v, node in nodes.items():
            inbox, boxes[v] = boxes[v], []
            out, _ = node.step(inbox, alive if i == 0 else None, [], now)
            other = "uav2" if v == "uav1" else "uav1"
            boxes[other] += [(v, b) for b in out]
            if v == "uav2":
                heard += [(v, b) for b in out]
        now += 0.1
    coord = nodes["uav1"]
    assert coord.node.is_coordinator and nodes["uav2"].node.vehicle.coordinator == "uav1"
    assert heard
    now += cfg.heartbeat_s  # a heartbeat is due
    received = coord.received
    inbox = [heard[-1]] * 20  # (read once each: an old message changes nothing)
    out, _ = coord.step(inbox, None, [], now, 0.0, 0.25)
    assert 0 < coord.backlog < 20  # it stopped reading when the budget was spent...
    assert any(isinstance(decode(b), Heartbeat) for b in out)  # ...and the term is heard
    steps = 1
    while coord.backlog:
        now += 0.1
        coord.step([], None, [], now, 0.0, 0.25)
        steps += 1
        assert steps < 20
    assert coord.received - received == 20 and steps > 2
