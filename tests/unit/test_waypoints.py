"""Waypoint generation (SPEC 2.2): discretisation, Current/Next choice, 4-item missions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Polygon

from bench.planner.missions import box, make_mission
from ecops.geo import GeoPoint, LocalFrame
from ecops.mission import Mission
from ecops.waypoints import (
    ItemKind,
    KeepOut,
    RanOutWatch,
    Trajectory,
    WaypointGenerator,
    WaypointParams,
    discretise,
    field_size_m,
    first_ahead,
    four_item_mission,
    waypoint_spacing_s,
)

HOME = GeoPoint(37.7405, -92.1402, 0.0)
FRAME = LocalFrame(HOME)
FIELD = [(-500.0, -1000.0), (-500.0, 1500.0), (1500.0, 1500.0), (1500.0, -1000.0)]
SPEED = 18.0


def route(points: list[tuple[float, float]], t0: float = 0.0, speed: float = SPEED) -> Trajectory:
    """A polyline flown at constant speed, sampled densely (like a planner's path)."""
    pts = np.asarray(points, float)
    legs = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(legs)])
    dense_s = np.linspace(0.0, s[-1], max(2, int(s[-1] / 5.0)))
    ne = np.stack([np.interp(dense_s, s, pts[:, 0]), np.interp(dense_s, s, pts[:, 1])], axis=1)
    return Trajectory.of(t0 + dense_s / speed, ne)


def params(**kw: float) -> WaypointParams:
    base = dict(field_size_m=field_size_m(FIELD), cruise_speed_mps=SPEED, altitude_m=100.0)
    base.update(kw)
    return WaypointParams(**base)  # type: ignore[arg-type]


def test_trajectory_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory.of([0.0, 0.0], [[0, 0], [1, 1]])
    with pytest.raises(ValueError, match="N >= 1"):
        Trajectory.of([0.0, 1.0], [[0, 0]])
    with pytest.raises(ValueError, match="finite"):
        Trajectory.of([0.0, 1.0], [[0, 0], [np.nan, 1]])


def test_spacing_is_normalised_by_field_size() -> None:
    size = field_size_m(FIELD)
    assert size == pytest.approx(np.hypot(2000.0, 2500.0))
    dt = waypoint_spacing_s(size, 24, SPEED)
    assert dt * SPEED * 24 == pytest.approx(size)


@settings(max_examples=60, deadline=None)
@given(
    spacing=st.floats(0.5, 40.0),
    epoch=st.floats(-50.0, 50.0),
    n=st.integers(2, 30),
    seed=st.integers(0, 2**31),
)
def test_discretise_is_even_in_time_and_on_the_path(
    spacing: float, epoch: float, n: int, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.5, 20.0, n))
    traj = Trajectory.of(times, rng.uniform(-2000, 2000, (n, 2)))
    wp = discretise(traj, spacing, epoch_s=epoch)
    assert wp.times_s[0] == pytest.approx(traj.start_s)
    assert wp.times_s[-1] == traj.end_s
    np.testing.assert_allclose(wp.ne[-1], traj.ne[-1])
    steps = np.diff(wp.times_s)
    assert np.all(steps <= spacing + 1e-6)
    # interior samples sit on the grid epoch + k * spacing
    k = (wp.times_s[1:-1] - epoch) / spacing
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    np.testing.assert_allclose(wp.ne, traj.position_at(wp.times_s))


def test_discretise_grid_is_stable_between_recommits() -> None:
    traj = route([(0, 0), (1000, 0), (1000, 1000)])
    a = discretise(traj, 7.0, epoch_s=0.0, from_s=0.0)
    b = discretise(traj, 7.0, epoch_s=0.0, from_s=30.0)
    common = np.intersect1d(a.times_s[:-1], b.times_s[1:-1])
    assert common.size > 5
    assert b.times_s[0] <= 30.0 < b.times_s[1]


