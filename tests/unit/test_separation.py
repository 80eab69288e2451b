"""Separation (issue 21): the standard, altitude layers, conflict prediction, plan penalty and
the in-flight resolution rule (`ecops.separation`)."""

from __future__ import annotations

import dataclasses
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


# --- closest approach and conflict intervals ------------------------------------------------

from ecops.separation import (  # noqa: E402
    Failsafe,
    Hold,
    LastMission,
    PeerTrack,
    TimedPath,
    autopilot_path,
    closest_approach,
    path_encounter,
    plan_separation,
)


def _track(name: str, ne: tuple[float, float], vel: tuple[float, float], alt: float = 100.0,
           climb: float = 0.0, t: float = 0.0, sysid: int = 1) -> PeerTrack:
    return PeerTrack(name, sysid, t, ne, alt, vel, climb)


def _cpa(own: PeerTrack, other: PeerTrack, lookahead: float = 60.0,
         now: float = 0.0) -> dict[str, float]:
    r = closest_approach(own, [other], now, lookahead, STD)
    return {k: float(getattr(r, k)[0]) for k in
            ("t_cpa_s", "dh_cpa_m", "dv_cpa_m", "conflict", "start_s", "end_s")}


def test_head_on() -> None:
    r = _cpa(_track("a", (0.0, 0.0), (20.0, 0.0)), _track("b", (2000.0, 0.0), (-20.0, 0.0)))
    assert r["t_cpa_s"] == pytest.approx(50.0) and r["dh_cpa_m"] == pytest.approx(0.0)
    assert r["conflict"] and r["start_s"] == pytest.approx(47.5)
    assert r["end_s"] == pytest.approx(52.5)


def test_crossing_at_right_angles() -> None:
    r = _cpa(_track("a", (-1000.0, 0.0), (20.0, 0.0)), _track("b", (0.0, -1000.0), (0.0, 20.0)))
    half = 100.0 / math.sqrt(2.0) / 20.0  # |1000 - 20 t| * sqrt(2) < 100
    assert r["t_cpa_s"] == pytest.approx(50.0)
    assert (r["start_s"], r["end_s"]) == (pytest.approx(50.0 - half), pytest.approx(50.0 + half))


def test_overtaking() -> None:
    r = _cpa(_track("a", (0.0, 0.0), (15.0, 0.0)), _track("b", (-500.0, 50.0), (25.0, 0.0)))
    half = math.sqrt(100.0**2 - 50.0**2) / 10.0
    assert r["t_cpa_s"] == pytest.approx(50.0) and r["dh_cpa_m"] == pytest.approx(50.0)
    assert (r["start_s"], r["end_s"]) == (pytest.approx(50.0 - half), pytest.approx(50.0 + half))


def test_head_on_one_vertical_minimum_apart_is_separated() -> None:
    r = _cpa(_track("a", (0.0, 0.0), (20.0, 0.0)),
             _track("b", (2000.0, 0.0), (-20.0, 0.0), alt=130.0))
    assert r["dh_cpa_m"] == pytest.approx(0.0) and r["dv_cpa_m"] == pytest.approx(30.0)
    assert not r["conflict"] and math.isnan(r["start_s"])


def test_diverging() -> None:
    r = _cpa(_track("a", (0.0, 0.0), (-20.0, 0.0)), _track("b", (200.0, 0.0), (20.0, 0.0)))
    assert r["t_cpa_s"] == 0.0 and r["dh_cpa_m"] == pytest.approx(200.0) and not r["conflict"]
    # diverging out of a conflict: it lasts until 100 m
    r = _cpa(_track("a", (0.0, 0.0), (-20.0, 0.0)), _track("b", (50.0, 0.0), (20.0, 0.0)))
    assert r["conflict"] and r["start_s"] == 0.0 and r["end_s"] == pytest.approx(1.25)


def test_vertical_closure_only() -> None:
    # flying in formation 50 m apart, one descending onto the other's height at 2 m/s
    r = _cpa(_track("a", (0.0, 0.0), (20.0, 0.0)),
             _track("b", (0.0, 50.0), (20.0, 0.0), alt=200.0, climb=-2.0))
    assert r["dh_cpa_m"] == pytest.approx(50.0)
    assert r["conflict"] and r["start_s"] == pytest.approx(35.0) and r["end_s"] == 60.0


