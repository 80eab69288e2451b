"""Ground truth of targets in a simulation: where a target really is, not what the team predicts.

The scenario's `[[targets]]` are what the team is told: a position at t = 0 and a constant
velocity, which the planners extrapolate (`Target.position_at`). A `target_turn` event
(`[[events]]`, simulation only) changes a target's real velocity from its `at_s` on without
telling anyone; the team learns of it only from sensor reports (`ecops-sitl fly` publishes the
truth as `ecops/<team>/sensor/<target>`). The orchestrator reports this track and the run's
judge checks visits against it.

Pure: the track is piecewise linear in mission time (seconds since activation).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ecops.mission import NE, Mission, Target

TURN = "target_turn"

FloatArray = npt.NDArray[np.float64]


def turns(mission: Mission, target_id: str) -> tuple[tuple[float, NE], ...]:
    """(at_s, new velocity) of every `target_turn` of `target_id`, in time order."""
    out: list[tuple[float, NE]] = []
    for e in mission.events:
        if e.kind == TURN and e.params.get("target") == target_id:
            v = e.params["velocity_mps"]
            assert isinstance(v, tuple)
            out.append((e.at_s, (float(v[0]), float(v[1]))))
    return tuple(sorted(out, key=lambda x: x[0]))


def true_positions(mission: Mission, target: Target, t_s: npt.ArrayLike) -> FloatArray:
    """(n, 2) [north_m, east_m] of `target` at mission times `t_s` (any shape, flattened)."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    p = np.empty((t.size, 2))
    p[:, 0] = target.position_ne[0] + target.velocity_mps[0] * t
    p[:, 1] = target.position_ne[1] + target.velocity_mps[1] * t
    # Each turn replaces the velocity from then on: add the change times the time since.
    v_before = target.velocity_mps
    for at_s, v in turns(mission, target.id):
        since = np.clip(t - at_s, 0.0, None)
        p[:, 0] += (v[0] - v_before[0]) * since
        p[:, 1] += (v[1] - v_before[1]) * since
        v_before = v
    return p


def true_state(mission: Mission, target: Target, t_s: float) -> tuple[NE, NE]:
    """(position, velocity) of `target` at mission time `t_s`."""
    p = true_positions(mission, target, [t_s])[0]
    v = target.velocity_mps
    for at_s, nv in turns(mission, target.id):
        if at_s <= t_s:
            v = nv
    return (float(p[0]), float(p[1])), v