@settings(max_examples=80, deadline=None)
@given(s=st.floats(0.0, 1990.0), offset=st.floats(-100.0, 100.0), near=st.floats(0.0, 120.0))
def test_first_ahead_is_ahead_on_a_straight_path(s: float, offset: float, near: float) -> None:
    wp = np.stack([np.linspace(0, 2000, 21), np.zeros(21)], axis=1)  # every 100 m north
    i = first_ahead(wp, (s, offset), near_m=near, window=None)
    assert wp[i, 0] > s or i == 20
    assert i == 20 or np.hypot(wp[i, 0] - s, offset) > near
    # it is the *first* such waypoint
    if i > 0 and wp[i - 1, 0] > s:
        assert np.hypot(wp[i - 1, 0] - s, offset) <= near


def test_first_ahead_never_goes_back_and_never_passes_home() -> None:
    wp = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]])
    assert first_ahead(wp, (50.0, 0.0), from_index=2) == 2
    assert first_ahead(wp, (5000.0, 0.0)) == 3
    assert first_ahead(wp[:1], (10.0, 10.0)) == 0


def test_first_ahead_on_a_path_that_comes_back() -> None:
    # out 1 km north and back on a parallel track 200 m east: going out, Current is outbound
    wp = np.array([[0, 0], [500, 0], [1000, 0], [1000, 200], [500, 200], [0, 200]], float)
    assert first_ahead(wp, (400.0, 20.0)) == 1
    assert first_ahead(wp, (400.0, 180.0), from_index=3) == 5


def test_four_item_mission_is_home_current_next_home() -> None:
    m = four_item_mission(FRAME, HOME, (500.0, 0.0), (800.0, 100.0), alt_m=120.0,
                          acceptance_radius_m=25.0, current_index=3, now_s=12.0)
    assert len(m.items) == 4
    for item in (m.home, m.final_home):
        assert (item.lat, item.lon) == (HOME.lat, HOME.lon)
    assert m.final_home.kind is ItemKind.LOITER and m.home.kind is ItemKind.WAYPOINT
    assert all(i.alt_m == 120.0 and i.acceptance_radius_m == 25.0 for i in m.items)
    np.testing.assert_allclose(FRAME.to_local(m.current.lat, m.current.lon), (500.0, 0.0),
                               atol=1e-6)
    assert m.same_route(m) and not m.same_route(None)
    other = four_item_mission(FRAME, HOME, (500.0, 0.0), (900.0, 100.0), alt_m=120.0,
                              acceptance_radius_m=25.0)
    assert not m.same_route(other)


def fly(gen: WaypointGenerator, plan: Trajectory, seconds: int,
        evolve: dict[int, Trajectory] | None = None, t0: int = 0) -> list[tuple[int, object]]:
    """Fly the vehicle exactly along `plan`'s positions, ticking the generator at 1 Hz."""
    out = []
    for t in range(t0, t0 + seconds):
        ev = (evolve or {}).get(t)
        o = gen.tick(float(t), plan.position_at(float(t)), ev)
        out.append((t, o))
    return out


def test_generator_counter_recommit_and_missions() -> None:
    plan = route([(0, 0), (1200, 0), (1200, 1200), (0, 0)])
    gen = WaypointGenerator(params(), FRAME, HOME)
    assert gen.tick(0.0, (0.0, 0.0)).upload is None  # nothing planned yet
    assert not gen.active
    out = fly(gen, plan, 200, evolve={0: plan})
    recommits = [t for t, o in out if o.recommitted]  # type: ignore[attr-defined]
    assert recommits[0] == 0
    assert np.all(np.diff(recommits) == 41)  # counter 0..39 then >= 40: every 41 ticks
    uploads = [o.upload for _, o in out if o.upload is not None]  # type: ignore[attr-defined]
    assert len(uploads) > 5
    indices = []
    for m in uploads:
        assert len(m.items) == 4
        assert (m.items[0].lat, m.items[0].lon) == (HOME.lat, HOME.lon)
        assert (m.items[3].lat, m.items[3].lon) == (HOME.lat, HOME.lon)
        indices.append(m.current_index)
    # between re-commits Current only moves forward
    # and Current is ahead of the vehicle when it is sent
    for t, o in out:
        m = o.upload  # type: ignore[attr-defined]
        if m is None:
            continue
        assert gen.waypoints is not None
        cur = FRAME.to_local(m.current.lat, m.current.lon)
        pos = plan.position_at(float(t))
        ahead_t = plan.times_s[np.argmin(np.hypot(*(plan.ne - cur).T))]
        assert ahead_t >= t - 1.0 or np.hypot(*(cur - pos)) < 1.0


