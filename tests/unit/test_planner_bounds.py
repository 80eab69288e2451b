"""What a marginal-value query may cost: candidates laid out and objective arrays are bounded by
the mission (tasks owned, tasks asked about), never exponential in the tasks dropped, and the
chunked scoring gives the same answers as scoring in one go. A few seconds on one core."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import ecops.planner as planner_mod
from bench.planner.missions import make_mission, target
from ecops.genome import Genome
from ecops.mission import Mission
from ecops.objective import Objective, TaskTable
from ecops.planner import PlannerConfig, VehiclePlanner

MAX_CELLS = 1 << 22
"""Objective cells (candidates x samples x tasks) scored at once: its offsets array is then
64 MiB, whatever the batch."""


def _mission(n: int, half_m: float = 2000.0, seed: int = 7) -> Mission:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.95 * half_m, 0.95 * half_m, (n, 2))
    field = ((-half_m, -half_m), (-half_m, half_m), (half_m, half_m), (half_m, -half_m))
    return make_mission(field_ne=field, targets=[target(f"t{i}", (float(a), float(b)))
                                                 for i, (a, b) in enumerate(pts)])


def _owning(m: Mission, n: int) -> VehiclePlanner:
    p = VehiclePlanner(m, "uav1", np.random.default_rng(0))
    p.set_tasks([f"t{i}" for i in range(n)])
    p.step(3)
    return p


def _batch_sizes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Rows of every batch the planner hands to its evaluation (recorded, then evaluated)."""
    sizes: list[int] = []
    real = VehiclePlanner._evaluate

    def spy(self: VehiclePlanner, g: Genome, table: TaskTable) -> Any:
        sizes.append(g.size)
        return real(self, g, table)

    monkeypatch.setattr(VehiclePlanner, "_evaluate", spy)
    return sizes


@pytest.mark.parametrize("keep", [0, 1, 4])
def test_dropping_many_tasks_lays_out_candidates_linear_in_the_tasks_dropped(
    monkeypatch: pytest.MonkeyPatch, keep: int
) -> None:
    # A sell round prices the vehicle's whole holding (value of the empty set); with 2^k
    # variants that was 4 * 2^14 = 65536 candidates here, 4 * 2^24 (GBs) at 24 owned tasks.
    n = 14
    p = _owning(_mission(n), n)
    sizes = _batch_sizes(monkeypatch)
    value = p.value_of(frozenset(f"t{i}" for i in range(keep)))
    dropped = n - keep
    width = PlannerConfig().value_query_width
    seeds, children = 8, PlannerConfig().lam
    bound = width * (dropped + 2) + seeds
    assert sizes and max(sizes) <= max(bound, children)
    assert np.isfinite(value)


@pytest.mark.heavy
def test_value_query_objective_arrays_stay_within_the_chunk(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Inserting one task into a 24-task plan on an 8 km field scores 2 * 2 * width * (n + 2)
    # candidates over the whole route: tens of millions of candidate x sample x task cells.
    m = _mission(25, half_m=4000.0)
    p = _owning(m, 24)
    cells: list[int] = []
    real = Objective.evaluate

    def spy(self: Objective, pos: Any, valid: Any, times_s: Any, total: Any, fuel0: float,
            tasks: TaskTable) -> Any:
        cells.append(pos.shape[0] * pos.shape[1] * max(len(tasks), 1))
        return real(self, pos, valid, times_s, total, fuel0, tasks)

    monkeypatch.setattr(Objective, "evaluate", spy)
    p.value_with("t24")
    assert sum(cells) > 3 * MAX_CELLS  # the query is big enough to need chunks
    assert max(cells) <= MAX_CELLS


@pytest.mark.heavy
def test_chunked_scoring_answers_as_scoring_in_one_go(monkeypatch: pytest.MonkeyPatch) -> None:
    m = _mission(9)
    queries = [frozenset(), frozenset({"t0", "t1", "t2"}), frozenset(f"t{i}" for i in range(8)),
               frozenset({"t1", "t2", "t3", "t7"})]

    def answers() -> list[float]:
        out = []
        for q in queries:
            p = _owning(m, 6)
            out.append(p.value_of(q))
            out.append(p.step(2).J)
        return out

    whole = answers()
    monkeypatch.setattr(planner_mod, "SCORE_CHUNK_CELLS", 2000)  # a few candidates per chunk
    assert answers() == whole