def test_close_horizontally_and_vertically_at_different_times_is_no_conflict() -> None:
    # they pass 0 m apart horizontally at t = 10 while 60 m apart vertically; the heights come
    # within 30 m only from t = 15 on, when they are 200 m apart horizontally and opening
    own = _track("a", (0.0, 0.0), (20.0, 0.0))
    other = _track("b", (400.0, 0.0), (-20.0, 0.0), alt=160.0, climb=-2.0)
    r = _cpa(own, other)
    assert r["t_cpa_s"] == pytest.approx(10.0) and r["dv_cpa_m"] == pytest.approx(40.0)
    assert not r["conflict"]
    r = _cpa(own, replace_climb(other, -4.0))  # closing vertically faster: now they meet
    assert r["conflict"]


def replace_climb(t: PeerTrack, climb: float) -> PeerTrack:
    return PeerTrack(t.vehicle, t.system_id, t.t_s, t.ne_m, t.alt_m, t.vel_ne_mps, climb)


def test_reports_of_different_ages_are_brought_to_now() -> None:
    own = _track("a", (0.0, 0.0), (20.0, 0.0), t=10.0)
    other = _track("b", (2400.0, 0.0), (-20.0, 0.0), t=0.0)  # at 2200 m by t = 10
    r = _cpa(own, other, now=10.0)
    assert r["t_cpa_s"] == pytest.approx(10.0 + 2200.0 / 40.0)


_coord = st.floats(-2000.0, 2000.0)
_speed = st.floats(-30.0, 30.0)


@st.composite
def _tracks(draw: st.DrawFn, name: str) -> PeerTrack:
    return PeerTrack(name, 1, draw(st.floats(-5.0, 0.0)), (draw(_coord), draw(_coord)),
                     draw(st.floats(0.0, 200.0)), (draw(_speed), draw(_speed)),
                     draw(st.floats(-5.0, 5.0)))