def test_evolving_path_is_appended_beyond_the_commit_point() -> None:
    plan = route([(0, 0), (1500, 0), (0, 0)])
    gen = WaypointGenerator(params(commit_horizon_s=30.0), FRAME, HOME)
    fly(gen, plan, 41, evolve={0: plan})
    cp = gen.commit_point()
    assert cp is not None and cp.t_s == pytest.approx(30.0)
    assert cp.heading_rad == pytest.approx(0.0, abs=1e-6)  # flying north
    # the planner found a detour east beyond the commit point
    start = np.asarray(cp.ne)
    detour = route([tuple(start), (1000, 600), (1500, 0), (0, 0)], t0=cp.t_s)
    o = gen.tick(41.0, plan.position_at(41.0), detour)
    assert o.recommitted and not o.rejected_evolving and o.display is not None
    assert float(np.max(o.display.ne[:, 1])) > 500.0
    cp2 = gen.commit_point()
    assert cp2 is not None and cp2.t_s == pytest.approx(71.0)
    # the committed part did not change: it still runs due north to the old commit point
    assert gen.committed is not None
    early = gen.committed.times_s <= 30.0
    assert np.allclose(gen.committed.ne[early, 1], 0.0, atol=1e-6)


def test_evolving_path_not_starting_at_commit_point_is_rejected() -> None:
    plan = route([(0, 0), (1500, 0), (0, 0)])
    gen = WaypointGenerator(params(), FRAME, HOME)
    fly(gen, plan, 41, evolve={0: plan})
    before = gen.total
    elsewhere = route([(-400, 900), (0, 0)], t0=30.0)
    o = gen.tick(41.0, plan.position_at(41.0), elsewhere)
    assert o.recommitted and o.rejected_evolving
    assert gen.total is not None and before is not None
    assert gen.total.end_s == pytest.approx(before.end_s)


def test_rejoin_after_dropout_starts_from_where_the_vehicle_is() -> None:
    plan = route([(0, 0), (2000, 0), (2000, 1000), (0, 0)])
    gen = WaypointGenerator(params(), FRAME, HOME)
    fly(gen, plan, 60, evolve={0: plan})
    # during a dropout the vehicle turned for home; it is now 300 m back along the outbound leg
    m = gen.rejoin(80.0, (700.0, -30.0))
    assert m is not None and gen.waypoints is not None
    cur = FRAME.to_local(m.current.lat, m.current.lon)
    assert cur[0] > 700.0 + gen.params.near_waypoint_m - 1e-6 or cur[0] > 700.0
    assert abs(cur[1]) < 1.0  # on the commanded path, not a shortcut
    assert len(m.items) == 4


def test_rejoin_does_not_cut_across_a_no_fly_area() -> None:
    # the path runs north past a no-fly area on its east side; in a dropout the vehicle
    # drifted south-east, below the area: straight to the waypoint ahead would cross it
    plan = route([(0, -60), (1400, -60), (1400, -400), (0, -60)])
    mission = make_mission(field_ne=FIELD, no_fly_zones=[box("o1", 300.0, 0.0, 700.0, 400.0)])
    keep = KeepOut.of_mission(mission, 20.0)
    gen = WaypointGenerator(params(), FRAME, HOME, keep)
    fly(gen, plan, 20, evolve={0: plan})
    pos = np.array([250.0, 150.0])
    plain = WaypointGenerator(params(), FRAME, HOME)
    fly(plain, plan, 20, evolve={0: plan})
    m0 = plain.rejoin(30.0, pos)
    assert m0 is not None
    cur0 = FRAME.to_local(m0.current.lat, m0.current.lon)
    assert keep.bad_legs(np.stack([pos, cur0])).any()  # the case under test
    m = gen.rejoin(30.0, pos)
    assert m is not None
    cur = FRAME.to_local(m.current.lat, m.current.lon)
    assert not keep.bad_legs(np.stack([pos, cur])).any()
    assert abs(cur[1] + 60.0) < 1.0  # a waypoint of the commanded path


