"""Exact conflict geometry of two aircraft over pieces of time on which both move linearly.

Every prediction here is piecewise linear in time (constant-velocity tracks, climbs that level
off, polylines flown at constant speed), so the whole question reduces to one piece: relative
horizontal position `p(s) = p0 + dp * s` and relative height `z(s) = z0 + dz * s` for
`s = (t - t0) / dt` in [0, 1]. On a piece

* the horizontal minimum is violated on the open interval where `|p(s)|^2 < H^2` (a quadratic),
* the vertical minimum on the open interval where `|z(s)| < V` (linear),

and the pair is in conflict exactly on their intersection. The two violations have different
closure rates, so the conflict is neither "at the closest point of approach" nor on either
interval alone: a pair can pass horizontally close while still far apart vertically, and come
together vertically only later.

A circling aircraft (a loiter whose phase nobody can predict) is taken as being **anywhere on
its circle**: the horizontal minimum is violated where the other aircraft is within H of the
circle, an annulus `R - H < |p| < R + H` (a disc when R <= H): at most two intervals a piece.

All functions broadcast over leading axes (peers, candidates, pieces) with numpy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_EMPTY_LO = np.inf
_EMPTY_HI = -np.inf


@dataclass(frozen=True, eq=False)
class PieceResults:
    """What a set of pieces found; leading shape S, conflict intervals (S, 2) in absolute time.

    An empty interval has lo = +inf, hi = -inf and `found` False (a piece of no duration can
    hold a conflict: lo = hi, found True)."""

    t_cpa_s: FloatArray  # time of the least horizontal distance on the piece
    dh_cpa_m: FloatArray  # horizontal distance then (to the circle, for a circling aircraft)
    dv_cpa_m: FloatArray  # signed height difference then (other minus own)
    margin: FloatArray  # least max(dh/H, |dv|/V) - 1 seen on the piece: < 0 iff conflict
    lo_s: FloatArray
    hi_s: FloatArray
    found: BoolArray

    @property
    def in_conflict(self) -> BoolArray:
        return np.asarray(self.found.any(axis=-1))

    @property
    def conflict_s(self) -> FloatArray:
        span = np.where(self.found, self.hi_s - np.where(self.found, self.lo_s, 0.0), 0.0)
        return np.asarray(np.clip(span, 0.0, None).sum(axis=-1))


def _quadratic_below(a: FloatArray, b: FloatArray, c: FloatArray,
                     strict: bool) -> tuple[FloatArray, FloatArray]:
    """Where `a s^2 + 2 b s + c` is < 0 (strict) or <= 0, for a >= 0: an interval (lo, hi),
    empty as (+inf, -inf), the whole line as (-inf, +inf)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        q = -(b + np.copysign(sq, b))
        r1 = q / a
        r2 = c / q
        lo = np.minimum(r1, r2)
        hi = np.maximum(r1, r2)
    moving = a > 0.0
    has = disc > 0.0 if strict else disc >= 0.0
    # q == 0 only when b == 0 and disc == 0 (so c == 0): a double root at s = 0. Roots that
    # overflow (a tiny) stay infinite: the interval is then a half-line, as it should be.
    lo = np.where(q == 0.0, 0.0, lo)
    hi = np.where(q == 0.0, 0.0, hi)
    still_in = (c < 0.0) if strict else (c <= 0.0)
    out_lo = np.where(moving, np.where(has, lo, _EMPTY_LO),
                      np.where(still_in, -np.inf, _EMPTY_LO))
    out_hi = np.where(moving, np.where(has, hi, _EMPTY_HI),
                      np.where(still_in, np.inf, _EMPTY_HI))
    return np.asarray(out_lo, dtype=np.float64), np.asarray(out_hi, dtype=np.float64)


def _vertical(z0: FloatArray, dz: FloatArray, v_m: float) -> tuple[FloatArray, FloatArray]:
    """Where |z0 + dz s| < V (open)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s1 = (-v_m - z0) / dz
        s2 = (v_m - z0) / dz
    level = dz == 0.0
    inside = np.abs(z0) < v_m
    lo = np.where(level, np.where(inside, -np.inf, _EMPTY_LO), np.minimum(s1, s2))
    hi = np.where(level, np.where(inside, np.inf, _EMPTY_HI), np.maximum(s1, s2))
    return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)


def _clip01(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Intersect open (lo, hi) with the closed piece [0, 1]: (max(lo, 0), min(hi, 1)), empty
    (+inf, -inf) unless lo < hi after clipping."""
    clo = np.maximum(lo, 0.0)
    chi = np.minimum(hi, 1.0)
    ok = clo < chi
    return np.where(ok, clo, _EMPTY_LO), np.where(ok, chi, _EMPTY_HI)


