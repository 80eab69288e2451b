"""Allocation quality of the protocol (TourValuer, obstacle-free): against the exhaustive
optimum on small instances and against a sequential single-item greedy auction on larger ones."""

from __future__ import annotations

import numpy as np
import pytest

from ecops.market.config import MarketConfig
from ecops.market.instances import exhaustive_optimum, sequential_greedy
from tests.unit.market_helpers import make_fleet

CFG = MarketConfig()


@pytest.mark.heavy
def test_small_instances_reach_the_exhaustive_optimum() -> None:
    ratios = []
    for seed in range(12):
        fleet, inst = make_fleet(1000 + seed, 2 + seed % 2, 4 + seed % 5, CFG)
        assert fleet.run_until_quiet(300.0), seed
        opt, _ = exhaustive_optimum(inst)
        assert opt > 0
        ratios.append(fleet.team_value() / opt)
    assert min(ratios) >= 0.90, ratios
    assert float(np.mean(ratios)) >= 0.97, ratios


@pytest.mark.heavy
def test_four_vehicles_twenty_targets_at_least_the_greedy_auction() -> None:
    wins = 0
    for seed in range(8):
        fleet, inst = make_fleet(2000 + seed, 4, 20, CFG)
        assert fleet.run_until_quiet(600.0), seed
        greedy, _ = sequential_greedy(inst)
        wins += fleet.team_value() >= greedy - 1e-9
        assert sum(len(s) for s in fleet.allocation().values()) == 20
    assert wins == 8  # >= 95 % of instances
