"""Fleet set-ups and invariant checkers shared by the market tests."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ecops.fleet import Fleet, NetConfig
from ecops.market.config import MarketConfig
from ecops.market.instances import Instance, random_instance


def make_fleet(
    seed: int,
    n_vehicles: int,
    n_tasks: int,
    config: MarketConfig | None = None,
    net: NetConfig | None = None,
    load_at: float = 0.0,
) -> tuple[Fleet, Instance]:
    inst = random_instance(np.random.default_rng(seed), n_vehicles, n_tasks)
    fleet = Fleet(
        inst.roster, inst.valuer, np.random.default_rng(seed + 1), config or MarketConfig(), net
    )
    fleet.load(load_at, "test", inst.tasks)
    return fleet, inst


def known_tasks(fleet: Fleet) -> set[str]:
    """Unfinished tasks some live node knows about."""
    known: set[str] = set()
    done: set[str] = set()
    for v in fleet.live():
        n = fleet.nodes[v]
        known |= set(n.vehicle.tasks) | set(n.coordinator.specs)
        done |= n.vehicle.done | n.coordinator.done
    return known - done


@dataclass
class Invariants:
    """Observer checking the protocol's safety properties after every simulated event."""

    violations: list[str] = field(default_factory=list)
    # Also across terms: no two live vehicles claim one task, whatever epoch they follow (holds
    # without partitions; with one, each side may own a task until the partition heals).
    strict: bool = False
    epoch_holders: dict[int, str] = field(default_factory=dict)
    trades: int = 0
    raced: int = 0
    transfers: int = 0
    _seen_events: int = 0

    def __call__(self, fleet: Fleet, kind: str) -> None:
        now = fleet.now
        # At most one coordinator per epoch, ever.
        for n in fleet.coordinators():
            e = n.coordinator.epoch
            if self.epoch_holders.setdefault(e, n.id) != n.id:
                self.violations.append(
                    f"{now:.3f}: epoch {e} held by {self.epoch_holders[e]} and {n.id}"
                )
            # Every phase ends by its deadline, answers or not (a stopped process runs late).
            d = n.coordinator.deadline
            if d is not None and d < now - 1e-9 and n.id not in fleet.frozen:
                self.violations.append(
                    f"{now:.3f}: {n.id} phase {n.coordinator.phase} overran {d:.3f}"
                )
        # No task with two owners among the live vehicles that follow one term.
        by_epoch: dict[int, dict[str, str]] = {}
        for v in fleet.live():
            node = fleet.nodes[v]
            seen = by_epoch.setdefault(node.vehicle.epoch, {})
            for t in node.owned(now):
                if t in seen:
                    self.violations.append(
                        f"{now:.3f}: {t} owned by {seen[t]} and {v} (epoch {node.vehicle.epoch})"
                    )
                seen[t] = v
        if self.strict:
            seen_any: dict[str, str] = {}
            for v in fleet.live():
                for t in fleet.nodes[v].owned(now):
                    if t in seen_any:
                        self.violations.append(f"{now:.3f}: {t} owned by {seen_any[t]} and {v}")
                    seen_any[t] = v
        # Accepted trades never lower J, by the agents' own valuations.
        for v, ev in fleet.events[self._seen_events :]:
            if ev.kind == "round":
                self.transfers += 1
            if ev.kind != "trade":
                continue
            self.trades += 1
            gain = float(ev.data["gain"])  # type: ignore[arg-type]
            before: dict[str, list[str]] = ev.data["before"]  # type: ignore[assignment]
            after: dict[str, list[str]] = ev.data["after"]  # type: ignore[assignment]
            done = set(fleet.completed).union(*(n.vehicle.done for n in fleet.nodes.values()))
            if done & {t for ts in [*before.values(), *after.values()] for t in ts}:
                # A vehicle visited one of these tasks after confirming, its TaskDone still in
                # flight: the trade was valued (soundly) in a world that has changed since.
                self.raced += 1
                continue
            real = sum(
                fleet.valuers[u].value_of(frozenset(after[u]))
                - fleet.valuers[u].value_of(frozenset(before[u]))
                for u in before
            )
            if gain <= 0.0 or real < -1e-6:
                self.violations.append(
                    f"{ev.t_s:.3f}: trade by {v} changed J by {real} (claimed {gain})"
                )
        self._seen_events = len(fleet.events)


def single_owner_everywhere(fleet: Fleet) -> list[str]:
    """Problems with: every known unfinished task owned by exactly one live vehicle."""
    owners = fleet.owners()
    bad = [
        f"{t}: owners {owners.get(t, [])}"
        for t in sorted(known_tasks(fleet))
        if len(owners.get(t, [])) != 1
    ]
    epochs = {fleet.nodes[v].vehicle.epoch for v in fleet.live()}
    if len(epochs) != 1:
        bad.append(f"vehicles follow epochs {sorted(epochs)}")
    if len(fleet.coordinators()) != 1:
        bad.append(f"coordinators: {[n.id for n in fleet.coordinators()]}")
    return bad
