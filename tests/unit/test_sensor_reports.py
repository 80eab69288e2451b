"""Sensor reports of moving targets: the truth model (`ecops.truth`, `target_turn` events), the
re-anchored prediction (`Target.observed`), the wire decoder (`companion.sensor`) and the
planner update (`PlannerValuer.report_target`)."""

from __future__ import annotations

import contextlib
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.planning import make_planner
from companion.sensor import SensorError, decode_report
from ecops.planner import VehicleState
from ecops.scenario import ScenarioError, parse_scenario
from ecops.truth import true_positions, true_state
from tests.unit.fuzz_strategies import FUZZ_EXAMPLES

BASE = """
name = "sensor-unit"
time_limit_s = 400
visit_radius_m = 50
[home]
lat = 37.7405
lon = -92.1402
alt_m = 0.0
[field]
polygon = [[37.730, -92.160], [37.730, -92.120], [37.770, -92.120], [37.770, -92.160]]
[[vehicles]]
id = "uav1"
start = { lat = 37.7420, lon = -92.1402, alt_m = 100.0 }
cruise_speed_mps = 18.0
min_turn_radius_m = 60.0
endurance_s = 3600.0
[[targets]]
id = "t1"
lat = 37.7550
lon = -92.1350
reward = 100.0
velocity_mps = [0.0, -4.0]
"""

TURN = """
[[events]]
at_s = 20.0
kind = "target_turn"
target = "t1"
velocity_mps = [-4.0, 0.0]
"""


def test_truth_follows_the_prediction_until_the_turn_and_the_new_velocity_after() -> None:
    m = parse_scenario(BASE + TURN)
    t1 = m.target("t1")
    p = true_positions(m, t1, [0.0, 20.0, 120.0])
    assert p[0] == pytest.approx(t1.position_at(0.0))
    assert p[1] == pytest.approx(t1.position_at(20.0))
    at20 = np.asarray(t1.position_at(20.0))
    assert p[2] == pytest.approx(at20 + np.array([-400.0, 0.0]))
    pos, vel = true_state(m, t1, 120.0)
    assert pos == pytest.approx(tuple(p[2])) and vel == (-4.0, 0.0)
    assert true_state(m, t1, 10.0)[1] == (0.0, -4.0)
    # Without a turn the truth is the prediction.
    plain = parse_scenario(BASE)
    assert true_positions(plain, plain.target("t1"), [77.0])[0] == pytest.approx(
        plain.target("t1").position_at(77.0))


