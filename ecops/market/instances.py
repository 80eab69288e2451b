"""Random obstacle-free allocation instances and the two reference allocators.

`exhaustive_optimum` tries every assignment of tasks to vehicles (every task assigned, as the
protocol does); `sequential_greedy` is the classic sequential single-item auction: award the
(vehicle, task) pair with the highest marginal value, repeat. Both use the same valuers as
the agents, so they measure the protocol, not the valuation.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ecops.market.messages import TaskSpec
from ecops.market.tasks import target_of
from ecops.market.valuation import TourValuer
from ecops.mission import NE


@dataclass(frozen=True)
class Instance:
    roster: tuple[str, ...]
    starts: Mapping[str, NE]
    tasks: tuple[TaskSpec, ...]
    speed_mps: float = 18.0
    endurance_s: float = 1200.0
    fuel_value: float = 300.0

    def valuer(self, vehicle: str) -> TourValuer:
        v = TourValuer(
            self.starts[vehicle], (0.0, 0.0), self.speed_mps, self.endurance_s, self.fuel_value
        )
        for t in self.tasks:
            v.update_target(target_of(t))
        return v


def random_instance(
    rng: np.random.Generator, n_vehicles: int, n_tasks: int, size_m: float = 4000.0
) -> Instance:
    """Vehicles and targets uniform in a square field around home; rewards comparable to the
    fuel cost of reaching them, so the allocation matters."""
    half = size_m / 2
    roster = tuple(f"uav{i + 1}" for i in range(n_vehicles))
    starts = {v: (float(rng.uniform(-half, half)), float(rng.uniform(-half, half))) for v in roster}
    tasks = tuple(
        TaskSpec(
            id=f"t{i + 1}",
            lat=0.0,
            lon=0.0,
            north_m=float(rng.uniform(-half, half)),
            east_m=float(rng.uniform(-half, half)),
            reward=float(rng.uniform(30.0, 80.0)),
        )
        for i in range(n_tasks)
    )
    return Instance(roster, starts, tasks)


def team_value(valuers: Mapping[str, TourValuer], alloc: Mapping[str, frozenset[str]]) -> float:
    return sum(valuers[v].value_of(alloc.get(v, frozenset())) for v in valuers)


def exhaustive_optimum(inst: Instance) -> tuple[float, dict[str, frozenset[str]]]:
    vals = {v: inst.valuer(v) for v in inst.roster}
    ids = [t.id for t in inst.tasks]
    best: tuple[float, dict[str, frozenset[str]]] = (float("-inf"), {})
    for combo in itertools.product(range(len(inst.roster)), repeat=len(ids)):
        alloc = {
            v: frozenset(t for t, k in zip(ids, combo, strict=True) if k == i)
            for i, v in enumerate(inst.roster)
        }
        j = team_value(vals, alloc)
        if j > best[0]:
            best = (j, alloc)
    return best


def sequential_greedy(
    inst: Instance, roster: Sequence[str] | None = None
) -> tuple[float, dict[str, frozenset[str]]]:
    names = tuple(roster or inst.roster)
    vals = {v: inst.valuer(v) for v in names}
    alloc = {v: frozenset[str]() for v in names}
    left = sorted(t.id for t in inst.tasks)
    while left:
        pick = max(
            (
                (vals[v].value_of(alloc[v] | {t}) - vals[v].value_of(alloc[v]), -i, t, v)
                for i, v in enumerate(names)
                for t in left
            ),
        )
        _, _, t, v = pick
        alloc[v] = alloc[v] | {t}
        left.remove(t)
    return team_value(vals, alloc), alloc
