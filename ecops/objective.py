"""The vehicle objective of SPEC 2.4, eqs. (10)-(17), evaluated for whole populations at once.

Candidate paths arrive sampled at a fixed arc-length step `ds` (so a fixed time step
`ds / cruise_speed`); the objective simulates them forward in time:

* **Task score** (eq. 10/12): task i is *visited* at sample k when the vehicle is within the
  mission's `visit_radius_m` of the target's predicted position at that time
  (`Target.position_at`, constant velocity). Its score is
  `R_i = max_k alpha_i^F(t_k) * S(t_k)` over the visiting samples, where `alpha_i^F` is the
  reward inside the time window and `out_of_window_fraction * reward` outside, and `S` is the
  survival probability up to `t_k` - i.e. the first pass inside the window counts, or the first
  pass at all when none falls inside.
* **Survival through uncertain threats**: a threat is a disc of radius r whose centre is
  uncertain, `c ~ N(center, sigma^2 I)`. The probability that the vehicle at x is inside the disc,
  `p_in(x) = P(|x - c| <= r)`, is the Rice-distribution CDF (tabulated once per threat). Inside
  the disc the vehicle is lost at a constant rate per metre flown, `h = -ln(1 - lethality) / (2 r)`,
  chosen so that a straight pass through the centre of a certain (sigma = 0) threat is lethal
  with probability `lethality`. Survival uses the expected exposure:
  `S(t_k) = exp(-sum_j sum_{m<=k} h_j p_in_j(x_m) ds)` (threats independent). By Jensen this is an
  optimistic (upper) bound on the exact `E_c[exp(-h * length inside)]`, exact as sigma -> 0 and
  when the disc is not entered.
* **Cost** (eq. 16/17): `C_v = alpha_V * (1 - S(t_N)) + alpha_Q * (1 - Fuel(N))`, fuel used at a
  constant rate (`endurance_s` of flight empties a full tank).
* **Loss** (eq. 11/13/15): `L_v = alpha_L (1 - J_v / alpha_sum^F)`, with alpha_sum^F summed over the
  tasks the vehicle *owns* (`d_ij^v = 1` for the tasks in its plan), or
  `L_v = alpha_L (1 - J_v / alpha_V)` with no task. Within one vehicle's population the owned set
  is fixed, so ranking by fitness `1/L_v` and by `J_v` agree; the planner ranks by `J_v`.
* **Hard constraints** make a candidate infeasible (ranked below every feasible one, by amount of
  violation): a sample inside a no-fly polygon dilated by `ds / 2 + margin` or outside the field
  eroded by the same (so the continuous path between samples is clear too), or fuel exhausted.
  `margin` is the mission's `no_fly_margin_m` (room for the aircraft's tracking error) plus a
  metre.
  Turn radius is respected by construction of the segments (`ecops.paths`).
* **Separation from the peers' committed plans** (`Objective.set_peers`, docs/separation.md
  section 2): a candidate that comes within the separation standard of a peer's committed
  plan at the same time (`ecops.separation.plan_separation`, the chords between samples solved
  exactly, at the vehicle's own height) is infeasible like a no-fly incursion: its violation
  grows by `1 + conflict_s` (seconds in conflict, summed over peers), so any conflict-free
  feasible plan ranks above every conflicting one, and of conflicting ones the one in
  conflict least. Without peers nothing is computed and nothing changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import Polygon

from ecops.mission import Mission, Target, Threat, VehicleSpec
from ecops.paths import BoolArray, FloatArray, PolygonTest
from ecops.separation.penalty import plan_separation
from ecops.separation.standard import SeparationStandard
from ecops.separation.tracks import TimedPath

INFEASIBLE_OFFSET = 1e12
"""Rank keys of infeasible candidates sit this far below any reachable J_v."""


@dataclass(frozen=True, eq=False)
class TaskTable:
    """The tasks one evaluation is about, as arrays (n tasks)."""

    ids: tuple[str, ...]
    pos0_ne: FloatArray  # (n, 2) position at t = 0
    vel_ne: FloatArray  # (n, 2)
    reward: FloatArray  # (n,)
    window_lo: FloatArray  # (n,) -inf when no window
    window_hi: FloatArray  # (n,) +inf when no window

    @staticmethod
    def of(targets: Sequence[Target]) -> TaskTable:
        lo = [t.window_s[0] if t.window_s else -np.inf for t in targets]
        hi = [t.window_s[1] if t.window_s else np.inf for t in targets]
        return TaskTable(
            ids=tuple(t.id for t in targets),
            pos0_ne=np.array([t.position_ne for t in targets], dtype=float).reshape(-1, 2),
            vel_ne=np.array([t.velocity_mps for t in targets], dtype=float).reshape(-1, 2),
            reward=np.array([t.reward for t in targets], dtype=float),
            window_lo=np.array(lo, dtype=float),
            window_hi=np.array(hi, dtype=float),
        )

    def __len__(self) -> int:
        return len(self.ids)

    def positions_at(self, t_s: FloatArray) -> FloatArray:
        """Predicted positions, shape t_s.shape + (2,) when indexed per task along the last axis.

        `t_s` is (..., n): one time per task.
        """
        return self.pos0_ne + self.vel_ne * t_s[..., None]

    def weight(self, t_s: FloatArray, out_fraction: float) -> FloatArray:
        """alpha_F at times `t_s` (..., n)."""
        inside = (t_s >= self.window_lo) & (t_s <= self.window_hi)
        return np.where(inside, self.reward, out_fraction * self.reward)

    def max_weight(self, t0_s: float, out_fraction: float) -> FloatArray:
        """alpha_{i,max}^F over the plan horizon from `t0_s` (eq. 14)."""
        open_ahead = self.window_hi >= t0_s
        return np.where(open_ahead, self.reward, out_fraction * self.reward)


def inside_disc_probability(threat: Threat, dist_m: FloatArray) -> FloatArray:
    """P(|x - c| <= r) for c ~ N(center, sigma^2 I) at distances `dist_m` from the centre."""
    r, sigma = threat.radius_m, threat.sigma_m
    d = np.asarray(dist_m, dtype=float)
    if sigma < r / 100.0:
        soft = max(sigma, 1e-6)
        return np.asarray(np.clip((r - d) / (2.0 * soft) + 0.5, 0.0, 1.0), dtype=np.float64)
    rho = np.linspace(0.0, r, 513)
    x = np.outer(d, rho) / (sigma * sigma)
    small = x < 700.0
    i0e = np.where(
        small,
        np.exp(-np.minimum(x, 700.0)) * np.i0(np.minimum(x, 700.0)),
        1.0 / np.sqrt(2.0 * np.pi * np.maximum(x, 1.0))
        * (1.0 + 1.0 / (8.0 * np.maximum(x, 1.0))),
    )
    dens = rho / (sigma * sigma) * np.exp(-((rho - d[:, None]) ** 2) / (2.0 * sigma * sigma)) * i0e
    return np.asarray(np.clip(np.trapezoid(dens, rho, axis=1), 0.0, 1.0), dtype=np.float64)


@dataclass(frozen=True)
class _ThreatTable:
    center: FloatArray  # (2,)
    dist_grid: FloatArray
    p_grid: FloatArray
    hazard_per_m: float


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Objective of P candidates."""

    J: FloatArray  # (P,) J_v, eq. (12)
    loss: FloatArray  # (P,) L_v, eq. (11)/(15)
    feasible: BoolArray  # (P,)
    violation: FloatArray  # (P,) samples breaking a hard constraint (+ fuel overrun,
    # + 1 + seconds in conflict with the peers' committed plans)
    survival: FloatArray  # (P,) S at the end of the plan
    fuel_used: FloatArray  # (P,) F_v, eq. (17)
    task_score: FloatArray  # (P, n) R_i
    visit_time_s: FloatArray  # (P, n) time of the counted visit, nan when not visited
    conflict_s: FloatArray  # (P,) seconds in conflict with peers' committed plans (0: none)

    def take(self, rows: npt.NDArray[np.intp]) -> Evaluation:
        return Evaluation(*(getattr(self, f)[rows] for f in _EVAL_FIELDS))

    @staticmethod
    def concat(parts: Sequence[Evaluation]) -> Evaluation:
        return Evaluation(*(np.concatenate([getattr(e, f) for e in parts]) for f in _EVAL_FIELDS))

    @property
    def rank_key(self) -> FloatArray:
        """Higher is better: J_v when feasible, below every feasible one otherwise."""
        return np.where(self.feasible, self.J, -INFEASIBLE_OFFSET - self.violation)

    @property
    def fitness(self) -> FloatArray:
        with np.errstate(divide="ignore"):
            return np.where(self.loss > 0, 1.0 / np.maximum(self.loss, 1e-300), np.inf)


