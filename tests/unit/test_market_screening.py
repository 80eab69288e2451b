"""Screened bidding: a valuer's cheap estimates pick the few candidates it values exactly, and
an auction round awards a vehicle outbid on its best task one of its alternatives."""

from __future__ import annotations

import os
from collections.abc import Iterable

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecops.fleet import Fleet, NetConfig
from ecops.market.config import MarketConfig
from ecops.market.instances import Instance, random_instance, sequential_greedy
from ecops.market.tasks import target_of
from ecops.market.valuation import ScreeningValuer, TourValuer
from ecops.market.vehicle_agent import VehicleAgent
from tests.unit.market_helpers import Invariants, single_owner_everywhere

EXAMPLES = int(os.environ.get("MARKET_EXAMPLES", "40")) // 2

SCREENED = MarketConfig(alloc_awards_per_round=0, value_shortlist=1, alloc_alternatives=3)


class NoisyScreen(TourValuer):
    """Exact tours, estimates off by up to `noise` (seeded): screening must stay safe when the
    estimates rank wrongly. Counts the value queries it answers (a work count)."""

    def __init__(self, inst: Instance, vehicle: str, noise: float, seed: int) -> None:
        super().__init__(inst.starts[vehicle], (0.0, 0.0), inst.speed_mps, inst.endurance_s,
                         inst.fuel_value)
        for t in inst.tasks:
            self.update_target(target_of(t))
        self.noise, self.seed, self.queries = noise, seed, 0

    def value_of(self, task_ids: frozenset[str]) -> float:
        self.queries += 1
        return super().value_of(task_ids)

    def _off(self, key: str) -> float:
        h = sum(ord(c) * 31 ** i for i, c in enumerate(key)) + self.seed
        return self.noise * float(np.random.default_rng(h).uniform(-1.0, 1.0))

    def insertion_gains(self, candidates: Iterable[str]) -> dict[str, float]:
        base = TourValuer.value_of(self, self.owned)
        return {t: TourValuer.value_of(self, self.owned | {t}) - base + self._off(t)
                for t in candidates}

    def removal_losses(self, bundles: Iterable[frozenset[str]]) -> list[float]:
        base = TourValuer.value_of(self, self.owned)
        return [base - TourValuer.value_of(self, self.owned - b) + self._off("".join(sorted(b)))
                for b in bundles]


def _fleet(seed: int, n: int, tasks: int, noise: float, cfg: MarketConfig,
           net: NetConfig | None = None) -> tuple[Fleet, Instance, dict[str, NoisyScreen]]:
    inst = random_instance(np.random.default_rng(seed), n, tasks)
    valuers = {v: NoisyScreen(inst, v, noise, seed) for v in inst.roster}
    fleet = Fleet(inst.roster, lambda v: valuers[v], np.random.default_rng(seed + 1), cfg, net)
    fleet.load(0.0, "screened", inst.tasks)
    return fleet, inst, valuers


def test_the_noisy_valuer_is_a_screening_valuer_and_the_tour_valuer_is_not() -> None:
    inst = random_instance(np.random.default_rng(0), 2, 3)
    assert isinstance(NoisyScreen(inst, "uav1", 0.0, 0), ScreeningValuer)
    assert not isinstance(inst.valuer("uav1"), ScreeningValuer)


def test_an_outbid_vehicle_takes_its_next_best_task_in_the_same_round() -> None:
    # Two vehicles side by side: the same task is the best for both, so a one-task bid each
    # gives one award a round; with alternatives the second vehicle takes another at once.
    inst = random_instance(np.random.default_rng(3), 2, 6)
    inst = Instance(inst.roster, {"uav1": (1500.0, 0.0), "uav2": (1500.0, 40.0)}, inst.tasks)
    valuers = {v: NoisyScreen(inst, v, 0.0, 0) for v in inst.roster}
    fleet = Fleet(inst.roster, lambda v: valuers[v], np.random.default_rng(4), SCREENED)
    fleet.load(0.0, "outbid", inst.tasks)
    fleet.run_until(30.0)
    allocs = [ev for _, ev in fleet.events if ev.kind == "allocation"]
    assert allocs and len(allocs[0].data["awards"]) == 2  # type: ignore[arg-type]
    assert sorted(t for s in fleet.allocation().values() for t in s) == sorted(
        t.id for t in inst.tasks)


def test_screening_values_only_the_shortlist_exactly() -> None:
    # Work count: per auction call a vehicle asks its holding once and `value_shortlist`
    # candidates, not every unassigned task.
    fleet, _, valuers = _fleet(5, 3, 12, 0.0, SCREENED)
    agent = fleet.nodes["uav1"].vehicle
    calls: list[int] = []
    real = VehicleAgent._bid_auction

    def counted(self: VehicleAgent, msg: object, now: float) -> None:
        before = valuers[self.id].queries
        real(self, msg, now)  # type: ignore[arg-type]
        if self is agent:
            calls.append(valuers[self.id].queries - before)

    VehicleAgent._bid_auction = counted  # type: ignore[method-assign]
    try:
        assert fleet.run_until_quiet(200.0)
    finally:
        VehicleAgent._bid_auction = real  # type: ignore[method-assign]
    assert calls and max(calls) <= 2


def test_screened_market_reaches_the_sequential_auction() -> None:
    # Exact estimates, one award a round: the screened market ends at least where the
    # classic sequential single-item auction does (trading only adds). Several awards a
    # round give up a little of that for fewer rounds (measured: up to 5 % here).
    for seed in range(4):
        ref_j = 0.0
        for cfg, share in ((MarketConfig(value_shortlist=1), 1.0), (SCREENED, 0.93)):
            fleet, inst, _ = _fleet(seed, 4, 12, 0.0, cfg)
            assert fleet.run_until_quiet(300.0)
            ref_j, _ = sequential_greedy(inst)
            assert fleet.team_value() >= share * ref_j - 1e-6, (seed, cfg)


@settings(max_examples=max(EXAMPLES, 10), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 5),
    tasks=st.integers(1, 10),
    noise=st.sampled_from([0.0, 5.0, 50.0]),
    delay_hi=st.floats(0.002, 0.3),
    loss=st.floats(0.0, 0.1),
    awards=st.sampled_from([0, 1, 2]),
)
def test_screened_bids_keep_the_protocol_invariants(
    seed: int, n: int, tasks: int, noise: float, delay_hi: float, loss: float, awards: int
) -> None:
    """Wrong estimates and several awards a round, over a lossy network: one coordinator per
    epoch, never two owners, no accepted trade lowers J, every task allocated once."""
    cfg = MarketConfig(alloc_awards_per_round=awards, value_shortlist=1, alloc_alternatives=3)
    fleet, inst, _ = _fleet(seed, n, tasks, noise, cfg,
                            NetConfig(delay_s=(0.001, delay_hi), loss=loss))
    inv = Invariants(strict=True)
    fleet.observe(inv)
    fleet.run_until(20.0)
    fleet.set_loss(20.0, 0.0)
    assert fleet.run_until_quiet(300.0), "never converged"
    fleet.run_until(fleet.now + delay_hi + 0.005)
    assert not inv.violations, inv.violations[:5]
    assert single_owner_everywhere(fleet) == []
    assert sorted(t for s in fleet.allocation().values() for t in s) == sorted(
        t.id for t in inst.tasks)
