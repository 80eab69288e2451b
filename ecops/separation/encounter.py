"""Closest approach and conflict between two predicted aircraft over a time window.

`closest_approach` is the classic constant-velocity CPA, vectorised over all peers of one
aircraft. `path_encounter` does the same for any two `TimedPath`s (levelling climbs, flown
polylines, circles): it cuts the window at the breakpoints of both paths, so that on every
piece both move linearly, and solves each piece exactly (`ecops.separation.kinematics`).

Reported: the time of the least horizontal distance in the window, the horizontal and vertical
distances then, and whether, when and for how long the pair is in conflict (both minima
violated at once) anywhere in the window, not only at the CPA instant.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ecops.separation.kinematics import PieceResults, linear_pieces, ring_pieces
from ecops.separation.standard import SeparationStandard
from ecops.separation.tracks import PathPieces, PeerTrack, TimedPath

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class CpaArrays:
    """`closest_approach` of one aircraft to k others (arrays of shape (k,))."""

    t_cpa_s: FloatArray  # time of the least horizontal distance within the window
    dh_cpa_m: FloatArray
    dv_cpa_m: FloatArray  # other minus own, at t_cpa
    dh_now_m: FloatArray
    dv_now_m: FloatArray
    conflict: BoolArray  # both minima violated at some time in the window
    start_s: FloatArray  # first moment in conflict (nan when none)
    end_s: FloatArray  # last moment in conflict (nan when none)


@dataclass(frozen=True)
class Encounter:
    """Two predicted paths over a window."""

    t_cpa_s: float  # nan when the paths share no time in the window
    dh_cpa_m: float
    dv_cpa_m: float  # second minus first, at t_cpa
    conflict: bool
    start_s: float  # nan when no conflict
    end_s: float
    conflict_s: float  # total time in conflict
    min_margin: float  # least max(dh/H, |dv|/V) - 1 seen (< 0 iff conflict; inf: no overlap)


def closest_approach(own: PeerTrack, others: Sequence[PeerTrack], now_s: float,
                     lookahead_s: float, standard: SeparationStandard) -> CpaArrays:
    """Constant-velocity closest approach over [now, now + lookahead] (heights extrapolated at
    the reported climb rates; `target_alt_m` and `hold` are ignored here)."""
    if not (math.isfinite(lookahead_s) and lookahead_s >= 0.0):
        raise ValueError(f"lookahead_s = {lookahead_s!r} must be finite and >= 0")
    k = len(others)
    pos = np.array([o.ne_at(now_s) for o in others], dtype=np.float64).reshape(k, 2)
    vel = np.array([o.vel_ne_mps for o in others], dtype=np.float64).reshape(k, 2)
    alt = np.array([o.alt_m + o.climb_mps * (now_s - o.t_s) for o in others], dtype=np.float64)
    climb = np.array([o.climb_mps for o in others], dtype=np.float64)
    own_alt = own.alt_m + own.climb_mps * (now_s - own.t_s)
    p0 = pos - own.ne_at(now_s)
    dp = (vel - np.asarray(own.vel_ne_mps)) * lookahead_s
    z0 = alt - own_alt
    dz = (climb - own.climb_mps) * lookahead_s
    r = linear_pieces(now_s, lookahead_s, p0, dp, z0, dz, standard.min_horizontal_m,
                      standard.min_vertical_m)
    conflict = r.in_conflict
    return CpaArrays(
        t_cpa_s=r.t_cpa_s, dh_cpa_m=r.dh_cpa_m, dv_cpa_m=r.dv_cpa_m,
        dh_now_m=np.sqrt(np.einsum("ij,ij->i", p0, p0)), dv_now_m=z0, conflict=conflict,
        start_s=np.where(conflict, r.lo_s.min(axis=-1), np.nan),
        end_s=np.where(conflict, r.hi_s.max(axis=-1), np.nan),
    )


def relative_pieces(t_lo: FloatArray, t_hi: FloatArray, a: PathPieces, b: PathPieces,
                    standard: SeparationStandard, extra_h_m: float = 0.0) -> PieceResults:
    """The pieces [t_lo, t_hi] of paths `a` and `b` (arrays broadcast: a leading candidate
    axis on `a` is fine); pieces where either says nothing, or of no duration, are empty."""
    dt = t_hi - t_lo
    h = standard.min_horizontal_m + a.uncertainty_m + b.uncertainty_m + extra_h_m
    v = standard.min_vertical_m
    z0 = b.alt_lo - a.alt_lo
    dz = (b.alt_hi - a.alt_hi) - z0
    p0 = b.ne_lo - a.ne_lo
    out = linear_pieces(t_lo, dt, p0, (b.ne_hi - a.ne_hi) - p0, z0, dz, h, v)
    ac = a.radius_m > 0.0
    bc = b.radius_m > 0.0
    # (circling pieces are rare: solved only where there are some)
    if bool(np.any(bc)):
        b_circles = ring_pieces(t_lo, dt, a.ne_lo - b.ne_lo, a.ne_hi - a.ne_lo, z0, dz,
                                b.radius_m, h, v)
        out = _select(bc & ~ac, b_circles, out)
    if bool(np.any(ac)):
        a_circles = ring_pieces(t_lo, dt, p0, b.ne_hi - b.ne_lo, z0, dz, a.radius_m, h, v)
        out = _select(ac & ~bc, a_circles, out)
        if bool(np.any(ac & bc)):
            # both circling: each anywhere on its circle, so the nearest two points count
            d = np.sqrt(np.einsum("...i,...i->...", p0, p0))
            gap = np.maximum.reduce([np.zeros_like(d), d - a.radius_m - b.radius_m,
                                     np.abs(a.radius_m - b.radius_m) - d])
            gap2 = np.stack([gap, np.zeros_like(gap)], axis=-1)
            both = linear_pieces(t_lo, dt, gap2, np.zeros_like(gap2), z0, dz, h, v)
            out = _select(ac & bc, both, out)
    known = a.known & b.known & (dt >= 0.0)
    return _blank(out, known)


def may_conflict(a: TimedPath, b: TimedPath, t0_s: float, t1_s: float,
                 standard: SeparationStandard, extra_h_m: float = 0.0) -> bool:
    """False when `a` and `b` certainly are not in conflict in [t0_s, t1_s]: their heights
    stay a vertical minimum apart, or the boxes bounding everything they may occupy (all
    their samples, circles and uncertainty) stay a horizontal minimum apart. A cheap test
    before `path_encounter`."""
    if not (a.start_s < t1_s and b.start_s < t1_s and a.end_s > t0_s and b.end_s > t0_s):
        return False
    if (a.alt_m.min() - b.alt_m.max() >= standard.min_vertical_m
            or b.alt_m.min() - a.alt_m.max() >= standard.min_vertical_m):
        return False
    lo_a, hi_a = a.box(t1_s)
    lo_b, hi_b = b.box(t1_s)
    gap = np.maximum(np.maximum(lo_a - hi_b, lo_b - hi_a), 0.0)
    return bool(math.hypot(*gap) < standard.min_horizontal_m + extra_h_m)


def path_encounter(a: TimedPath, b: TimedPath, t0_s: float, t1_s: float,
                   standard: SeparationStandard, extra_h_m: float = 0.0) -> Encounter:
    """Paths `a` and `b` over [t0_s, t1_s] (exact for their piecewise-linear motion)."""
    t_lo, t_hi = merged_pieces((a, b), t0_s, t1_s)
    if t_lo.size == 0:
        return _no_encounter()
    r = relative_pieces(t_lo, t_hi, a.pieces(t_lo, t_hi), b.pieces(t_lo, t_hi), standard,
                        extra_h_m)
    return _reduce(r)


def merged_pieces(paths: Sequence[TimedPath], t0_s: float, t1_s: float,
                  cuts_s: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """[t0, t1] cut at every breakpoint of the paths: the intervals (lo, hi), hi > lo, in time
    order, followed by the instants [c, c] at which a path begins or ends (a path known only
    from, or until, that instant could meet the other exactly there). `cuts_s`: more
    breakpoints (the samples of a path given otherwise)."""
    if not t1_s >= t0_s:
        return np.zeros(0), np.zeros(0)
    cuts = [np.array([t0_s, t1_s])]
    if cuts_s is not None:
        cuts.append(cuts_s[(cuts_s > t0_s) & (cuts_s < t1_s)])
    instants = []
    for p in paths:
        t = p.times_s
        cuts.append(t[(t > t0_s) & (t < t1_s)])
        instants.append(t[0])
        if not p.hold_after:
            instants.append(t[-1])
    edges = np.unique(np.concatenate(cuts))
    inst = np.unique([x for x in instants if t0_s <= x <= t1_s])
    if t1_s == t0_s:
        inst = np.array([t0_s])
    return np.concatenate([edges[:-1], inst]), np.concatenate([edges[1:], inst])


def _select(cond: BoolArray, a: PieceResults, b: PieceResults) -> PieceResults:
    c2 = cond[..., None]
    return PieceResults(
        t_cpa_s=np.where(cond, a.t_cpa_s, b.t_cpa_s),
        dh_cpa_m=np.where(cond, a.dh_cpa_m, b.dh_cpa_m),
        dv_cpa_m=np.where(cond, a.dv_cpa_m, b.dv_cpa_m),
        margin=np.where(cond, a.margin, b.margin),
        lo_s=np.where(c2, a.lo_s, b.lo_s),
        hi_s=np.where(c2, a.hi_s, b.hi_s),
        found=np.where(c2, a.found, b.found),
    )


def _blank(r: PieceResults, keep: BoolArray) -> PieceResults:
    """Pieces outside `keep` found nothing."""
    shape = np.broadcast_shapes(keep.shape, r.margin.shape)
    keep = np.broadcast_to(keep, shape)
    k2 = keep[..., None]
    return PieceResults(
        t_cpa_s=np.where(keep, r.t_cpa_s, np.nan),
        dh_cpa_m=np.where(keep, r.dh_cpa_m, np.inf),
        dv_cpa_m=np.where(keep, r.dv_cpa_m, np.nan),
        margin=np.where(keep, r.margin, np.inf),
        lo_s=np.where(k2, r.lo_s, np.inf),
        hi_s=np.where(k2, r.hi_s, -np.inf),
        found=r.found & k2,
    )


def _reduce(r: PieceResults) -> Encounter:
    """One encounter from time-ordered pieces (1-D)."""
    if not bool(np.isfinite(r.dh_cpa_m).any()):
        return _no_encounter()
    closest = np.flatnonzero(r.dh_cpa_m == r.dh_cpa_m.min())
    i = int(closest[np.argmin(r.t_cpa_s[closest])])  # the earliest of equal distances
    conflict = bool(r.in_conflict.any())
    return Encounter(
        t_cpa_s=float(r.t_cpa_s[i]), dh_cpa_m=float(r.dh_cpa_m[i]),
        dv_cpa_m=float(r.dv_cpa_m[i]), conflict=conflict,
        start_s=float(r.lo_s.min()) if conflict else math.nan,
        end_s=float(r.hi_s.max()) if conflict else math.nan,
        conflict_s=float(r.conflict_s.sum()), min_margin=float(r.margin.min()),
    )


def _no_encounter() -> Encounter:
    return Encounter(math.nan, math.inf, math.nan, False, math.nan, math.nan, 0.0, math.inf)
