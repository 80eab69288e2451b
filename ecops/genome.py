"""The planner's genome and its variation operators (SPEC 2.5), vectorised over candidates.

A candidate for a vehicle owning n tasks is
* `order` (n,): the visiting order (a permutation of task indices 0..n-1),
* `skip` (n,): tasks (by index) the candidate chooses not to visit,
* `seg_len`, `seg_k` (L, K) with L = n + 1 legs: leg l leads to the l-th task of the order
  (the last leg leads home). Each leg holds up to K free segments (length in metres, signed
  curvature in 1/m, |k| <= 1/r_min, k = 0 straight), kept packed at the front of the leg (length 0
  = empty slot), followed by the go-to-goal completion computed when the path is built.

A population is the same arrays with a leading axis P. Operators take and return `Genome`s and
draw from an injected `numpy.random.Generator`; each applies to a subset of rows at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ecops.paths import BoolArray, FloatArray, IntArray


@dataclass(eq=False)
class Genome:
    order: IntArray  # (P, n)
    skip: BoolArray  # (P, n) indexed by task, not by position
    seg_len: FloatArray  # (P, L, K)
    seg_k: FloatArray  # (P, L, K)

    @property
    def size(self) -> int:
        return int(self.order.shape[0])

    @property
    def n_tasks(self) -> int:
        return int(self.order.shape[1])

    @property
    def max_segments(self) -> int:
        return int(self.seg_len.shape[2])

    def take(self, rows: IntArray) -> Genome:
        return Genome(
            self.order[rows].copy(), self.skip[rows].copy(),
            self.seg_len[rows].copy(), self.seg_k[rows].copy(),
        )

    @staticmethod
    def concat(parts: list[Genome]) -> Genome:
        return Genome(
            np.concatenate([g.order for g in parts]),
            np.concatenate([g.skip for g in parts]),
            np.concatenate([g.seg_len for g in parts]),
            np.concatenate([g.seg_k for g in parts]),
        )

    @staticmethod
    def direct(orders: IntArray, max_segments: int) -> Genome:
        """Candidates with the given orders and no free segments (pure go-to-goal paths)."""
        p, n = orders.shape
        return Genome(
            orders.astype(np.intp),
            np.zeros((p, n), dtype=bool),
            np.zeros((p, n + 1, max_segments)),
            np.zeros((p, n + 1, max_segments)),
        )

    def leg_active(self) -> BoolArray:
        """(P, L): legs actually flown (the home leg always is)."""
        skipped_at_pos = np.take_along_axis(self.skip, self.order, axis=1)
        return np.concatenate([~skipped_at_pos, np.ones((self.size, 1), dtype=bool)], axis=1)

    def pack(self) -> None:
        """Move empty slots of every leg to its end (stable), so "the end of a leg" is defined."""
        empty = self.seg_len <= 0.0
        idx = np.argsort(empty, axis=2, kind="stable")
        self.seg_len = np.take_along_axis(self.seg_len, idx, axis=2)
        self.seg_k = np.take_along_axis(self.seg_k, idx, axis=2)
        self.seg_k[self.seg_len <= 0.0] = 0.0
        self.seg_len[self.seg_len <= 0.0] = 0.0

    def remove_task(self, task: int) -> Genome:
        """Genome over n - 1 tasks without `task` (its leg dropped; higher indices shift down)."""
        p, n = self.order.shape
        pos = np.argmax(self.order == task, axis=1)
        keep = np.arange(n - 1)[None, :] + (np.arange(n - 1)[None, :] >= pos[:, None])
        order = np.take_along_axis(self.order, keep, axis=1)
        order = order - (order > task)
        skip = np.delete(self.skip, task, axis=1)
        legs = np.concatenate([keep, np.full((p, 1), n)], axis=1)
        seg_len = np.take_along_axis(self.seg_len, legs[:, :, None], axis=1)
        seg_k = np.take_along_axis(self.seg_k, legs[:, :, None], axis=1)
        return Genome(order, skip, seg_len, seg_k)

    def insert_task(self, positions: IntArray, skip: bool = False) -> Genome:
        """Genome over n + 1 tasks: new task index n inserted at `positions` (P,) of the order,
        with an empty leg leading to it."""
        p, n = self.order.shape
        pos = positions.astype(np.intp)[:, None]
        ar = np.arange(n + 1)[None, :]
        src = np.clip(ar - (ar > pos), 0, max(n - 1, 0))
        if n:
            order = np.take_along_axis(self.order, src, axis=1)
        else:
            order = np.zeros((p, 1), dtype=np.intp)
        order = np.where(ar == pos, n, order)
        skip_new = np.concatenate([self.skip, np.full((p, 1), skip)], axis=1)
        leg_src = np.concatenate([src, np.full((p, 1), n)], axis=1)
        seg_len = np.take_along_axis(self.seg_len, leg_src[:, :, None], axis=1)
        seg_k = np.take_along_axis(self.seg_k, leg_src[:, :, None], axis=1)
        # the leg to the new task starts empty; the leg after it keeps the old detour
        new_leg = np.zeros((p, n + 2), dtype=bool)
        new_leg[:, : n + 1] = ar == pos
        seg_len[new_leg] = 0.0
        seg_k[new_leg] = 0.0
        return Genome(order, skip_new, seg_len, seg_k)


@dataclass(frozen=True)
class SegmentLimits:
    """What a random segment may be, for one vehicle."""

    min_radius_m: float
    max_straight_m: float
    max_radius_factor: float = 4.0


def random_segments(rng: np.random.Generator, shape: tuple[int, ...], lim: SegmentLimits,
                    p_straight: float = 0.35) -> tuple[FloatArray, FloatArray]:
    """Fresh random (length, curvature) arrays: straights, or arcs turning 6-180 degrees."""
    straight = rng.random(shape) < p_straight
    radius = lim.min_radius_m * np.exp(rng.random(shape) * np.log(lim.max_radius_factor))
    sign = np.where(rng.random(shape) < 0.5, -1.0, 1.0)
    turn = rng.uniform(0.1, np.pi, shape)
    length = np.where(straight, rng.uniform(0.05, 1.0, shape) * lim.max_straight_m, radius * turn)
    k = np.where(straight, 0.0, sign / radius)
    return length, k


def perturb_segments(rng: np.random.Generator, length: FloatArray, k: FloatArray,
                     lim: SegmentLimits, scale: float) -> tuple[FloatArray, FloatArray]:
    """Small Gaussian change of existing segments (local search)."""
    kmax = 1.0 / lim.min_radius_m
    new_len = length * np.exp(rng.normal(0.0, 0.3 * scale, length.shape))
    new_len += rng.normal(0.0, 0.05 * scale * lim.max_straight_m, length.shape)
    new_len = np.clip(new_len, 1.0, 2.0 * lim.max_straight_m)
    keep_straight = (k == 0.0) & (rng.random(k.shape) < 0.7)
    new_k = np.clip(k + rng.normal(0.0, 0.25 * scale * kmax, k.shape), -kmax, kmax)
    new_k = np.where(keep_straight, 0.0, new_k)
    return new_len, new_k


def _pick_leg(rng: np.random.Generator, g: Genome) -> IntArray:
    """One flown leg per row, uniformly."""
    weights = rng.random(g.leg_active().shape) * g.leg_active()
    return np.asarray(np.argmax(weights, axis=1), dtype=np.intp)


def _counts(g: Genome, rows: IntArray, legs: IntArray) -> IntArray:
    return np.asarray((g.seg_len[rows, legs] > 0).sum(axis=1), dtype=np.intp)


def mutate_one_point(
    rng: np.random.Generator, g: Genome, rows: IntArray, lim: SegmentLimits
) -> None:
    """Change one or two consecutive segments of a leg; the segments after them are kept as
    they were (relocated to the new end point)."""
    if rows.size == 0:
        return
    k_slots = g.max_segments
    legs = _pick_leg(rng, g)[rows]
    cnt = _counts(g, rows, legs)
    first = np.minimum((rng.random(rows.size) * (cnt + 1)).astype(np.intp), k_slots - 1)
    many = 1 + (rng.random(rows.size) < 0.3)
    slot = np.arange(k_slots)[None, :]
    sel = (slot >= first[:, None]) & (slot < (first + many)[:, None])
    old_len = g.seg_len[rows, legs]
    old_k = g.seg_k[rows, legs]
    fresh_len, fresh_k = random_segments(rng, old_len.shape, lim)
    scale = np.exp(rng.uniform(np.log(0.05), 0.0, (rows.size, 1)))
    pert_len, pert_k = perturb_segments(rng, old_len, old_k, lim, 1.0)
    pert_len = old_len + (pert_len - old_len) * scale
    pert_k = old_k + (pert_k - old_k) * scale
    use_fresh = (old_len <= 0) | (rng.random((rows.size, 1)) < 0.25)
    new_len = np.where(use_fresh, fresh_len, pert_len)
    new_k = np.where(use_fresh, fresh_k, pert_k)
    g.seg_len[rows, legs] = np.where(sel, new_len, old_len)
    g.seg_k[rows, legs] = np.where(sel, new_k, old_k)


def mutate_two_point(
    rng: np.random.Generator, g: Genome, rows: IntArray, lim: SegmentLimits
) -> None:
    """Replace segment j of a leg by a fresh one and drop segments j+1..m-1, so the path
    reconnects to segment m of the original (which follows unchanged)."""
    if rows.size == 0:
        return
    k_slots = g.max_segments
    legs = _pick_leg(rng, g)[rows]
    cnt = _counts(g, rows, legs)
    j = (rng.random(rows.size) * np.maximum(cnt, 1)).astype(np.intp)
    m = j + 1 + (rng.random(rows.size) * np.maximum(cnt - j, 1)).astype(np.intp)
    slot = np.arange(k_slots)[None, :]
    src = np.where(slot <= j[:, None], slot, slot + (m - j - 1)[:, None])
    old_len = np.concatenate([g.seg_len[rows, legs], np.zeros((rows.size, k_slots))], axis=1)
    old_k = np.concatenate([g.seg_k[rows, legs], np.zeros((rows.size, k_slots))], axis=1)
    new_len = np.take_along_axis(old_len, src, axis=1)
    new_k = np.take_along_axis(old_k, src, axis=1)
    fresh_len, fresh_k = random_segments(rng, (rows.size,), lim)
    at_j = slot == j[:, None]
    new_len = np.where(at_j, fresh_len[:, None], new_len)
    new_k = np.where(at_j, fresh_k[:, None], new_k)
    g.seg_len[rows, legs] = new_len
    g.seg_k[rows, legs] = new_k


def mutate_expand(rng: np.random.Generator, g: Genome, rows: IntArray, lim: SegmentLimits) -> None:
    """Append one or two random segments to the end of a leg (before its go-to-goal part)."""
    if rows.size == 0:
        return
    k_slots = g.max_segments
    legs = _pick_leg(rng, g)[rows]
    cnt = _counts(g, rows, legs)
    many = 1 + (rng.random(rows.size) < 0.3)
    first = np.minimum(cnt, k_slots - many)
    slot = np.arange(k_slots)[None, :]
    sel = (slot >= first[:, None]) & (slot < (first + many)[:, None])
    fresh_len, fresh_k = random_segments(rng, (rows.size, k_slots), lim)
    g.seg_len[rows, legs] = np.where(sel, fresh_len, g.seg_len[rows, legs])
    g.seg_k[rows, legs] = np.where(sel, fresh_k, g.seg_k[rows, legs])


def mutate_shrink(rng: np.random.Generator, g: Genome, rows: IntArray, lim: SegmentLimits) -> None:
    """Drop a random number of segments from the end of a leg."""
    del lim
    if rows.size == 0:
        return
    legs = _pick_leg(rng, g)[rows]
    cnt = _counts(g, rows, legs)
    drop = 1 + (rng.random(rows.size) * np.maximum(cnt, 1)).astype(np.intp)
    keep = np.maximum(cnt - drop, 0)
    slot = np.arange(g.max_segments)[None, :]
    g.seg_len[rows, legs] = np.where(slot < keep[:, None], g.seg_len[rows, legs], 0.0)


def mutate_sequence(rng: np.random.Generator, g: Genome, rows: IntArray, p_skip: float) -> None:
    """Change the task order: swap two tasks, move one, or reverse a stretch (2-opt);
    or, with probability `p_skip`, toggle whether one task is visited at all."""
    if rows.size == 0 or g.n_tasks == 0:
        return
    n = g.n_tasks
    toggle = rng.random(rows.size) < (p_skip if n > 1 else 1.0)
    t_rows = rows[toggle]
    if t_rows.size:
        task = rng.integers(0, n, t_rows.size)
        g.skip[t_rows, task] = ~g.skip[t_rows, task]
    o_rows = rows[~toggle]
    if o_rows.size == 0:
        return
    i = rng.integers(0, n, o_rows.size)
    j = (i + 1 + rng.integers(0, n - 1, o_rows.size)) % n
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    kind = rng.integers(0, 3, o_rows.size)
    ar = np.arange(n)[None, :]
    # reverse lo..hi
    rev = np.where((ar >= lo[:, None]) & (ar <= hi[:, None]), (lo + hi)[:, None] - ar, ar)
    # swap lo, hi
    swp = np.where(ar == lo[:, None], hi[:, None], np.where(ar == hi[:, None], lo[:, None], ar))
    # move i to j
    key = ar.astype(float) + np.zeros((o_rows.size, 1))
    key[np.arange(o_rows.size), i] = j + np.where(j > i, 0.5, -0.5)
    mov = np.argsort(key, axis=1, kind="stable")
    src = np.where((kind == 0)[:, None], rev, np.where((kind == 1)[:, None], swp, mov))
    g.order[o_rows] = np.take_along_axis(g.order[o_rows], src, axis=1)


def crossover(rng: np.random.Generator, a: Genome, b: Genome) -> Genome:
    """Start of path a (legs before a random cut, and the first slots of the cut leg) joined to
    the end of path b. The order keeps a's first tasks, then b's remaining ones in b's order."""
    p, n = a.order.shape
    k_slots = a.max_segments
    cut_leg = np.asarray(rng.integers(0, n + 1, size=p), dtype=np.intp)
    cut_slot = np.asarray(rng.integers(0, k_slots + 1, size=p), dtype=np.intp)
    leg = np.arange(n + 1)[None, :, None]
    slot = np.arange(k_slots)[None, None, :]
    from_a = (leg < cut_leg[:, None, None]) | (
        (leg == cut_leg[:, None, None]) & (slot < cut_slot[:, None, None])
    )
    seg_len = np.where(from_a, a.seg_len, b.seg_len)
    seg_k = np.where(from_a, a.seg_k, b.seg_k)
    if n:
        rank_a = np.argsort(a.order, axis=1)  # position of each task in a
        rank_b = np.argsort(b.order, axis=1)
        in_prefix = rank_a < cut_leg[:, None]
        key = np.where(in_prefix, rank_a, n + rank_b)
        order = np.argsort(key, axis=1).astype(np.intp)
        skip = np.where(in_prefix, a.skip, b.skip)
    else:
        order = a.order.copy()
        skip = a.skip.copy()
    child = Genome(order, skip, seg_len, seg_k)
    child.pack()
    return child