def test_generator_is_deterministic() -> None:
    plan = route([(0, 0), (1200, 300), (0, 0)])
    runs = []
    for _ in range(2):
        gen = WaypointGenerator(params(), FRAME, HOME)
        out = fly(gen, plan, 100, evolve={0: plan})
        runs.append([o.upload for _, o in out])  # type: ignore[attr-defined]
    assert runs[0] == runs[1]


def test_end_of_plan_current_and_next_are_home() -> None:
    plan = route([(0, 0), (600, 0), (0, 0)])
    gen = WaypointGenerator(params(), FRAME, HOME)
    fly(gen, plan, int(plan.end_s) + 5, evolve={0: plan})
    m = gen.rejoin(plan.end_s + 5, (0.0, 0.0))
    assert m is not None
    for item in (m.current, m.next):
        assert item.lat == pytest.approx(HOME.lat) and item.lon == pytest.approx(HOME.lon)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), n_points=st.integers(2, 6),
       replan_every=st.integers(5, 60), wobble_m=st.floats(0.0, 60.0))
def test_every_upload_is_home_current_next_home(seed: int, n_points: int, replan_every: int,
                                                wobble_m: float) -> None:
    """Random routes, random replans, a vehicle that wanders off the line: the contract holds."""
    rng = np.random.default_rng(seed)
    pts = [(0.0, 0.0), *map(tuple, rng.uniform(-400, 1400, (n_points, 2))), (0.0, 0.0)]
    plan = route(pts)  # type: ignore[arg-type]
    gen = WaypointGenerator(params(), FRAME, HOME)
    last_commit = -np.inf
    for t in range(int(plan.end_s) + 10):
        pos = plan.position_at(float(t)) + rng.normal(0.0, wobble_m + 1e-9, 2)
        evolving = None
        cp = gen.commit_point()
        if t == 0:
            evolving = plan
        elif cp is not None and t % replan_every == 0:
            via = rng.uniform(-400, 1400, 2)
            evolving = route([cp.ne, tuple(via), (0.0, 0.0)], t0=cp.t_s)  # type: ignore[list-item]
        o = gen.tick(float(t), pos, evolving)
        if o.upload is not None:
            items = o.upload.items
            assert len(items) == 4
            assert (items[0].lat, items[0].lon) == (HOME.lat, HOME.lon)
            assert (items[3].lat, items[3].lon) == (HOME.lat, HOME.lon)
            assert items[3].kind is ItemKind.LOITER
        cp = gen.commit_point()
        if cp is not None:
            # the committed part only grows forward (in plan time: re-timing moves it all)
            assert cp.t_s - gen.time_shift_s >= last_commit - 1e-6
            last_commit = cp.t_s - gen.time_shift_s


def test_target_visits_become_waypoints() -> None:
    # a target at the corner (1000, 0): evenly spaced samples alone would cut the corner
    plan = route([(0, 0), (1000, 0), (1000, 1000)])
    visit = 1000.0 / SPEED
    marked = Trajectory.of(plan.times_s, plan.ne, (visit,))
    wp = discretise(marked, 7.0, epoch_s=0.0)
    assert visit in wp.times_s.tolist()
    assert np.min(np.hypot(*(wp.ne - (1000.0, 0.0)).T)) < 5.0  # the route is sampled every 5 m
    gaps = np.diff(wp.times_s)
    assert np.all(gaps > 0.25 * 7.0 - 1e-9) or gaps[-1] < 7.0  # no stub legs but the last
    # marks survive clipping and joining
    clipped = marked.clipped(10.0, 80.0)
    assert clipped.marks_s == (visit,)
    assert marked.clipped(0.0, 20.0).then(marked).marks_s == (visit,)


