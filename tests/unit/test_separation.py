"""Separation (issue 21): the standard, altitude layers, conflict prediction, plan penalty and
the in-flight resolution rule (`ecops.separation`)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ecops.separation import (
    LayerAssignment,
    LayerError,
    SeparationStandard,
    assign_layers,
    horizontal_problem,
    vertical_problem,
)

STD = SeparationStandard()  # 100 m / 30 m

# --- the standard ------------------------------------------------------------------------


def test_conflict_needs_both_minima_violated() -> None:
    assert STD.in_conflict(99.9, 29.9)
    assert STD.in_conflict(0.0, -10.0)
    assert not STD.in_conflict(100.0, 0.0)  # at the minimum is separated
    assert not STD.in_conflict(0.0, 30.0)
    assert not STD.in_conflict(0.0, -30.0)
    assert STD.conflicts([50.0, 150.0, 50.0], [10.0, 10.0, -40.0]).tolist() == [
        True, False, False]
    assert STD.margin(50.0, 15.0) == pytest.approx(-0.5)
    assert STD.margin(200.0, 0.0) == pytest.approx(1.0)


@pytest.mark.parametrize("value", [0.0, -5.0, math.nan, math.inf, 1e9, True, "100"])
def test_unusable_standard_is_refused_with_the_key_named(value: object) -> None:
    assert horizontal_problem(value) is not None  # type: ignore[arg-type]
    assert vertical_problem(value) is not None  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="min_horizontal_separation_m"):
        SeparationStandard(min_horizontal_m=value)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="min_vertical_separation_m"):
        SeparationStandard(min_vertical_m=value)  # type: ignore[arg-type]


def test_sane_values_pass() -> None:
    assert horizontal_problem(100.0) is None and vertical_problem(30) is None
    assert SeparationStandard(50.0, 15.0).min_vertical_m == 15.0


# --- altitude layers -------------------------------------------------------------------------


def _layers(req: dict[str, float], floor: float = 20.0, ceiling: float = 400.0,
            v: float = 30.0) -> LayerAssignment:
    out = assign_layers(req, SeparationStandard(100.0, v), floor, ceiling)
    assert isinstance(out, LayerAssignment), out
    return out


def test_two_vehicles_asking_for_one_height_the_second_climbs() -> None:
    out = _layers({"uav1": 100.0, "uav2": 100.0})
    assert out.heights_m == (100.0, 130.0)
    assert out.changed == ("uav2",)
    [note] = out.notes()
    assert "'uav2'" in note and "130 m" in note and "not 100 m" in note


def test_three_at_one_height_spread_around_it_least_total_shift() -> None:
    # 70/100/130 moves 60 m in total; keeping the first (100/130/160) would move 90 m
    assert _layers({"a": 100.0, "b": 100.0, "c": 100.0}).heights_m == (70.0, 100.0, 130.0)


def test_issue_eight_aircraft_20m_apart_become_30m_apart() -> None:
    req = {f"uav{i + 1}": 100.0 + 20.0 * i for i in range(8)}
    out = _layers(req)
    h = sorted(out.heights_m)
    assert all(b - a >= 30.0 for a, b in itertools.pairwise(h))
    # the order of the operator's heights is kept
    assert list(out.heights_m) == sorted(out.heights_m)


def test_separated_heights_are_kept() -> None:
    req = {"a": 170.0, "b": 100.0, "c": 130.5}
    out = _layers(req)
    assert out.heights_m == (170.0, 100.0, 130.5)
    assert out.changed == () and out.notes() == ()


def test_heights_outside_the_limits_are_brought_in() -> None:
    out = _layers({"a": 10.0, "b": 500.0}, floor=30.0, ceiling=120.0)
    assert out.heights_m == (30.0, 120.0)


def test_ties_keep_vehicle_order_and_the_ceiling_pushes_down() -> None:
    out = _layers({"a": 120.0, "b": 120.0, "c": 120.0}, floor=30.0, ceiling=120.0)
    assert out.heights_m == (60.0, 90.0, 120.0)


def test_no_room_is_an_error_naming_the_vehicles_and_the_room() -> None:
    req = {f"uav{i + 1}": 100.0 for i in range(5)}
    out = assign_layers(req, STD, 30.0, 120.0)
    assert isinstance(out, LayerError)
    assert out.needed_m == 120.0 and out.available_m == 90.0
    msg = str(out)
    assert "uav1, uav2, uav3, uav4, uav5" in msg
    assert "120 m" in msg and "90 m" in msg and "\n" not in msg


def test_exactly_enough_room_fits() -> None:
    out = _layers({f"v{i}": 50.0 for i in range(4)}, floor=30.0, ceiling=120.0)
    assert out.heights_m == (30.0, 60.0, 90.0, 120.0)


def test_unusable_arguments_raise() -> None:
    with pytest.raises(ValueError, match="above the ceiling"):
        assign_layers({"a": 100.0}, STD, 200.0, 100.0)
    with pytest.raises(ValueError, match="'a'"):
        assign_layers({"a": math.nan}, STD, 0.0, 100.0)
    assert assign_layers({}, STD, 0.0, 10.0) == LayerAssignment((), (), (), 30.0)


@st.composite
def _layer_problem(draw: st.DrawFn) -> tuple[dict[str, float], float, float, float]:
    n = draw(st.integers(0, 9))
    ints = draw(st.booleans())
    height = st.integers(-50, 500).map(float) if ints else st.floats(-50.0, 500.0)
    req = {f"v{i}": draw(height) for i in range(n)}
    v = draw(st.sampled_from([5.0, 15.0, 30.0, 33.3, 50.0]))
    floor = draw(st.floats(0.0, 150.0))
    ceiling = floor + draw(st.floats(0.0, 400.0))
    return req, v, floor, ceiling


@settings(max_examples=300, deadline=None)
@given(_layer_problem())
def test_layers_separated_within_limits_order_kept_or_error_exactly_when_no_room(
        problem: tuple[dict[str, float], float, float, float]) -> None:
    req, v, floor, ceiling = problem
    n = len(req)
    out = assign_layers(req, SeparationStandard(100.0, v), floor, ceiling)
    fits = n <= 1 or (n - 1) * v <= ceiling - floor
    if not fits:
        assert isinstance(out, LayerError)
        assert out.ids == tuple(req)
        return
    assert isinstance(out, LayerAssignment)
    h = np.array(out.heights_m)
    r = np.array(list(req.values()))
    tol = 1e-6
    assert np.all(h >= floor - tol) and np.all(h <= ceiling + tol)
    order = sorted(range(n), key=lambda i: (r[i], i))
    hs = h[order]
    assert np.all(np.diff(hs) >= v - tol)  # pairwise separated, requested order kept
    already = (n == 0 or (np.all(np.diff(np.sort(r)) >= v)
                          and np.all(r >= floor) and np.all(r <= ceiling)))
    if already:
        assert out.heights_m == tuple(req.values())
        assert out.changed == ()
    assert set(out.changed) == {k for k, a, b in zip(req, r, h, strict=True) if a != b}


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=1, max_size=3), st.integers(5, 15),
       st.integers(0, 10), st.integers(20, 45))
def test_layers_move_the_least_total_metres(req_list: list[int], v: int, floor: int,
                                            ceiling: int) -> None:
    """Brute force on the integer grid (an optimum of integer data is integer)."""
    n = len(req_list)
    assume((n - 1) * v <= ceiling - floor)
    req = {f"v{i}": float(x) for i, x in enumerate(req_list)}
    out = assign_layers(req, SeparationStandard(100.0, float(v)), float(floor), float(ceiling))
    assert isinstance(out, LayerAssignment)
    grid = np.arange(floor, ceiling + 1, dtype=float)
    combos = np.stack(np.meshgrid(*([grid] * n), indexing="ij"), axis=-1).reshape(-1, n)
    r = np.array(req_list, dtype=float)
    order = sorted(range(n), key=lambda i: (r[i], i))
    ok = np.all(np.diff(combos[:, order], axis=1) >= v, axis=1)
    best = np.abs(combos[ok] - r).sum(axis=1).min()
    assert np.abs(np.array(out.heights_m) - r).sum() == pytest.approx(best, abs=1e-6)
