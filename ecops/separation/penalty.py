"""Peers' committed plans as moving obstacles: a separation term for the planner's objective.

The planner scores whole populations of candidate paths sampled at common times
(`ecops.objective.Objective.evaluate`: positions (P, Q, 2), mask (P, Q), times (Q,)). Given
the committed parts of the other vehicles' plans as `TimedPath`s (`TimedPath.straight` of a
`Trajectory` at the peer's layer, or any prediction), `plan_separation` tells, per candidate,
how close it comes to them in space *and time*, exactly for the chords between the samples:

* `min_margin` (P,): least `max(dh / H, |dv| / V) - 1` over time and peers: < 0 exactly when
  in conflict somewhere, +inf when no peer's plan overlaps the candidate in time;
* `conflict_s` (P,): seconds in conflict, summed over peers (a smooth penalty to minimise);
* `conflict_peers` (P,): how many peers it is in conflict with.

A candidate is linear between its samples here; an arc sampled every `ds` metres lies within
`ds^2 / (8 r)` of its chords (0.2 m at ds = 20 m, r = 250 m), which `extra_h_m` may cover.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ecops.separation.encounter import merged_pieces, relative_pieces
from ecops.separation.standard import SeparationStandard
from ecops.separation.tracks import PathPieces, TimedPath

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class PlanSeparation:
    min_margin: FloatArray  # (P,)
    conflict_s: FloatArray  # (P,)
    conflict_peers: IntArray  # (P,)

    @property
    def in_conflict(self) -> BoolArray:
        return np.asarray(self.conflict_peers > 0)


def plan_separation(times_s: npt.ArrayLike, pos_ne_m: npt.ArrayLike, alt_m: npt.ArrayLike,
                    peers: Sequence[TimedPath], standard: SeparationStandard,
                    valid: npt.ArrayLike | None = None,
                    extra_h_m: float = 0.0) -> PlanSeparation:
    """Candidates sampled at `times_s` (Q,) with positions `pos_ne_m` (P, Q, 2), heights
    `alt_m` (one height, (Q,) or (P, Q)) and optional mask `valid` (P, Q) (samples past a
    candidate's end are False), against each peer path."""
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    pos = np.asarray(pos_ne_m, dtype=np.float64)
    n_p, n_q = pos.shape[0], pos.shape[1]
    if pos.shape != (n_p, t.size, 2):
        raise ValueError(f"pos_ne_m {pos.shape} does not match times_s ({t.size},)")
    if t.size > 1 and np.any(np.diff(t) <= 0.0):
        raise ValueError("times_s must increase")
    alt = np.broadcast_to(np.asarray(alt_m, dtype=np.float64), (n_p, n_q))
    ok = (np.ones((n_p, n_q), dtype=bool) if valid is None
          else np.broadcast_to(np.asarray(valid, dtype=bool), (n_p, n_q)))
    margin = np.full(n_p, np.inf)
    seconds = np.zeros(n_p)
    peers_hit = np.zeros(n_p, dtype=np.intp)
    if n_q < 2:
        return PlanSeparation(margin, seconds, peers_hit)
    for peer in peers:
        t_lo, t_hi = merged_pieces((peer,), float(t[0]), float(t[-1]), t)
        if t_lo.size == 0:
            continue
        # own sample interval of each merged piece, and where the piece's ends fall in it
        q = np.clip(np.searchsorted(t, 0.5 * (t_lo + t_hi), side="right") - 1, 0, n_q - 2)
        span = t[q + 1] - t[q]
        w_lo = ((t_lo - t[q]) / span)[None, :, None]
        w_hi = ((t_hi - t[q]) / span)[None, :, None]
        p_a, p_b = pos[:, q], pos[:, q + 1]
        a_a, a_b = alt[:, q], alt[:, q + 1]
        own = PathPieces(
            ne_lo=p_a + (p_b - p_a) * w_lo, ne_hi=p_a + (p_b - p_a) * w_hi,
            alt_lo=a_a + (a_b - a_a) * w_lo[..., 0], alt_hi=a_a + (a_b - a_a) * w_hi[..., 0],
            radius_m=np.zeros((1, t_lo.size)), known=ok[:, q] & ok[:, q + 1],
            uncertainty_m=np.zeros((1, t_lo.size)),
        )
        r = relative_pieces(t_lo, t_hi, own, peer.pieces(t_lo, t_hi), standard, extra_h_m)
        margin = np.minimum(margin, r.margin.min(axis=-1))
        s = r.conflict_s.sum(axis=-1)
        seconds += s
        peers_hit += r.in_conflict.any(axis=-1)
    return PlanSeparation(margin, seconds, peers_hit)
