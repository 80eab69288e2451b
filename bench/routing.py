"""Prize-collecting multi-vehicle routing: the instance model and THE objective every solver is
scored by.

An instance: vehicles airborne at their start points at t = 0, all ending at home (the origin),
flying straight lines at one cruise speed; targets with a reward and, in the time-window
variant, a window in which the visit counts. A solution is one ordered target list per vehicle.

`evaluate` is the one function that scores every solver (ours, the MILP, PyVRP, OR-Tools, the
greedy auction, CBBA) from its routes alone, so no solver's own objective value is trusted:

    J = sum of rewards of targets visited (inside their window, if any)
        - fuel_value * sum over vehicles of (flight time / endurance)

A vehicle early at a target loiters until the window opens (loitering burns fuel like cruise:
a fixed-wing cannot stop); a target reached after its window closes is flown through but earns
nothing. A route longer than the endurance makes the solution infeasible. Without windows
flight time = length / speed, so the fuel term is fuel_value * length / range.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

Routes = Mapping[int, Sequence[int]]  # vehicle index -> target indices in visiting order


@dataclass(frozen=True)
class RoutingInstance:
    name: str
    starts: np.ndarray  # (V, 2) north, east in metres
    targets: np.ndarray  # (N, 2)
    rewards: np.ndarray  # (N,)
    windows: np.ndarray | None = None  # (N, 2) open, close in seconds, or None
    home: tuple[float, float] = (0.0, 0.0)
    speed_mps: float = 18.0
    endurance_s: float = 900.0
    fuel_value: float = 300.0

    @property
    def n_vehicles(self) -> int:
        return int(self.starts.shape[0])

    @property
    def n_targets(self) -> int:
        return int(self.targets.shape[0])

    @property
    def range_m(self) -> float:
        return self.speed_mps * self.endurance_s

    def nodes(self) -> np.ndarray:
        """All points: targets 0..N-1, then home N, then vehicle starts N+1..N+V."""
        return np.vstack([self.targets, np.array([self.home]), self.starts])

    def distances(self) -> np.ndarray:
        p = self.nodes()
        return np.asarray(np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1), float)


@dataclass
class Result:
    """One solver's answer on one instance, scored by `evaluate`."""

    solver: str
    routes: dict[int, list[int]]
    J: float = math.nan
    feasible: bool = True
    cpu_s: float = 0.0
    wall_s: float = 0.0
    rounds: int | None = None
    messages: int | None = None
    extra: dict[str, float] = field(default_factory=dict)


def route_time(inst: RoutingInstance, v: int, route: Sequence[int]) -> tuple[float, list[bool]]:
    """Flight time start -> route -> home (with loiters) and, per stop, whether it counts."""
    pos = inst.starts[v]
    t = 0.0
    counts: list[bool] = []
    for i in route:
        nxt = inst.targets[i]
        t += float(np.hypot(*(nxt - pos))) / inst.speed_mps
        if inst.windows is not None:
            a, b = inst.windows[i]
            t = max(t, float(a))
            counts.append(t <= float(b) + 1e-6)
        else:
            counts.append(True)
        pos = nxt
    t += float(np.hypot(*(np.asarray(inst.home) - pos))) / inst.speed_mps
    return t, counts


def evaluate(inst: RoutingInstance, routes: Routes) -> tuple[float, bool]:
    """(J, feasible) of a solution; each target's reward counts once however often it is flown."""
    earned: set[int] = set()
    fuel = 0.0
    feasible = True
    for v in range(inst.n_vehicles):
        route = list(routes.get(v, ()))
        t, counts = route_time(inst, v, route)
        if t > inst.endurance_s * (1 + 1e-9):
            feasible = False
        fuel += t / inst.endurance_s
        earned.update(i for i, c in zip(route, counts, strict=True) if c)
    reward = float(sum(inst.rewards[i] for i in earned))
    return reward - inst.fuel_value * fuel, feasible


def score(inst: RoutingInstance, res: Result) -> Result:
    res.J, res.feasible = evaluate(inst, res.routes)
    return res


def random_instance(seed: int, n_vehicles: int, n_targets: int, windows: bool = False,
                    size_m: float = 4000.0) -> RoutingInstance:
    """Uniform vehicles and targets in a square around home; rewards comparable to the fuel
    cost of reaching them, so choosing what not to visit matters. With `windows`, Solomon-style
    windows: each opens within the first third of the endurance, for 200-500 s."""
    rng = np.random.default_rng(seed)
    half = size_m / 2
    starts = rng.uniform(-half, half, (n_vehicles, 2))
    targets = rng.uniform(-half, half, (n_targets, 2))
    rewards = rng.uniform(10.0, 60.0, n_targets)
    tw = None
    inst = RoutingInstance(f"pc-{n_vehicles}v{n_targets}t{'-tw' if windows else ''}-s{seed}",
                           starts, targets, rewards)
    if windows:
        nearest_s = np.min(np.linalg.norm(targets[:, None] - starts[None], axis=-1), axis=1)
        nearest_s /= inst.speed_mps
        opens = np.maximum(0.0, rng.uniform(-0.1, 0.35, n_targets) * inst.endurance_s
                           - nearest_s)
        tw = np.stack([opens, opens + rng.uniform(200.0, 500.0, n_targets)], axis=1)
        inst = RoutingInstance(inst.name, starts, targets, rewards, tw)
    return inst