_EVAL_FIELDS = (
    "J", "loss", "feasible", "violation", "survival", "fuel_used", "task_score", "visit_time_s",
    "conflict_s",
)


@dataclass(frozen=True, eq=False)
class PeerObstacles:
    """The peers' committed plans a vehicle's candidates must keep clear of, in time.

    `paths`: one `TimedPath` per peer, in mission time, each at the heights the peer flies it
    (its layer or commanded height); `own_alt_m`: the height this vehicle flies its plan at;
    `standard`: the separation minima. `extra_h_m` is added to the horizontal minimum (the
    candidates' arcs lie within `ds^2 / (8 r)` of the chords the check solves)."""

    paths: tuple[TimedPath, ...]
    own_alt_m: float
    standard: SeparationStandard
    extra_h_m: float = 0.0

    def relevant(self, t0_s: float, t1_s: float) -> tuple[TimedPath, ...]:
        """The paths that could conflict at all over [t0, t1] at `own_alt_m`: known then, and
        at some moment within the vertical minimum of the own height (heights are linear
        between samples, so the samples in the window and at its edges bound them)."""
        out = []
        v = self.standard.min_vertical_m
        for p in self.paths:
            if p.end_s < t0_s or p.start_s > t1_s:
                continue
            t = p.times_s
            inside = (t >= t0_s) & (t <= t1_s)
            edges = np.clip(np.array([t0_s, t1_s]), t[0], t[-1])
            alt = np.concatenate([p.alt_m[inside], np.interp(edges, t, p.alt_m)])
            if np.min(np.abs(alt - self.own_alt_m)) >= v and (
                    alt.min() > self.own_alt_m or alt.max() < self.own_alt_m):
                continue  # wholly above or wholly below, the vertical minimum apart
            out.append(p)
        return tuple(out)



