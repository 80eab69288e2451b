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