@pytest.mark.parametrize("span_s", [0.0, 6.0])
def test_the_committed_part_never_ends_between_a_visit_and_its_mark(span_s: float) -> None:
    """The planner counts a target visited when its path first comes within the visit radius;
    the target's waypoint (the mark) is at the closest approach, up to 2 radii later. A commit
    point in between: the re-rooted planner drops the task as done by the committed part, the
    mark is in the evolving part, and the next evolving path (which no longer visits the
    target) replaced it, so the target's waypoint vanished at the next re-commit."""
    plan = route([(0, 0), (1500, 0), (0, 0)])
    target = (775.0, 0.0)  # its mark at 43 s; the planner's visit at 40.3 s (50 m before)
    mark_s = 775.0 / SPEED
    marked = Trajectory.of(plan.times_s, plan.ne, (mark_s,), (target,))
    gen = WaypointGenerator(params(commit_horizon_s=40.0, visit_span_s=span_s), FRAME, HOME)
    fly(gen, plan, 41, evolve={0: marked})
    assert gen.committed is not None
    kept = span_s > 0.0  # (without the span: what happened)
    assert gen.committed.end_s == pytest.approx(mark_s if kept else 40.0)
    assert gen.committed.marks_s == ((mark_s,) if kept else ())
    cp = gen.commit_point()
    assert cp is not None
    # the planner, re-rooted at the commit point, no longer plans the target: no mark
    rest = plan.clipped(cp.t_s, plan.end_s)
    o = gen.tick(41.0, plan.position_at(41.0), rest)
    assert o.recommitted and not o.rejected_evolving and gen.waypoints is not None
    assert (mark_s in gen.waypoints.marks_s) == kept
    assert (float(np.min(np.hypot(*(gen.waypoints.ne - target).T))) < 1e-6) == kept


def test_a_recommit_does_not_skip_a_target_the_vehicle_never_reached() -> None:
    """Held up off its path (an upload kept failing and the aircraft flew its old mission's
    Next, then turned for Home), the vehicle is on the path's way back at the re-commit, 236 m
    short of its target: Current is found by where it is, and was a waypoint beyond the
    target. It stays the target's waypoint until the vehicle has been near it."""
    target = (800.0, 700.0)
    plan = route([(800, -400), target, (0, 0)])
    mark_s = 1100.0 / SPEED
    marked = Trajectory.of(plan.times_s, plan.ne, (mark_s,), (target,))
    gen = WaypointGenerator(params(recommit_ticks=60), FRAME, HOME)
    fly(gen, plan, 58, evolve={0: marked})
    assert gen.waypoints is not None
    assert float(np.hypot(*(gen.waypoints.ne[gen.current_index] - target))) < 1.0
    for t, where in ((58, (765.0, 620.0)), (59, (730.0, 590.0)), (60, (690.0, 560.0))):
        assert not gen.tick(float(t), where).recommitted  # it turned away short of it
    o = gen.tick(61.0, (635.0, 535.0), None)  # on the path's way back, past the target
    assert o.recommitted and gen.waypoints is not None
    cur = gen.waypoints.ne[gen.current_index]
    assert float(np.hypot(*(cur - target))) < 1.0, cur  # (the same route: nothing re-sent)
    # ...and once it has been there, on to the next
    o = gen.tick(62.0, (790.0, 690.0), None)
    assert o.upload is not None
    cur = FRAME.to_local(o.upload.current.lat, o.upload.current.lon)
    assert float(np.hypot(*(cur - target))) > 1.0, cur


def test_a_target_passed_between_two_late_ticks_is_not_flown_again() -> None:
    """On a busy CPU a 1 Hz tick can come seconds late: the vehicle flew through the target's
    waypoint and is now more than twice the acceptance radius beyond it."""
    target = (1000.0, 0.0)
    plan = route([(0, 0), target, (1000, 1000), (0, 0)])
    mark_s = 1000.0 / SPEED
    marked = Trajectory.of(plan.times_s, plan.ne, (mark_s,), (target,))
    gen = WaypointGenerator(params(), FRAME, HOME)
    fly(gen, marked, int(mark_s), evolve={0: marked})  # the last tick 28 m short of it
    assert gen.waypoints is not None
    t = mark_s + 4.0  # the next tick 4.4 s late: 72 m past it, round the corner
    o = gen.tick(t, plan.position_at(t))
    assert o.upload is not None
    cur = FRAME.to_local(o.upload.current.lat, o.upload.current.lon)
    assert float(cur[1]) > 1.0, cur  # on the leg east, not back to the corner