class Objective:
    """Eqs. (10)-(17) for one vehicle of one mission, at sample step `ds_m`."""

    def __init__(self, mission: Mission, vehicle: VehicleSpec, ds_m: float, margin_m: float = 1.0):
        self.mission = mission
        self.vehicle = vehicle
        self.ds_m = ds_m
        self.margin_m = ds_m / 2.0 + margin_m + mission.no_fly_margin_m
        w = mission.objective
        self.vehicle_value = w.vehicle_value
        self.fuel_value = w.fuel_value
        self.loss_scale = w.loss_scale
        self.out_fraction = w.out_of_window_fraction
        field = Polygon(mission.field_ne)
        inner = field.buffer(-self.margin_m)
        self.field_polys = _polygon_arrays(inner)
        self.no_fly_polys: list[FloatArray] = []
        for zone in mission.no_fly:
            grown = Polygon(zone.polygon_ne).buffer(self.margin_m, join_style="mitre")
            self.no_fly_polys.extend(_polygon_arrays(grown))
        self._field_tests = [PolygonTest(r) for r in self.field_polys]
        self._no_fly_tests = [PolygonTest(r) for r in self.no_fly_polys]
        self.threats: list[_ThreatTable] = []
        for th in mission.threats:
            self.add_threat(th)
        self.peers: PeerObstacles | None = None

    def set_peers(self, peers: PeerObstacles | None) -> None:
        """The peers' committed plans to keep clear of from now on (None: none)."""
        self.peers = peers if peers is not None and peers.paths else None

    def add_threat(self, th: Threat) -> None:
        grid = np.linspace(0.0, th.radius_m + 6.0 * th.sigma_m + self.ds_m, 257)
        lethality = min(max(th.lethality, 0.0), 1.0 - 1e-9)
        self.threats.append(
            _ThreatTable(
                center=np.array(th.center_ne, dtype=float),
                dist_grid=grid,
                p_grid=inside_disc_probability(th, grid),
                hazard_per_m=-np.log1p(-lethality) / (2.0 * th.radius_m),
            )
        )

    def constraint_violations(self, pos: FloatArray, valid: BoolArray) -> FloatArray:
        """Count of samples (P, Q) inside a (dilated) no-fly zone or outside the (eroded) field."""
        bad = np.zeros(valid.shape, dtype=bool)
        if self._field_tests:
            inside = np.zeros(valid.shape, dtype=bool)
            for test in self._field_tests:
                inside ^= test.contains(pos)
            bad |= ~inside
        for test in self._no_fly_tests:
            bad |= test.contains(pos)
        return np.asarray((bad & valid).sum(axis=1), dtype=np.float64)

    def _peer_conflicts(self, pos: FloatArray, valid: BoolArray, times_s: FloatArray,
                        peer: TimedPath, peers: PeerObstacles) -> tuple[FloatArray, BoolArray]:
        """(seconds in conflict (P,), in conflict (P,)) with one peer's path, exactly, with
        the exact check run only where it can find something: at any moment the candidate
        and the peer are within (own speed + peer's top speed) x sample step of where they
        are at the nearest sample, so candidates and samples farther apart than the
        horizontal minimum plus that cannot be in conflict and are left out."""
        n_p = pos.shape[0]
        seconds = np.zeros(n_p)
        hit = np.zeros(n_p, dtype=bool)
        tp = peer.times_s
        dt = float(np.max(np.diff(times_s)))
        span = np.diff(tp)
        moved = np.linalg.norm(np.diff(peer.ne_m, axis=0), axis=1)
        v_peer = float(np.max(moved / np.where(span > 0.0, span, 1.0), initial=0.0))
        reach = (peers.standard.min_horizontal_m + peers.extra_h_m
                 + float(peer.uncertainty_at(np.array(times_s[-1])))
                 + float(peer.radius_m.max()) + (self.vehicle.cruise_speed_mps + v_peer) * dt)
        where = np.stack([np.interp(times_s, tp, peer.ne_m[:, 0]),
                          np.interp(times_s, tp, peer.ne_m[:, 1])], axis=-1)
        known = (times_s >= tp[0] - dt) & (times_s <= peer.end_s + dt)
        d2 = np.einsum("pqc,pqc->pq", pos - where, pos - where)
        near = (d2 <= reach * reach) & valid & known
        rows = np.flatnonzero(near.any(axis=1))
        if rows.size == 0:
            return seconds, hit
        cols = np.flatnonzero(near[rows].any(axis=0))
        lo, hi = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, times_s.size)
        if hi - lo < 2:
            return seconds, hit
        sep = plan_separation(times_s[lo:hi], pos[rows, lo:hi], peers.own_alt_m, (peer,),
                              peers.standard, valid[rows, lo:hi], peers.extra_h_m)
        seconds[rows] = sep.conflict_s
        hit[rows] = sep.in_conflict
        return seconds, hit

    def evaluate(
        self,
        pos: FloatArray,
        valid: BoolArray,
        times_s: FloatArray,
        total_length_m: FloatArray,
        fuel0: float,
        tasks: TaskTable,
    ) -> Evaluation:
        """Objective of P paths sampled at `times_s` (Q,): positions (P, Q, 2), mask (P, Q)."""
        n_paths = pos.shape[0]
        speed = self.vehicle.cruise_speed_mps
        # survival
        hazard = np.zeros(valid.shape)
        for th in self.threats:
            dist = np.linalg.norm(pos - th.center, axis=-1)
            hazard += th.hazard_per_m * np.interp(dist, th.dist_grid, th.p_grid, right=0.0)
        hazard *= self.ds_m * valid
        survival_k = np.exp(-np.cumsum(hazard, axis=1))
        survival_end = survival_k[:, -1] if survival_k.shape[1] else np.ones(n_paths)
        # tasks
        n = len(tasks)
        score = np.zeros((n_paths, n))
        visit_t = np.full((n_paths, n), np.nan)
        if n:
            tgt = tasks.pos0_ne[None, :, :] + tasks.vel_ne[None, :, :] * times_s[:, None, None]
            diff = pos[:, :, None, :] - tgt[None, :, :, :]
            near = np.einsum("pqnc,pqnc->pqn", diff, diff) <= self.mission.visit_radius_m**2
            near &= valid[:, :, None]
            alpha = tasks.weight(np.broadcast_to(times_s[:, None], (times_s.size, n)),
                                 self.out_fraction)
            value = np.where(near, alpha[None] * survival_k[:, :, None], -1.0)
            k_best = value.argmax(axis=1)  # (P, n)
            best = np.take_along_axis(value, k_best[:, None, :], axis=1)[:, 0, :]
            visited = best >= 0.0
            score = np.where(visited, np.maximum(best, 0.0), 0.0)
            visit_t = np.where(visited, times_s[k_best], np.nan)
        # cost
        flight_s = total_length_m / speed
        fuel_end = fuel0 - flight_s / self.vehicle.endurance_s
        fuel_used = 1.0 - fuel_end
        cost = self.vehicle_value * (1.0 - survival_end) + self.fuel_value * fuel_used
        J = score.sum(axis=1) - cost
        t0 = float(times_s[0]) if times_s.size else 0.0
        alpha_sum = float(tasks.max_weight(t0, self.out_fraction).sum()) if n else 0.0
        denom = alpha_sum if alpha_sum > 0 else self.vehicle_value
        loss = self.loss_scale * (1.0 - J / denom)
        violation = self.constraint_violations(pos, valid)
        fuel_over = np.maximum(-fuel_end, 0.0)
        violation = violation + np.where(fuel_over > 0, 1.0 + fuel_over * 1e3, 0.0)
        conflict_s = np.zeros(n_paths)
        if self.peers is not None and times_s.size >= 2:
            in_conflict = np.zeros(n_paths, dtype=bool)
            for peer in self.peers.relevant(float(times_s[0]), float(times_s[-1])):
                s, hit = self._peer_conflicts(pos, valid, times_s, peer, self.peers)
                conflict_s += s
                in_conflict |= hit
            violation = violation + np.where(in_conflict, 1.0 + conflict_s, 0.0)
        return Evaluation(
            J=J,
            loss=loss,
            feasible=violation == 0,
            violation=violation,
            survival=survival_end,
            fuel_used=fuel_used,
            task_score=score,
            visit_time_s=visit_t,
            conflict_s=conflict_s,
        )


def _polygon_arrays(geom: shapely.Geometry) -> list[FloatArray]:
    """Exterior and hole rings of a (multi)polygon as vertex arrays (even-odd rule applies)."""
    rings: list[FloatArray] = []
    polys = getattr(geom, "geoms", [geom])
    for poly in polys:
        if poly.is_empty:
            continue
        rings.append(np.asarray(poly.exterior.coords[:-1], dtype=float))
        rings.extend(np.asarray(h.coords[:-1], dtype=float) for h in poly.interiors)
    return rings


def as_float(x: npt.ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)
