"""`PlannerValuer`: the evolutionary planner seen as a market valuer, plus plan-following.

`ecops.planner.VehiclePlanner` already answers the market's questions (`value_of`,
`update_target`, `remove_target`, `set_tasks`); this wrapper adds what a simulated vehicle
needs: `step(generations)` between market events, the best `plan()`, and `advance_to(t_s)`,
which commits the plan up to `t_s` (the vehicle flew it: re-root there) and returns the
tasks visited on the way.
"""

from __future__ import annotations

from collections.abc import Iterable

from ecops.mission import Target
from ecops.planner import Plan, VehiclePlanner


class PlannerValuer:
    def __init__(self, planner: VehiclePlanner) -> None:
        self.planner = planner

    # --- TaskValuer ----------------------------------------------------------------------
    def value_of(self, task_ids: frozenset[str]) -> float:
        return self.planner.value_of(frozenset(task_ids))

    def update_target(self, target: Target) -> None:
        self.planner.update_target(target)

    def remove_target(self, target_id: str) -> None:
        self.planner.remove_target(target_id)

    def set_tasks(self, task_ids: frozenset[str]) -> None:
        self.planner.set_tasks(sorted(task_ids))

    # --- planning and plan-following -------------------------------------------------------
    def step(self, generations: int) -> Plan:
        return self.planner.step(generations)

    def plan(self) -> Plan:
        return self.planner.best()

    def advance_to(self, t_s: float) -> tuple[str, ...]:
        """The vehicle flew its best plan up to `t_s`: re-root there; tasks visited meanwhile."""
        if t_s <= self.planner.root.t_s:
            return ()
        best = self.planner.best()
        visited = tuple(t for t, when in best.visit_times_s.items() if when <= t_s)
        self.planner.reroot(best.state_at(t_s))
        return tuple(sorted(set(visited) | set(self.planner.committed_tasks)))

    def owned(self) -> Iterable[str]:
        return self.planner.tasks