@pytest.mark.parametrize("recommit", [False, True])
def test_a_visited_target_is_passed_however_wide_the_ticks_saw_it(recommit: bool) -> None:
    """The aircraft passed its target within the visit radius (the daemon's 10 Hz track saw
    it), but the straight stretch between two 1 Hz positions (the second 27 s late) stayed
    62 m off. Current must not stay at that target's waypoint: the same route is never sent
    again, and the aircraft, its mission flown, circled home for 500 s with three targets
    unflown."""
    target = (1000.0, 0.0)
    plan = route([(0, 0), target, (1000, 1000), (0, 0)])
    mark_s = 1000.0 / SPEED
    marked = Trajectory.of(plan.times_s, plan.ne, (mark_s,), (target,))
    gen = WaypointGenerator(params(recommit_ticks=1000, visit_radius_m=50.0), FRAME, HOME)
    fly(gen, marked, 53, evolve={0: marked})  # 64 m short of it
    assert gen.waypoints is not None
    assert float(np.hypot(*(gen.waypoints.ne[gen.current_index] - target))) < 1.0
    gen.note_visit(target)
    if recommit:
        gen.counter = gen.params.recommit_ticks  # the next tick re-commits
    o = gen.tick(80.0, (1040.0, 440.0), None)  # the chord from (936, 0) 62 m off it
    assert o.upload is not None
    cur = FRAME.to_local(o.upload.current.lat, o.upload.current.lon)
    assert float(np.hypot(*(cur - target))) > 100.0, cur  # on, not back to the target


class Aircraft:
    """A fixed wing flying the uploaded 4-item missions the way the autopilots do: constant
    speed, turn rate limited by the minimum turn radius, on to the next item once within the
    acceptance radius (so it turns in early and cuts every corner)."""

    def __init__(self, ne: tuple[float, float], heading_rad: float, radius_m: float = 60.0,
                 accept_m: float = 30.0) -> None:
        self.ne = np.asarray(ne, float)
        self.heading = heading_rad
        self.radius = radius_m
        self.accept = accept_m
        self.items: list[np.ndarray] = []
        self.seq = 1
        self.track = [self.ne.copy()]

    def upload(self, m: object) -> None:
        self.items = [FRAME.to_local(i.lat, i.lon) for i in m.items]  # type: ignore[attr-defined]
        self.seq = 1

    def fly(self, seconds: float, dt: float = 0.1) -> None:
        for _ in range(round(seconds / dt)):
            if self.items:
                goal = self.items[self.seq]
                if np.hypot(*(goal - self.ne)) < self.accept and self.seq < 3:
                    self.seq += 1
                    goal = self.items[self.seq]
                want = np.arctan2(goal[1] - self.ne[1], goal[0] - self.ne[0])
                err = (want - self.heading + np.pi) % (2 * np.pi) - np.pi
                self.heading += float(np.clip(err, -SPEED / self.radius * dt,
                                              SPEED / self.radius * dt))
            self.ne = self.ne + SPEED * dt * np.array([np.cos(self.heading),
                                                       np.sin(self.heading)])
            self.track.append(self.ne.copy())

    def closest_m(self, p: tuple[float, float]) -> float:
        return float(np.min(np.hypot(*(np.asarray(self.track) - p).T)))


def _fly_plan(plan: Trajectory, seconds: int, tick_every_s: int = 1) -> Aircraft:
    gen = WaypointGenerator(params(), FRAME, HOME)
    ac = Aircraft(tuple(plan.ne[0]), 0.0)  # type: ignore[arg-type]
    for t in range(0, seconds, tick_every_s):
        o = gen.tick(float(t), ac.ne, plan if t == 0 else None)
        if o.upload is not None:
            ac.upload(o.upload)
        ac.fly(tick_every_s)
    return ac


