"""Genome operators keep candidates well formed (property tests, ~3 s)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ecops.genome import (
    Genome,
    SegmentLimits,
    crossover,
    mutate_expand,
    mutate_one_point,
    mutate_sequence,
    mutate_shrink,
    mutate_two_point,
)

LIM = SegmentLimits(min_radius_m=60.0, max_straight_m=800.0)
K = 5


def _random_genome(rng: np.random.Generator, p: int, n: int) -> Genome:
    orders = np.array([rng.permutation(n) for _ in range(p)], dtype=np.intp).reshape(p, n)
    g = Genome.direct(orders, K)
    mutate_expand(rng, g, np.arange(p), LIM)
    mutate_expand(rng, g, np.arange(0, p, 2), LIM)
    g.skip = rng.random((p, n)) < 0.2
    g.pack()
    return g


def _well_formed(g: Genome) -> None:
    p, n = g.order.shape
    assert np.array_equal(np.sort(g.order, axis=1), np.tile(np.arange(n), (p, 1)))
    assert g.seg_len.shape == (p, n + 1, K) and g.seg_k.shape == (p, n + 1, K)
    assert np.all(g.seg_len >= 0.0)
    assert np.all(np.abs(g.seg_k) <= 1.0 / LIM.min_radius_m + 1e-12)
    used = g.seg_len > 0
    assert not np.any(~used[:, :, :-1] & used[:, :, 1:]), "empty slot before a used one"


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 12), st.integers(0, 7))
def test_operators_keep_genomes_well_formed(seed: int, p: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    g = _random_genome(rng, p, n)
    _well_formed(g)
    rows = np.arange(p)
    for op in (mutate_one_point, mutate_two_point, mutate_expand, mutate_shrink):
        op(rng, g, rows, LIM)
        g.pack()
        _well_formed(g)
    mutate_sequence(rng, g, rows, 0.2)
    _well_formed(g)
    child = crossover(rng, g, _random_genome(rng, p, n))
    _well_formed(child)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 7))
def test_insert_then_remove_gives_the_genome_back(seed: int, p: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    g = _random_genome(rng, p, n)
    pos = rng.integers(0, n + 1, p)
    bigger = g.insert_task(pos)
    _well_formed(bigger)
    assert np.all(bigger.order[np.arange(p), pos] == n)
    assert np.all(bigger.seg_len[np.arange(p), pos] == 0.0)  # fresh leg to the new task
    back = bigger.remove_task(n)
    assert np.array_equal(back.order, g.order)
    assert np.array_equal(back.skip, g.skip)
    # legs other than the one after the insertion point are untouched
    assert np.array_equal(back.seg_len, g.seg_len)
    smaller = g.remove_task(int(rng.integers(0, n)))
    _well_formed(smaller)


def test_sequence_mutation_changes_orders() -> None:
    rng = np.random.default_rng(0)
    g = Genome.direct(np.tile(np.arange(6), (200, 1)), K)
    mutate_sequence(rng, g, np.arange(200), 0.0)
    changed = np.any(g.order != np.arange(6), axis=1)
    assert changed.mean() > 0.95