def linear_pieces(t0_s: npt.ArrayLike, dt_s: npt.ArrayLike, p0_m: npt.ArrayLike,
                  dp_m: npt.ArrayLike, z0_m: npt.ArrayLike, dz_m: npt.ArrayLike,
                  h_m: npt.ArrayLike, v_m: float) -> PieceResults:
    """Pieces on which both aircraft fly straight: relative position `p0 (..., 2)` moving by
    `dp (..., 2)` over `dt` seconds from `t0`, relative height `z0` changing by `dz`; minima
    `h_m` (per piece: it may carry a prediction's uncertainty) and `v_m`."""
    p0 = np.asarray(p0_m, dtype=np.float64)
    dp = np.asarray(dp_m, dtype=np.float64)
    z0 = np.asarray(z0_m, dtype=np.float64)
    dz = np.asarray(dz_m, dtype=np.float64)
    t0 = np.asarray(t0_s, dtype=np.float64)
    dt = np.asarray(dt_s, dtype=np.float64)
    h = np.asarray(h_m, dtype=np.float64)
    shape = np.broadcast_shapes(p0.shape[:-1], dp.shape[:-1], z0.shape, dz.shape, t0.shape,
                                dt.shape, h.shape)
    p0 = np.broadcast_to(p0, (*shape, 2))
    dp = np.broadcast_to(dp, (*shape, 2))
    z0, dz, t0, dt, h = (np.broadcast_to(x, shape) for x in (z0, dz, t0, dt, h))
    a = np.einsum("...i,...i->...", dp, dp)
    b = np.einsum("...i,...i->...", p0, dp)
    c = np.einsum("...i,...i->...", p0, p0) - h * h
    hlo, hhi = _quadratic_below(a, b, c, strict=True)
    vlo, vhi = _vertical(z0, dz, v_m)
    lo, hi = _clip01(np.maximum(hlo, vlo), np.minimum(hhi, vhi))
    with np.errstate(divide="ignore", invalid="ignore"):
        s_cpa = np.where(a > 0.0, np.clip(-b / np.where(a > 0.0, a, 1.0), 0.0, 1.0), 0.0)
    dh_cpa = _norm(p0 + dp * s_cpa[..., None])
    dv_cpa = z0 + dz * s_cpa
    probes = [np.zeros(shape), np.ones(shape), s_cpa,
              _mid(lo, hi)]
    margin = _min_margin(probes, lambda s: _norm(p0 + dp * s[..., None]), z0, dz, h, v_m)
    found = hi > lo
    empty = np.stack([~found, np.ones(shape, dtype=bool)], axis=-1)
    return PieceResults(
        t_cpa_s=t0 + s_cpa * dt, dh_cpa_m=dh_cpa, dv_cpa_m=dv_cpa, margin=margin,
        lo_s=np.where(empty, _EMPTY_LO, (t0 + np.where(found, lo, 0.0) * dt)[..., None]),
        hi_s=np.where(empty, _EMPTY_HI, (t0 + np.where(found, hi, 0.0) * dt)[..., None]),
        found=~empty,
    )