def test_a_target_at_the_edge_of_the_visit_radius_is_flown_over() -> None:
    """The Fig. 13 t3 miss, deterministically. The planner counts a target visited when its
    path comes within the visit radius (50 m), and evolution drives paths to graze it; the mark
    waypoint on such a path is 48 m from the target, and an aircraft that turns in 30 m early
    at a corner passes outside 50 m. The mark's waypoint must be the target."""
    corner = (1000.0, 0.0)
    target = (1000.0 + 34.0, -34.0)  # 48 m outside the corner
    plan = route([(0, 0), corner, (1000, 1000), (0, 0)])
    visit = 1000.0 / SPEED
    grazing = Trajectory.of(plan.times_s, plan.ne, (visit,))  # mark at the path (old)
    assert float(np.min(np.hypot(*(plan.ne - target).T))) < 50.0  # the plan "visits" it
    assert _fly_plan(grazing, 120).closest_m(target) > 50.0  # ...and the aircraft misses it
    over = Trajectory.of(plan.times_s, plan.ne, (visit,), (target,))
    assert _fly_plan(over, 120).closest_m(target) < 25.0
    # the position survives clipping, joining and shifting
    moved = over.clipped(10.0, 150.0).shifted(5.0)
    assert moved.mark_ne == (target,)
    assert over.clipped(0.0, 20.0).then(over).mark_ne == (target,)
    wp = discretise(moved, 10.0, epoch_s=0.0)
    assert np.hypot(*(wp.position_at(visit + 5.0) - target)) < 1e-6


def test_recommit_counts_time_not_ticks() -> None:
    """On a busy CPU the 1 Hz behaviour runs late and skips ticks. The counter counts seconds
    (sim), so the committed part is renewed every 40 s all the same; counting calls, a tick
    every 5 s re-committed after 200 s, long after the 30 s committed part had been flown."""
    plan = route([(0, 0), (3000, 0), (3000, 1500), (0, 0)])
    gen = WaypointGenerator(params(), FRAME, HOME)
    recommits = []
    for t in range(0, 300, 5):
        o = gen.tick(float(t), plan.position_at(float(t)), plan)
        if o.recommitted:
            recommits.append(t)
    assert recommits[:4] == [0, 45, 90, 135]
    # and a dropout does not count: the counter stands still while the link is down
    gen = WaypointGenerator(params(), FRAME, HOME)
    gen.tick(0.0, plan.position_at(0.0), plan)
    for t in range(1, 20):
        gen.tick(float(t), plan.position_at(float(t)), None)
    gen.rejoin(60.0, plan.position_at(40.0))
    o = gen.tick(61.0, plan.position_at(41.0), None)
    assert not o.recommitted and gen.counter == 20


# --- legs kept clear of no-fly areas ----------------------------------------------------------

def around_corner(gap_m: float, start_n: float = -300.0) -> tuple[Trajectory, Mission]:
    """A path `gap_m` from a square no-fly area (n, e in 0..400) all the way: north along its
    west side, round its north-west corner on an arc centred on the corner, east along its
    north side; and the mission with that area and a margin of `gap_m`."""
    a = np.linspace(0.0, np.pi / 2.0, 60)  # west of the corner round to north of it
    arc = np.stack([400.0 + gap_m * np.sin(a), -gap_m * np.cos(a)], axis=1)
    north = np.stack([np.linspace(start_n, 400.0, 80), np.full(80, -gap_m)], axis=1)
    east = np.stack([np.full(80, 400.0 + gap_m), np.linspace(0.0, 900.0, 80)], axis=1)
    pts = np.concatenate([north[:-1], arc, east[1:]])
    t = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]) / SPEED
    mission = make_mission(field_ne=FIELD, no_fly_zones=[box("o1", 0.0, 0.0, 400.0, 400.0)],
                           no_fly_margin_m=gap_m)
    return Trajectory.of(t, pts), mission