@pytest.mark.parametrize(("extra", "key", "problem"), [
    ("kind = 'target_turn'\nvelocity_mps = [1.0, 0.0]", "events[0].target", "needs `target`"),
    ("kind = 'target_turn'\ntarget = 't1'", "events[0].velocity_mps", "needs `velocity_mps`"),
    ("kind = 'target_turn'\ntarget = 't9'\nvelocity_mps = [1.0, 0.0]", "events[0].target",
     "no target has this id"),
    ("kind = 'target_turn'\ntarget = 't1'\nvelocity_mps = [1.0]", "events[0].velocity_mps",
     "expected 2 numbers"),
    ("kind = 'target_turn'\ntarget = 't1'\nvelocity_mps = [1.0, 0.0]\nvehicle = 'uav1'",
     "events[0].vehicle", "unknown key"),
])
def test_a_bad_target_turn_is_refused_naming_the_key(extra: str, key: str, problem: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(BASE + f"[[events]]\nat_s = 5.0\n{extra}\n")
    assert key in str(exc.value) and problem in str(exc.value)
    assert "\n" not in str(exc.value)


@given(t=st.floats(0.0, 1000.0), n=st.floats(-3000, 3000), e=st.floats(-3000, 3000),
       vn=st.floats(-30, 30), ve=st.floats(-30, 30))
@settings(max_examples=50, deadline=None)
def test_observed_puts_the_prediction_through_the_report(t: float, n: float, e: float,
                                                          vn: float, ve: float) -> None:
    m = parse_scenario(BASE)
    t1 = m.target("t1")
    o = t1.observed(t, (n, e), (vn, ve), m.frame)
    assert o.position_at(t) == pytest.approx((n, e), abs=1e-6)
    assert o.velocity_mps == (vn, ve)
    assert (o.id, o.reward, o.window_s, o.appears_at_s) == (t1.id, t1.reward, t1.window_s,
                                                          t1.appears_at_s)
    back = m.frame.to_local(o.position.lat, o.position.lon)
    assert back == pytest.approx(o.position_ne, abs=1e-3)


def _report(**kw: object) -> bytes:
    body: dict[str, object] = {"t": 12.0, "target": "t1", "lat": 37.75, "lon": -92.14,
                               "velocity_mps": [1.0, -2.0], "reward": 100.0}
    body.update(kw)
    return json.dumps({k: v for k, v in body.items() if v is not None}).encode()


def test_decode_accepts_a_report_and_ignores_extra_keys() -> None:
    r = decode_report(_report(), "t1")
    assert (r.t_s, r.target, r.lat, r.lon, r.velocity_mps) == (12.0, "t1", 37.75, -92.14,
                                                               (1.0, -2.0))
    assert decode_report(_report(velocity_mps=None, t=3)).velocity_mps == (0.0, 0.0)


@pytest.mark.parametrize("payload", [
    b"", b"not json", b"[]", b"{}", _report(t="soon"), _report(lat=91.0), _report(lon=-181.0),
    _report(t=-1.0), _report(velocity_mps=[1.0]), _report(velocity_mps=[2e3, 0.0]),
    _report(target=""), _report(target=7), _report(lat=None), b'{"t": 1e999, "target": "t1", '
    b'"lat": 0, "lon": 0}', b"{" + b" " * 5000 + b"}",
])
def test_decode_rejects_malformed_reports(payload: bytes) -> None:
    with pytest.raises(SensorError):
        decode_report(payload, "t1")


def test_decode_rejects_a_body_naming_another_target_than_its_key() -> None:
    with pytest.raises(SensorError, match="names target"):
        decode_report(_report(target="t2"), "t1")


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_decode_raises_only_sensor_error(payload: bytes) -> None:
    with contextlib.suppress(SensorError):
        decode_report(payload, "t1")


def test_a_report_moves_the_planned_visit_to_the_reported_track() -> None:
    m = parse_scenario(BASE)
    v = make_planner(m, "uav1", 5)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.set_tasks(frozenset({"t1"}))
    v.planner.step(10)
    t1 = m.target("t1")
    # The target is really going south, not west: seen at t = 30 s where it was at t = 0.
    seen = t1.position_ne
    assert v.report_target("t1", 30.0, seen, (-4.0, 0.0)) == "updated"
    assert v.report_target("t1", 29.0, seen, (0.0, 0.0)) == "stale"
    assert v.report_target("t9", 31.0, seen, (0.0, 0.0)) == "unknown"
    v.planner.step(10)
    plan = v.planner.best()
    tv = plan.visit_times_s["t1"]
    truth = (seen[0] - 4.0 * (tv - 30.0), seen[1])
    at = plan.position_at(tv)
    assert math.dist(at, truth) <= m.visit_radius_m + 1.0
    assert math.dist(truth, t1.position_at(tv)) > 3 * m.visit_radius_m  # the old guess is off
    # The market's spec (the scenario's prediction) does not undo the report.
    v.update_target(t1)
    assert v.planner.known_target("t1").position_at(30.0) == pytest.approx(seen)


def test_a_report_takes_a_committed_target_back_when_it_moved() -> None:
    m = parse_scenario(BASE)
    v = make_planner(m, "uav1", 6)
    v.reroot(VehicleState(150.0, 0.0, 0.0, 0.0, 1.0))
    v.set_tasks(frozenset({"t1"}))
    v.planner.step(20)
    visit = v.planner.best().visit_times_s["t1"]
    v.reroot(v.planner.best().state_at(visit + 5.0))
    assert "t1" in v.committed and "t1" not in v.planner.tasks
    t1 = m.target("t1")
    v.report_target("t1", 1.0, t1.position_at(1.0), t1.velocity_mps)  # as predicted
    assert "t1" in v.committed
    v.report_target("t1", 2.0, t1.position_at(2.0), (-4.0, 0.0))  # turned: far off by then
    assert "t1" not in v.committed and "t1" in v.planner.tasks


_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                 max_size=4),
    max_leaves=12)
_field = st.sampled_from(["t", "target", "lat", "lon", "velocity_mps", "id", "reward"])


@given(st.dictionaries(_field, _json | st.floats(-1e9, 1e9), max_size=7),
       st.sampled_from(["t1", "t2", None]))
@settings(max_examples=3 * FUZZ_EXAMPLES, deadline=None)
def test_structured_junk_is_refused_or_gives_a_sane_report(body: dict[str, object],
                                                           key: str | None) -> None:
    """Well-formed JSON with random fields: either SensorError, or a report whose numbers are
    finite and in range and whose target is the key's."""
    try:
        r = decode_report(json.dumps(body).encode(), key)
    except SensorError:
        return
    assert all(math.isfinite(x) for x in (r.t_s, r.lat, r.lon, *r.velocity_mps))
    assert -90 <= r.lat <= 90 and -180 <= r.lon <= 180 and r.t_s >= 0
    assert key is None or r.target == key


def test_a_deep_report_is_refused_not_raised() -> None:
    # An unknown key's value is skipped by msgspec, recursively: 1 000 levels (2 kB) were a
    # RecursionError out of `decode_report`, in the daemon's zenoh pump (which it would end).
    for n in (1_000, 2_000):
        with pytest.raises(SensorError):
            decode_report(b'{"x": ' + b"[" * n + b"]" * n + b"}")