def ring_pieces(t0_s: npt.ArrayLike, dt_s: npt.ArrayLike, p0_m: npt.ArrayLike,
                dp_m: npt.ArrayLike, z0_m: npt.ArrayLike, dz_m: npt.ArrayLike,
                radius_m: npt.ArrayLike, h_m: npt.ArrayLike, v_m: float) -> PieceResults:
    """Pieces on which one aircraft flies straight and the other circles somewhere on a circle:
    `p0`, `dp` are the straight flyer's position relative to the circle's centre; `z0`, `dz`
    the height difference (circler minus flyer)."""
    p0 = np.asarray(p0_m, dtype=np.float64)
    dp = np.asarray(dp_m, dtype=np.float64)
    z0 = np.asarray(z0_m, dtype=np.float64)
    dz = np.asarray(dz_m, dtype=np.float64)
    t0 = np.asarray(t0_s, dtype=np.float64)
    dt = np.asarray(dt_s, dtype=np.float64)
    r = np.asarray(radius_m, dtype=np.float64)
    h = np.asarray(h_m, dtype=np.float64)
    shape = np.broadcast_shapes(p0.shape[:-1], dp.shape[:-1], z0.shape, dz.shape, t0.shape,
                                dt.shape, r.shape, h.shape)
    p0 = np.broadcast_to(p0, (*shape, 2))
    dp = np.broadcast_to(dp, (*shape, 2))
    z0, dz, t0, dt, r, h = (np.broadcast_to(x, shape) for x in (z0, dz, t0, dt, r, h))
    a = np.einsum("...i,...i->...", dp, dp)
    b = np.einsum("...i,...i->...", p0, dp)
    pp = np.einsum("...i,...i->...", p0, p0)
    olo, ohi = _quadratic_below(a, b, pp - (r + h) ** 2, strict=True)
    inner = r - h
    ilo, ihi = _quadratic_below(a, b, pp - np.maximum(inner, 0.0) ** 2, strict=False)
    has_inner = (inner > 0.0) & (ilo <= ihi)
    # annulus = (olo, ohi) minus [ilo, ihi]
    a_lo = olo
    a_hi = np.where(has_inner, np.minimum(ohi, ilo), ohi)
    b_lo = np.where(has_inner, np.maximum(olo, ihi), _EMPTY_LO)
    b_hi = np.where(has_inner, ohi, _EMPTY_HI)
    vlo, vhi = _vertical(z0, dz, v_m)
    lo1, hi1 = _clip01(np.maximum(a_lo, vlo), np.minimum(a_hi, vhi))
    lo2, hi2 = _clip01(np.maximum(b_lo, vlo), np.minimum(b_hi, vhi))
    with np.errstate(divide="ignore", invalid="ignore"):
        s_near = np.where(a > 0.0, np.clip(-b / np.where(a > 0.0, a, 1.0), 0.0, 1.0), 0.0)
    n_near = _norm(p0 + dp * s_near[..., None])
    n0 = np.sqrt(pp)
    n1 = _norm(p0 + dp)
    s_far = np.where(n1 > n0, 1.0, 0.0)
    n_far = np.maximum(n0, n1)
    # first crossing of the circle itself, if any
    clo, chi = _quadratic_below(a, b, pp - r * r, strict=False)
    s_cross = np.where((clo >= 0.0) & (clo <= 1.0), clo,
                       np.where((chi >= 0.0) & (chi <= 1.0), chi, np.nan))
    crosses = np.isfinite(s_cross) & (n_near <= r) & (r <= n_far)
    s_cpa = np.where(crosses, np.nan_to_num(s_cross), np.where(r < n_near, s_near, s_far))
    dh_cpa = np.where(crosses, 0.0, np.where(r < n_near, n_near - r, r - n_far))

    def ring_dist(s: FloatArray) -> FloatArray:
        return np.asarray(np.abs(_norm(p0 + dp * s[..., None]) - r))

    probes = [np.zeros(shape), np.ones(shape), s_cpa, s_near,
              _mid(lo1, hi1), _mid(lo2, hi2)]
    margin = _min_margin(probes, ring_dist, z0, dz, h, v_m)
    empty = np.stack([hi1 <= lo1, hi2 <= lo2], axis=-1)
    lo = np.stack([np.where(hi1 > lo1, lo1, 0.0), np.where(hi2 > lo2, lo2, 0.0)], axis=-1)
    hi = np.stack([np.where(hi1 > lo1, hi1, 0.0), np.where(hi2 > lo2, hi2, 0.0)], axis=-1)
    return PieceResults(
        t_cpa_s=t0 + s_cpa * dt, dh_cpa_m=dh_cpa, dv_cpa_m=z0 + dz * s_cpa, margin=margin,
        lo_s=np.where(empty, _EMPTY_LO, t0[..., None] + lo * dt[..., None]),
        hi_s=np.where(empty, _EMPTY_HI, t0[..., None] + hi * dt[..., None]),
        found=~empty,
    )


def _mid(lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Midpoint of each non-empty interval (0 for empty ones)."""
    found = hi > lo
    return np.asarray(np.where(found, 0.5 * (np.where(found, lo, 0.0) + np.where(found, hi, 0.0)),
                               0.0))


def _norm(v: FloatArray) -> FloatArray:
    return np.asarray(np.sqrt(np.einsum("...i,...i->...", v, v)))


def _min_margin(probes: list[FloatArray], dist: Callable[[FloatArray], FloatArray],
                z0: FloatArray, dz: FloatArray, h: FloatArray, v_m: float) -> FloatArray:
    out = np.full(z0.shape, np.inf)
    for s in probes:
        dh = dist(s)
        dv = np.abs(z0 + dz * s)
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.maximum(dh / h, dv / v_m) - 1.0
        out = np.minimum(out, np.where(np.isnan(m), np.inf, m))
    return out