def _sampled(own: PeerTrack, other: PeerTrack, now: float, lookahead: float,
             dt: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = now + np.arange(0.0, lookahead + 1e-9, dt)
    dh = np.linalg.norm(other.ne_at(t) - own.ne_at(t), axis=-1)
    dv = (other.alt_m + other.climb_mps * (t - other.t_s)) - (own.alt_m + own.climb_mps
                                                             * (t - own.t_s))
    return t, dh, dv


@settings(max_examples=300, deadline=None)
@given(_tracks("a"), _tracks("b"), st.floats(0.0, 90.0))
def test_cpa_is_symmetric(a: PeerTrack, b: PeerTrack, lookahead: float) -> None:
    ab = _cpa(a, b, lookahead)
    ba = _cpa(b, a, lookahead)
    for k in ("t_cpa_s", "dh_cpa_m", "conflict", "start_s", "end_s"):
        assert ab[k] == pytest.approx(ba[k], abs=1e-9, nan_ok=True), k
    assert ab["dv_cpa_m"] == pytest.approx(-ba["dv_cpa_m"], abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(_tracks("a"), _tracks("b"), st.floats(0.0, 90.0))
def test_conflict_detection_never_misses_what_fine_sampling_finds(
        a: PeerTrack, b: PeerTrack, lookahead: float) -> None:
    r = _cpa(a, b, lookahead)
    t, dh, dv = _sampled(a, b, 0.0, lookahead)
    hit = (dh < STD.min_horizontal_m - 1e-6) & (np.abs(dv) < STD.min_vertical_m - 1e-6)
    if hit.any():
        assert r["conflict"]
        assert r["start_s"] <= t[hit].min() + 1e-6 and r["end_s"] >= t[hit].max() - 1e-6
    # and what it reports is real: the middle of the interval is in conflict
    if r["conflict"]:
        mid = 0.5 * (r["start_s"] + r["end_s"])
        _, dh_m, dv_m = _sampled(a, b, mid, 0.0)
        assert dh_m[0] <= STD.min_horizontal_m + 1e-6
        assert abs(dv_m[0]) <= STD.min_vertical_m + 1e-6
    assert r["dh_cpa_m"] <= dh.min() + 1e-6


# --- predicted paths: polylines, circles, the autopilot alone --------------------------------


def test_bad_predictions_are_refused() -> None:
    with pytest.raises(ValueError, match="finite"):
        TimedPath.straight([0.0, 1.0], [[0.0, 0.0], [math.nan, 0.0]], 100.0)
    with pytest.raises(ValueError, match="decrease"):
        TimedPath.straight([1.0, 0.0], [[0.0, 0.0], [1.0, 0.0]], 100.0)
    with pytest.raises(ValueError, match="as many"):
        TimedPath.straight([0.0, 1.0], [[0.0, 0.0]], 100.0)
    with pytest.raises(ValueError, match="finite"):  # NaN passes a '>= 0' check
        TimedPath.straight([0.0, 1.0], [[0.0, 0.0], [1.0, 0.0]], 100.0, uncertainty_m=math.nan)
    with pytest.raises(ValueError, match="finite"):
        PeerTrack("a", 1, 0.0, (0.0, math.inf), 100.0)
    with pytest.raises(ValueError, match="lookahead"):
        closest_approach(_track("a", (0.0, 0.0), (1.0, 0.0)), [], 0.0, -1.0, STD)


def test_path_encounter_of_tracks_is_the_cpa() -> None:
    a = _track("a", (0.0, 0.0), (20.0, 0.0))
    b = _track("b", (2000.0, 0.0), (-20.0, 0.0))
    e = path_encounter(a.predict(0.0, 60.0, 3.0), b.predict(0.0, 60.0, 3.0), 0.0, 60.0, STD)
    assert e.conflict and e.t_cpa_s == pytest.approx(50.0)
    assert (e.start_s, e.end_s, e.conflict_s) == (pytest.approx(47.5), pytest.approx(52.5),
                                                  pytest.approx(5.0))
    assert e.min_margin < 0.0


def test_commanded_height_levels_off() -> None:
    # b is 60 m above, commanded down to 30 m above at 3 m/s: levels at t = 10, never within 30
    a = _track("a", (0.0, 0.0), (20.0, 0.0))
    b = PeerTrack("b", 2, 0.0, (2000.0, 0.0), 160.0, (-20.0, 0.0), -1.0, target_alt_m=130.0)
    p = b.predict(0.0, 60.0, 3.0)
    assert p.times_s.tolist() == [0.0, 10.0, 60.0] and p.alt_m.tolist() == [160, 130, 130]
    e = path_encounter(a.predict(0.0, 60.0, 3.0), p, 0.0, 60.0, STD)
    assert not e.conflict and e.dv_cpa_m == pytest.approx(30.0)
    # pure constant velocity would have it descend through a's height
    assert bool(closest_approach(a, [b], 0.0, 60.0, STD).conflict[0])


def test_crossing_a_circling_aircraft_anywhere_on_its_circle() -> None:
    circling = TimedPath(np.array([0.0, 100.0]), np.zeros((2, 2)), np.array([100.0, 100.0]),
                         np.array([300.0, 300.0]))
    flyer = TimedPath.straight([0.0, 100.0], [[-1000.0, 0.0], [1000.0, 0.0]], 100.0)
    e = path_encounter(flyer, circling, 0.0, 100.0, STD)
    # within 100 m of the 300 m circle: 200 < |x| < 400, i.e. t in (30, 40) and (60, 70)
    assert e.conflict and e.start_s == pytest.approx(30.0) and e.end_s == pytest.approx(70.0)
    assert e.conflict_s == pytest.approx(20.0) and e.dh_cpa_m == pytest.approx(0.0)
    assert e.t_cpa_s == pytest.approx(35.0)


_MISSION = LastMission((1000.0, 0.0), (1000.0, 1000.0), (0.0, 0.0), alt_m=100.0)


def test_autopilot_alone_flies_current_next_home_and_circles_home() -> None:
    last = _track("b", (2000.0, 0.0), (-20.0, 0.0))
    p = autopilot_path(last, _MISSION, 300.0, climb_mps=3.0)
    arrive = 100.0 + (math.hypot(1000.0, 1000.0) - 90.0) / 20.0
    assert p.times_s.tolist() == pytest.approx([0.0, 50.0, 100.0, arrive, arrive, 300.0])
    assert p.ne_m[1].tolist() == [1000.0, 0.0] and p.ne_m[2].tolist() == [1000.0, 1000.0]
    assert p.radius_m.tolist() == [0.0, 0.0, 0.0, 0.0, 90.0, 90.0]
    assert p.hold_after and p.position_at(10_000.0) == ((0.0, 0.0), 100.0, 90.0)
    # past Current already: Next, then home
    p2 = autopilot_path(_track("b", (1000.0, 500.0), (0.0, 20.0)),
                        dataclasses.replace(_MISSION, active_item=2), 300.0, climb_mps=3.0)
    assert p2.times_s[1] == pytest.approx(25.0) and p2.ne_m[1].tolist() == [1000.0, 1000.0]


def test_autopilot_alone_returns_at_the_final_items_height() -> None:
    # flying a +30 m resolution offset (Current, Next at 130 m), home at its 100 m layer
    last = _track("b", (2000.0, 0.0), (-20.0, 0.0), alt=130.0)
    p = autopilot_path(last, dataclasses.replace(_MISSION, alt_m=130.0, home_alt_m=100.0),
                       300.0, climb_mps=3.0)
    assert p.times_s.tolist() == pytest.approx([0.0, 50.0, 100.0, 110.0, p.times_s[4],
                                                p.times_s[4], 300.0])
    assert p.alt_m.tolist() == pytest.approx([130.0, 130.0, 130.0, 100.0, 100.0, 100.0, 100.0])


def test_circling_peer_is_predicted_on_its_circle() -> None:
    # circling 300 m around the origin; constant velocity would fly it off eastwards
    circ = PeerTrack("b", 2, 0.0, (300.0, 0.0), 100.0, (0.0, 20.0),
                     hold=Hold((0.0, 0.0), 300.0))
    p = circ.predict(0.0, 60.0, 3.0)
    assert p.radius_m.tolist() == [300.0, 300.0] and p.ne_m.tolist() == [[0, 0], [0, 0]]
    flyer = _track("a", (-1000.0, 0.0), (20.0, 0.0))
    e = path_encounter(flyer.predict(0.0, 60.0, 3.0), p, 0.0, 60.0, STD)
    assert e.conflict and e.start_s == pytest.approx(30.0)
    assert not bool(closest_approach(flyer, [circ], 0.0, 60.0, STD).conflict[0])


def test_autopilot_failsafe_turns_for_home_at_the_rtl_altitude() -> None:
    last = _track("b", (2000.0, 0.0), (-20.0, 0.0))
    p = autopilot_path(last, _MISSION, 300.0, climb_mps=3.0,
                       failsafe=Failsafe(after_s=20.0, alt_m=130.0, radius_m=80.0))
    # straight on until the failsafe at 20 s (1600 m), then home: (1600 - 80) / 20 = 76 s
    assert p.times_s.tolist() == pytest.approx([0.0, 20.0, 30.0, 96.0, 96.0, 300.0])
    assert p.alt_m.tolist() == pytest.approx([100.0, 100.0, 130.0, 130.0, 130.0, 130.0])
    assert p.radius_m[-1] == 80.0 and p.ne_m[3].tolist() == pytest.approx([80.0, 0.0])


@st.composite
def _paths(draw: st.DrawFn) -> TimedPath:
    n = draw(st.integers(1, 5))
    steps = [draw(st.floats(0.0, 30.0)) for _ in range(n - 1)]
    t = np.concatenate([[draw(st.floats(-10.0, 10.0))], np.zeros(n - 1)])
    t[1:] = t[0] + np.cumsum(steps)
    ne = np.array([[draw(_coord) / 4.0, draw(_coord) / 4.0] for _ in range(n)])
    alt = np.array([draw(st.floats(50.0, 150.0)) for _ in range(n)])
    radius = np.zeros(n)
    if draw(st.booleans()):  # ends circling its last point
        t = np.append(t, t[-1])
        ne = np.vstack([ne, ne[-1]])
        alt = np.append(alt, alt[-1])
        radius = np.append(radius, draw(st.floats(20.0, 300.0)))
        return TimedPath(t, ne, alt, radius, hold_after=draw(st.booleans()))
    return TimedPath(t, ne, alt, radius, hold_after=draw(st.booleans()))


def _dist_sampled(a: TimedPath, b: TimedPath,
                  t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Horizontal distance (to the circle of a circling one; between the nearest points of
    two circles), height difference and whether both paths say where they are, at times t."""
    pa, pb = a.pieces(t, t), b.pieces(t, t)
    d = np.linalg.norm(pb.ne_lo - pa.ne_lo, axis=-1)
    ra, rb = pa.radius_m, pb.radius_m
    both = np.maximum.reduce([np.zeros_like(d), d - ra - rb, np.abs(ra - rb) - d])
    dh = np.where((ra > 0) & (rb > 0), both, np.where((ra > 0) | (rb > 0),
                                                        np.abs(d - np.maximum(ra, rb)), d))
    return dh, pb.alt_lo - pa.alt_lo, pa.known & pb.known


@settings(max_examples=300, deadline=None)
@given(_paths(), _paths(), st.floats(-10.0, 40.0), st.floats(0.0, 80.0))
def test_path_encounter_never_misses_what_fine_sampling_finds(
        a: TimedPath, b: TimedPath, t0: float, span: float) -> None:
    e = path_encounter(a, b, t0, t0 + span, STD)
    t = np.concatenate([np.arange(t0, t0 + span, 0.05), [t0 + span],
                        a.times_s, b.times_s])
    t = t[(t >= t0) & (t <= t0 + span)]
    dh, dv, known = _dist_sampled(a, b, t)
    if known.any():
        assert e.dh_cpa_m <= dh[known].min() + 1e-6
    hit = known & (dh < STD.min_horizontal_m - 1e-6) & (np.abs(dv) < STD.min_vertical_m - 1e-6)
    if hit.any():
        assert e.conflict
        assert e.start_s <= t[hit].min() + 1e-6 and e.end_s >= t[hit].max() - 1e-6
    assert path_encounter(b, a, t0, t0 + span, STD).conflict == e.conflict


# --- the planner's penalty: peers' committed plans as moving obstacles ------------------------


def test_plan_penalty_counts_candidates_meeting_a_committed_plan() -> None:
    times = np.arange(0.0, 101.0, 5.0)
    # three candidates flying east at 20 m/s: along y = 0, y = 500, and y = 0 but 30 m higher
    pos = np.zeros((3, times.size, 2))
    pos[:, :, 1] = -1000.0 + 20.0 * times
    pos[1, :, 0] = 500.0
    alt = np.array([[100.0], [100.0], [130.0]])
    # a peer committed to fly north through the origin at 20 m/s, arriving at t = 50
    peer = TimedPath.straight([0.0, 100.0], [[-1000.0, 0.0], [1000.0, 0.0]], 100.0)
    r = plan_separation(times, pos, alt, [peer], STD)
    assert r.conflict_peers.tolist() == [1, 0, 0]
    half = 100.0 / math.sqrt(2.0) / 20.0
    assert r.conflict_s[0] == pytest.approx(2.0 * half)
    assert r.min_margin[0] < 0.0 < r.min_margin[1]
    assert r.min_margin[2] == pytest.approx(0.0)  # exactly the vertical minimum apart
    # a mask that ends candidate 0 before the crossing clears it
    valid = np.ones((3, times.size), dtype=bool)
    valid[0, 9:] = False
    assert plan_separation(times, pos, alt, [peer], STD, valid).conflict_peers[0] == 0


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 4), st.integers(2, 12), _paths(), st.data())
def test_plan_penalty_agrees_with_path_encounter(n_p: int, n_q: int, peer: TimedPath,
                                                  data: st.DataObject) -> None:
    times = np.cumsum([data.draw(st.floats(0.5, 10.0)) for _ in range(n_q)]) - 5.0
    pos = np.array([[[data.draw(_coord) / 4.0, data.draw(_coord) / 4.0] for _ in range(n_q)]
                    for _ in range(n_p)])
    alt = np.array([[data.draw(st.floats(50.0, 150.0))] for _ in range(n_p)])
    r = plan_separation(times, pos, alt, [peer], STD)
    for i in range(n_p):
        own = TimedPath.straight(times, pos[i], alt[i, 0])
        e = path_encounter(own, peer, float(times[0]), float(times[-1]), STD)
        assert bool(r.conflict_peers[i]) == e.conflict
        assert r.conflict_s[i] == pytest.approx(e.conflict_s, abs=1e-6)


# --- the in-flight rule, closed loop -------------------------------------------------------

from ecops.separation import (  # noqa: E402
    AltitudeOffset,
    MonitorConfig,
    ResumeLayer,
    SeparationEvent,
    SeparationMonitor,
)

CLIMB = 3.0  # m/s, what the simulated aircraft climb at and what the monitors assume


@dataclasses.dataclass
class Craft:
    """A simulated aircraft: flies straight (or a route of points, at constant speed), its
    height follows its monitor's commanded height at CLIMB; it publishes its state at 2 Hz
    (until `silent_after`, when its companion dies)."""

    name: str
    sysid: int
    pos: np.ndarray
    vel: np.ndarray
    alt: float
    layer: float
    monitor: SeparationMonitor | None = None
    route: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    silent_after: float = math.inf
    mission: LastMission | None = None
    climb_now: float = 0.0
    actions: list[tuple[float, object]] = dataclasses.field(default_factory=list)
    events: list[SeparationEvent] = dataclasses.field(default_factory=list)

    @property
    def commanded(self) -> float:
        return self.layer if self.monitor is None else self.monitor.commanded_alt_m

    def track(self, t: float) -> PeerTrack:
        return PeerTrack(self.name, self.sysid, t, (float(self.pos[0]), float(self.pos[1])),
                         self.alt, (float(self.vel[0]), float(self.vel[1])), self.climb_now,
                         self.commanded)


def _craft(i: int, pos: tuple[float, float], vel: tuple[float, float], alt: float = 100.0,
           *, monitor: bool = True, lookahead: float = 40.0, floor: float = 0.0,
           ceiling: float = 1000.0, **cfg: object) -> Craft:
    name = f"u{i}"
    mon = None
    if monitor:
        mon = SeparationMonitor(name, i, STD, lookahead, layer_alt_m=alt, floor_m=floor,
                                ceiling_m=ceiling,
                                config=MonitorConfig(climb_mps=CLIMB, **cfg))  # type: ignore
    return Craft(name, i, np.array(pos, float), np.array(vel, float), alt, alt, mon)


def fly(crafts: list[Craft], duration: float, dt: float = 0.1,
        tick: float = 0.5) -> float:
    """Run them; returns the least pair margin max(dh/H, |dv|/V) - 1 seen (>= 0: separated)."""
    worst = math.inf
    per_tick = round(tick / dt)
    for k in range(round(duration / dt) + 1):
        t = k * dt
        if k % per_tick == 0:
            tracks = {c.name: c.track(t) for c in crafts}
            for c in crafts:
                if c.monitor is None:
                    continue
                c.monitor.own_state(tracks[c.name], t)
                for o in crafts:
                    if o is c or t > o.silent_after:
                        continue
                    c.monitor.peer_state(tracks[o.name], t)
                    if o.mission is not None:
                        c.monitor.peer_mission(o.name, o.mission, t)
                if t <= c.silent_after:
                    c.monitor.handle_timer(t)
                c.actions += [(t, a) for a in c.monitor.actions()]
                c.events += c.monitor.drain_events()
        for i, a in enumerate(crafts):
            for b in crafts[i + 1:]:
                dh = float(np.hypot(*(a.pos - b.pos)))
                worst = min(worst, float(STD.margin(dh, a.alt - b.alt)))
        for c in crafts:
            if c.route:
                to = np.array(c.route[0])
                speed = float(np.hypot(*c.vel))
                gap = to - c.pos
                if np.hypot(*gap) <= speed * dt:
                    c.route.pop(0)
                    if c.route:
                        d = np.array(c.route[0]) - to
                        c.vel = d / np.hypot(*d) * speed
                else:
                    c.vel = gap / np.hypot(*gap) * speed
            c.pos = c.pos + c.vel * dt
            step = CLIMB * dt
            d = c.commanded - c.alt
            new = c.commanded if abs(d) <= step else c.alt + math.copysign(step, d)
            c.climb_now = (new - c.alt) / dt
            c.alt = new
    return worst


def _offsets(c: Craft) -> list[tuple[float, float, str]]:
    return [(t, a.offset_m, a.reason) for t, a in c.actions if isinstance(a, AltitudeOffset)]


def test_head_on_the_higher_id_climbs_the_lower_keeps_its_layer() -> None:
    a = _craft(1, (0.0, 0.0), (20.0, 0.0))
    b = _craft(2, (3000.0, 0.0), (-20.0, 0.0))
    worst = fly([a, b], 150.0)
    assert worst >= -1e-9  # never in conflict (exactly 30 m apart vertically at the pass)
    assert a.actions == []
    [(t, off, reason)] = _offsets(b)
    assert off == 30.0 and reason == "priority"
    # predicted when the conflict (from 72.5 s) entered the 40 s window
    assert 32.0 <= t <= 33.0
    kinds_b = [e.kind for e in b.events]
    assert kinds_b[:2] == ["conflict_predicted", "resolution_started"]
    assert [e.data["mover"] for e in a.events if e.kind == "conflict_predicted"] == ["u2"]
    # back on its layer only after returning has been predicted clear for 10 s
    [(t_back, back)] = [(t, x) for t, x in b.actions if isinstance(x, ResumeLayer)]
    assert back.alt_m == 100.0 and back.held_s == pytest.approx(t_back - t)
    assert t_back > 75.0 + 10.0
    assert b.alt == 100.0  # home on its layer at the end
    assert [e.kind for e in b.events][-1] == "resolution_cleared"


def test_mover_descends_when_the_ceiling_allows_no_climb() -> None:
    a = _craft(1, (0.0, 0.0), (20.0, 0.0), ceiling=110.0)
    b = _craft(2, (3000.0, 0.0), (-20.0, 0.0), ceiling=110.0)
    assert fly([a, b], 100.0) >= -1e-9
    assert [o for _, o, _ in _offsets(b)] == [-30.0]


def test_move_checked_against_a_third_aircraft_above() -> None:
    # u3 flies with u2 in formation 30 m above the layer: u2 climbing would meet it
    a = _craft(1, (0.0, 0.0), (20.0, 0.0))
    b = _craft(2, (3000.0, 0.0), (-20.0, 0.0))
    c = _craft(3, (3000.0, 60.0), (-20.0, 0.0), alt=130.0)
    assert fly([a, b, c], 100.0) >= -1e-9
    assert [o for _, o, _ in _offsets(b)] == [-30.0]
    assert _offsets(c) == [] and a.actions == []


def test_thin_layers_the_mover_skips_an_occupied_layer_for_a_free_one() -> None:
    """Layers exactly V apart (60, 90, 120 m, floor 60): u8 forced onto u1's 60 m meets it
    head-on where u2 (90 m) crosses at the same moment. +V would put u8 in u2's layer at the
    crossing and -V is below the floor: it must climb 2V to the free 120 m, its climb through
    90 m done long before u2 gets there; u2 and u1 keep their layers."""
    kw = {"floor": 60.0, "ceiling": 120.0}
    a = _craft(1, (0.0, 0.0), (20.0, 0.0), alt=60.0, **kw)
    b = _craft(8, (3000.0, 0.0), (-20.0, 0.0), alt=60.0, **kw)
    c = _craft(2, (1500.0, 1500.0), (0.0, -20.0), alt=90.0, **kw)
    assert fly([a, b, c], 120.0) >= -1e-9
    assert [o for _, o, _ in _offsets(b)][:1] == [60.0], _offsets(b)
    assert a.actions == [] and c.actions == []


def test_thin_layers_with_no_free_height_two_steps_away_the_mover_looks_farther() -> None:
    """As above, but u3 holds 120 m at the crossing too: +V meets u2, +2V meets u3, the
    floor allows no descent. Choosing among those by the least time in conflict kept u8 at
    60 m (a 5 s head-on conflict is shorter than a 7 s crossing) and nobody moved: they met
    at one height. u8 climbs to the free 150 m instead; no one else moves."""
    kw = {"floor": 60.0, "ceiling": 150.0}
    a = _craft(1, (0.0, 0.0), (20.0, 0.0), alt=60.0, **kw)
    b = _craft(8, (3000.0, 0.0), (-20.0, 0.0), alt=60.0, **kw)
    c = _craft(2, (1500.0, 1500.0), (0.0, -20.0), alt=90.0, **kw)
    d = _craft(3, (1500.0, -1500.0), (0.0, 20.0), alt=120.0, **kw)
    assert fly([a, b, c, d], 140.0) >= -1e-9
    assert _offsets(b) == [(33.0, 90.0, "priority")]
    assert a.actions == [] and c.actions == [] and d.actions == []


def test_silent_peer_is_avoided_on_the_path_its_autopilot_flies() -> None:
    # u2's companion dies at 5 s; its autopilot turns at Current (1000, 0) east for Next, head
    # on into u1, which flies west along north = 1000. Straight-line extrapolation would not
    # see it; the last mission does. u1 is the lower id, but a silent peer cannot move.
    a = _craft(1, (1000.0, 2600.0), (0.0, -20.0))
    b = _craft(2, (0.0, 0.0), (20.0, 0.0), monitor=False)
    b.route = [(1000.0, 0.0), (1000.0, 2000.0), (0.0, 0.0)]
    b.mission = LastMission((1000.0, 0.0), (1000.0, 2000.0), (0.0, 0.0), alt_m=100.0)
    b.silent_after = 5.0
    assert fly([a, b], 120.0) >= -1e-9
    [(_t, off, reason)] = _offsets(a)[:1]
    assert off == -30.0 and reason == "silent_peer"  # the lower one descends first
    silent = [e for e in a.events if e.kind == "peer_silent"]
    assert silent and silent[0].data["mission"] is True and silent[0].t_s <= 8.0


def test_silent_peer_on_its_failsafe_rtl_is_avoided_when_the_failsafe_is_configured() -> None:
    def run(failsafe_after_s: float | None) -> tuple[float, Craft]:
        # u2 flies north for Current (2000, 0); its companion dies at 5 s and its link-loss
        # failsafe turns it for home 5 s later, straight down east = 0 through u1's path
        a = _craft(1, (400.0, -1000.0), (0.0, 20.0), failsafe_after_s=failsafe_after_s)
        b = _craft(2, (1000.0, 0.0), (20.0, 0.0), monitor=False)
        b.route = [(1200.0, 0.0), (0.0, 0.0)]
        b.mission = LastMission((2000.0, 0.0), (2000.0, 1000.0), (0.0, 0.0), alt_m=100.0)
        b.silent_after = 5.0
        return fly([a, b], 70.0), a

    worst, a = run(None)
    assert worst < 0.0  # the mission alone says it flies north: not avoided
    worst, a = run(5.0)
    assert worst >= -1e-9
    assert [(o, r) for _, o, r in _offsets(a)][:1] == [(-30.0, "silent_peer")]


def test_last_resort_the_lower_id_moves_when_the_mover_does_not() -> None:
    a = _craft(1, (0.0, 0.0), (20.0, 0.0))
    b = _craft(2, (3000.0, 0.0), (-20.0, 0.0), monitor=False)  # not running the rule
    assert fly([a, b], 100.0) >= -1e-9
    [(t, off, reason)] = _offsets(a)
    assert (off, reason) == (-30.0, "last_resort")
    assert 72.5 - t <= 20.0 + 0.5  # only once the conflict was within last_resort_s


def test_silent_peer_without_a_mission_is_forgotten_after_a_while() -> None:
    a = _craft(1, (0.0, 0.0), (20.0, 0.0), forget_after_s=10.0)
    b = _craft(2, (0.0, 5000.0), (20.0, 0.0), monitor=False)
    b.silent_after = 1.0
    fly([a, b], 15.0)
    kinds = [e.kind for e in a.events]
    assert kinds == ["peer_silent", "peer_forgotten"]
    assert a.monitor is not None and a.monitor.peers() == ("u2",)


def test_separation_lost_is_reported() -> None:
    a = _craft(1, (0.0, 0.0), (20.0, 0.0))
    b = _craft(2, (50.0, 0.0), (20.0, 0.0), alt=110.0)  # already too close, in formation
    fly([a, b], 2.0)
    lost = [e for e in a.events if e.kind == "separation_lost"]
    assert len(lost) == 1 and lost[0].data["dh_m"] == pytest.approx(50.0)


def test_monitor_is_deterministic_and_periodic() -> None:
    def run() -> list[tuple[float, object]]:
        a = _craft(1, (0.0, 0.0), (20.0, 0.0))
        b = _craft(2, (3000.0, 0.0), (-20.0, 0.0))
        c = _craft(3, (1500.0, -1500.0), (0.0, 20.0))
        fly([a, b, c], 90.0)
        return [x for cr in (a, b, c) for x in cr.actions]

    assert run() == run()
    m = _craft(1, (0.0, 0.0), (20.0, 0.0)).monitor
    assert m is not None and m.next_deadline() is None
    m.own_state(_track("u1", (0.0, 0.0), (20.0, 0.0), t=3.0), 3.0)
    assert m.next_deadline() == 3.0
    m.handle_timer(3.0)
    assert m.next_deadline() == 3.5


# Random encounters of straight-flying aircraft, first predicted a lookahead ahead.

LOOK = 40.0


@st.composite
def _encounter(draw: st.DrawFn, n: int) -> list[Craft]:
    t_c = draw(st.floats(LOOK + 2.0, LOOK + 15.0))
    same_layer = draw(st.booleans())
    crafts = []
    for i in range(n):
        speed = draw(st.floats(12.0, 25.0))
        heading = draw(st.floats(0.0, 2.0 * math.pi))
        vel = (speed * math.cos(heading), speed * math.sin(heading))
        at = (draw(st.floats(-40.0, 40.0)), draw(st.floats(-40.0, 40.0)))
        t_i = t_c + draw(st.floats(-3.0, 3.0))
        start = (at[0] - vel[0] * t_i, at[1] - vel[1] * t_i)
        alt = 100.0 if same_layer else 100.0 + draw(st.floats(-20.0, 20.0))
        crafts.append(_craft(i + 1, start, vel, alt, lookahead=LOOK))
    # the conflicts are first predicted (at least) a lookahead ahead: none within it at t = 0
    for i, a in enumerate(crafts):
        for b in crafts[i + 1:]:
            r = closest_approach(a.track(0.0), [b.track(0.0)], 0.0, LOOK + 0.5, STD)
            assume(not bool(r.conflict[0]))
    return crafts


def _predicted_conflict(crafts: list[Craft], horizon: float) -> bool:
    return any(
        bool(closest_approach(a.track(0.0), [b.track(0.0)], 0.0, horizon, STD).conflict[0])
        for i, a in enumerate(crafts) for b in crafts[i + 1:])


@settings(max_examples=25, deadline=None)
@given(_encounter(2))
@pytest.mark.heavy
def test_pairs_in_predicted_conflict_stay_separated_and_agree_on_the_mover(
        crafts: list[Craft]) -> None:
    conflict = _predicted_conflict(crafts, LOOK + 60.0)
    worst = fly(crafts, LOOK + 60.0)
    assert worst >= -1e-6
    a, b = crafts
    assert _offsets(a) == []  # the lower id never moves
    if conflict:
        assert [r for _, _, r in _offsets(b)][:1] == ["priority"]
    for c in crafts:
        movers = {e.data["mover"] for e in c.events if e.kind == "conflict_predicted"}
        assert movers <= {"u2"}


@settings(max_examples=12, deadline=None)
@given(_encounter(3))
@pytest.mark.heavy
def test_triples_in_predicted_conflict_stay_separated(crafts: list[Craft]) -> None:
    worst = fly(crafts, LOOK + 60.0)
    assert worst >= -1e-6
    assert _offsets(crafts[0]) == []  # the lowest id keeps its layer