def test_keep_out_splits_only_the_legs_that_cut_a_no_fly_corner() -> None:
    # a sample lands 20 m before the turn, the next 180 m on: that leg crosses the corner
    traj, mission = around_corner(40.0, start_n=380.0 - 720.0)
    keep = KeepOut.of_mission(mission, 20.0)
    spacing = 10.0
    plain = discretise(traj, spacing)
    assert keep.bad_legs(plain.ne).any()
    zone = Polygon(mission.no_fly[0].polygon_ne)
    assert any(LineString(plain.ne[i:i + 2]).intersects(zone) for i in range(len(plain) - 1))
    split = discretise(traj, spacing, keep_out=keep)
    assert not keep.bad_legs(split.ne).any()
    assert LineString(split.ne).distance(zone) >= 20.0 - 1e-6
    # the even-in-time waypoints are all still there; only a few were added, near the corner
    assert set(np.round(plain.times_s, 9)) <= set(np.round(split.times_s, 9))
    added = sorted(set(np.round(split.times_s, 9)) - set(np.round(plain.times_s, 9)))
    assert 0 < len(added) <= 8
    corner = np.array([400.0, 0.0])
    assert all(np.hypot(*(traj.position_at(t) - corner)) < 200.0 for t in added)


def test_keep_out_keeps_legs_inside_the_field_and_marks_in_place() -> None:
    # a path along the field's north edge, 30 m inside it, with a turn in the corner
    pts = np.array([(1470.0, 0.0), (1470.0, 1470.0), (0.0, 1470.0)])
    r = route([tuple(p) for p in pts])
    mark = float(r.times_s[len(r) // 3])
    traj = Trajectory.of(r.times_s, r.ne, (mark,), ((1470.0, 500.0),))
    mission = make_mission(field_ne=FIELD, no_fly_margin_m=30.0)
    keep = KeepOut.of_mission(mission, 15.0)
    split = discretise(traj, 10.0, keep_out=keep)
    assert not keep.bad_legs(split.ne).any()
    assert split.marks_s == (mark,)
    assert tuple(split.ne[np.flatnonzero(split.times_s == mark)[0]]) == (1470.0, 500.0)


def test_keep_out_gives_up_where_the_path_itself_is_not_clear() -> None:
    traj, mission = around_corner(5.0)  # the plan passes 5 m from the area: 20 m is asked for
    keep = KeepOut.of_mission(mission, 20.0)
    split = discretise(traj, 10.0, keep_out=keep, max_splits=3)
    assert len(split) <= 2 ** 3 * len(discretise(traj, 10.0)) + 1  # bounded work


@settings(max_examples=40, deadline=None)
@given(gap=st.floats(30.0, 120.0), start=st.floats(-400.0, 300.0),
       spacing=st.floats(3.0, 14.0))
def test_legs_clear_whenever_the_path_is(gap: float, start: float, spacing: float) -> None:
    traj, mission = around_corner(gap, start)
    keep = KeepOut.of_mission(mission, 0.5 * gap)
    split = discretise(traj, spacing, keep_out=keep)
    assert not keep.bad_legs(split.ne).any()


def test_keep_out_rejects_a_bad_clearance() -> None:
    _, mission = around_corner(40.0)
    with pytest.raises(ValueError, match="clearance"):
        KeepOut.of_mission(mission, -1.0)


def test_a_mission_flown_to_its_end_with_the_plan_left_asks_for_a_new_one_once() -> None:
    w = RanOutWatch(after_s=10.0)
    assert not w.update(0.0, on_final_home=True, plan_left=True)
    assert not w.update(9.9, on_final_home=True, plan_left=True)  # an upload may be on its way
    assert w.update(10.0, on_final_home=True, plan_left=True)
    assert not w.update(11.0, on_final_home=True, plan_left=True)  # once, then afresh
    assert w.update(21.0, on_final_home=True, plan_left=True)
    # home at the end of the plan, or flying the mission's Current/Next: nothing to do
    for t in range(30, 100, 5):
        assert not w.update(float(t), on_final_home=True, plan_left=False)
    for t in range(100, 200, 5):
        assert not w.update(float(t), on_final_home=False, plan_left=True)
    # a gap resets the wait
    assert not w.update(200.0, on_final_home=True, plan_left=True)
    assert not w.update(205.0, on_final_home=False, plan_left=True)
    assert not w.update(212.0, on_final_home=True, plan_left=True)
    assert w.update(222.0, on_final_home=True, plan_left=True)
