"""The daemon's separation adapter (`companion.separation.SeparationFeed`) with the real
monitor and the real wire format: two vehicles at ONE height flying head-on, each feed given
its own telemetry and the other's state as published (encoded, decoded by `companion.wire`),
every 0.5 s; the aircraft fly the height their feed commands at 3 m/s (what the re-uploaded
mission makes the autopilot do). Also the heights of the missions uploaded, and a peer whose
companion died."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import wire
from companion.autopilot import FlightMode, Telemetry
from companion.separation import SeparationFeed, at_height, event_kind
from ecops.mission import Mission
from ecops.scenario import parse_scenario
from ecops.waypoints import FourItemMission, four_item_mission

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "tests" / "integration" / "data" / "separation-head-on.toml"
LAYER_M = 100.0  # both at one height (`ecops-sitl fly --altitude`), not their layers
DT_S = 0.5
SPEED_MPS = 18.0
CLIMB_MPS = 3.0


@functools.cache
def mission() -> Mission:
    return parse_scenario(SCENARIO.read_text(), str(SCENARIO))


class Aircraft:
    """Straight and level at constant speed; the height follows the commanded one at
    `CLIMB_MPS` (as the SITL's height controller does, rate-limited at 3 m/s)."""

    def __init__(self, m: Mission, ne: tuple[float, float], vel: tuple[float, float]) -> None:
        self.m = m
        self.ne = np.array(ne, dtype=float)
        self.vel = np.array(vel, dtype=float)
        self.alt = LAYER_M

    def step(self, target_alt_m: float) -> None:
        self.ne = self.ne + self.vel * DT_S
        d = target_alt_m - self.alt
        self.alt += math.copysign(min(abs(d), CLIMB_MPS * DT_S), d)

    def telemetry(self, item: int = 1) -> Telemetry:
        lat, lon = self.m.frame.to_geo(self.ne)
        return Telemetry(lat=float(lat), lon=float(lon), alt_rel_m=self.alt,
                         velocity_ne_mps=(float(self.vel[0]), float(self.vel[1])),
                         ground_speed_mps=float(np.hypot(*self.vel)), mode=FlightMode.AUTO,
                         mission_current=item)


def published(feed: SeparationFeed, ac: Aircraft, now: float) -> wire.State:
    """The vehicle's state as a peer receives it: through the wire format."""
    tel = ac.telemetry()
    state = {"vehicle": feed.vid, "lat": tel.lat, "lon": tel.lon, "alt_m": tel.alt_rel_m,
             "active": True, "separation": feed.published(tel, now, active=True)}
    return wire.state(wire.encode(state))


def mission_ahead(m: Mission, ne: tuple[float, float], next_ne: tuple[float, float],
                  alt_m: float = LAYER_M) -> FourItemMission:
    return four_item_mission(m.frame, m.home, np.array(ne), np.array(next_ne), alt_m=alt_m,
                             acceptance_radius_m=30.0)


def fly(feeds: dict[str, SeparationFeed], aircraft: dict[str, Aircraft], seconds: float, *,
        silent: dict[str, float] | None = None
        ) -> tuple[float, list[tuple[str, str, dict[str, object]]], dict[str, list[float]]]:
    """Closed loop; returns the least margin max(dh/H, |dv|/V) - 1 seen, the journal's events
    (vehicle, kind, data) and each vehicle's commanded heights. A vehicle in `silent` stops
    publishing at that time and its presence goes (its aircraft flies on at its height)."""
    silent = silent or {}
    m = next(iter(feeds.values())).mission
    std = m.safety
    least = math.inf
    events: list[tuple[str, str, dict[str, object]]] = []
    commanded: dict[str, list[float]] = {v: [] for v in feeds}
    now = 0.0
    told: set[str] = set()
    while now < seconds:
        for vid, feed in feeds.items():
            if vid in silent and now >= silent[vid]:
                continue
            feed.own(aircraft[vid].telemetry(), now, active=True)
        for vid, feed in feeds.items():
            if vid in silent and now >= silent[vid]:
                if vid not in told:
                    told.add(vid)
                    for other, f in feeds.items():
                        if other != vid:
                            f.lost(vid, now)
                continue
            for other, f in feeds.items():
                if other != vid and not (other in silent and now >= silent[other]):
                    f.peer(published(feed, aircraft[vid], now), now)
        for vid, feed in feeds.items():
            if vid in silent and now >= silent[vid]:
                continue
            _, evs = feed.tick(now)
            events += [(vid, event_kind(e), dict(e.data)) for e in evs]
            commanded[vid].append(feed.commanded_alt_m)
        for vid, ac in aircraft.items():
            frozen = vid in silent and now >= silent[vid]
            ac.step(ac.alt if frozen else feeds[vid].commanded_alt_m)
        names = sorted(aircraft)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                dh = float(np.hypot(*(aircraft[a].ne - aircraft[b].ne)))
                dv = aircraft[a].alt - aircraft[b].alt
                least = min(least, std.margin(dh, dv))
        now += DT_S
    return least, events, commanded


def head_on() -> tuple[dict[str, SeparationFeed], dict[str, Aircraft]]:
    m = mission()
    feeds = {v.id: SeparationFeed(m, v.id, LAYER_M, loiter_radius_m=90.0)
             for v in m.vehicles}
    aircraft = {"uav1": Aircraft(m, (0.0, -1500.0), (0.0, SPEED_MPS)),
                "uav2": Aircraft(m, (0.0, 1500.0), (0.0, -SPEED_MPS))}
    # the missions their autopilots hold: on along the line, past each other
    feeds["uav1"].uploaded(mission_ahead(m, (0.0, 1000.0), (0.0, 1100.0)), 1)
    feeds["uav2"].uploaded(mission_ahead(m, (0.0, -1000.0), (0.0, -1100.0)), 1)
    return feeds, aircraft


def test_a_head_on_pair_at_one_height_is_resolved_by_the_higher_id_climbing() -> None:
    feeds, aircraft = head_on()
    std = feeds["uav1"].mission.safety
    # Without the rule they meet at one height: 3 km apart, 36 m/s closing.
    assert std.in_conflict(0.0, 0.0)
    least, events, commanded = fly(feeds, aircraft, 150.0)
    assert least >= -1e-9, least  # never closer than both minima at once
    kinds = [(v, k) for v, k, _ in events]
    # Both sides predicted the conflict and named the same mover; only uav2 moved, up one step.
    predicted = [d for v, k, d in events if k == "separation_conflict_predicted"]
    assert {d["mover"] for d in predicted} == {"uav2"} and len(predicted) == 2, predicted
    [(resolver, start)] = [(v, d) for v, k, d in events if k == "separation_resolve"]
    assert resolver == "uav2" and start["reason"] == "priority" and start["offset_m"] == 30.0
    assert set(commanded["uav1"]) == {LAYER_M}
    assert max(commanded["uav2"]) == LAYER_M + 30.0
    # ... and came back to its height once clear of uav1 (no oscillation: one of each).
    assert kinds.count(("uav2", "separation_resume")) == 1
    assert commanded["uav2"][-1] == LAYER_M
    assert ("uav1", "separation_resolve") not in kinds


def test_a_peer_whose_companion_died_is_avoided_whatever_the_ids() -> None:
    feeds, aircraft = head_on()
    # uav2 (the one that would move) dies 5 s in: its aircraft flies on at its height along
    # its mission, and uav1, which keeps its layer against a live uav2, moves instead.
    least, events, commanded = fly(feeds, aircraft, 150.0, silent={"uav2": 5.0})
    assert least >= -1e-9, least
    silent = [d for v, k, d in events if k == "separation_peer_silent"]
    assert silent and silent[0]["lost"] is True and silent[0]["mission"] is True, silent
    resolves = [d for v, k, d in events if v == "uav1" and k == "separation_resolve"]
    assert resolves and resolves[0]["reason"] == "silent_peer", resolves
    assert abs(max(commanded["uav1"], key=lambda a: abs(a - LAYER_M)) - LAYER_M) >= 30.0


def test_missions_fly_the_commanded_height_to_the_end() -> None:
    """Every item the autopilot flies is at the commanded height, the final Home included:
    near home it runs through Current and Next within seconds, and a final Home at the layer
    took a moved aircraft back down into the conflict (a head-on flight, 25.5 m apart)."""
    m = mission()
    base = mission_ahead(m, (0.0, 100.0), (0.0, 300.0))
    up = at_height(base, 130.0, LAYER_M)  # whichever item is active
    assert (up.home.alt_m, up.current.alt_m, up.next.alt_m, up.final_home.alt_m) == (
        100.0, 130.0, 130.0, 130.0)
    assert (up.current.lat, up.next.lon) == (base.current.lat, base.next.lon)  # same route
    back = at_height(base, LAYER_M, LAYER_M)
    assert back.final_home.alt_m == LAYER_M  # resumed: home at the layer again


def test_an_offset_asks_for_a_reupload_of_the_mission_flown_keeping_its_item() -> None:
    feeds, aircraft = head_on()
    f2 = feeds["uav2"]
    flown = f2.flown
    assert flown is not None
    tel = aircraft["uav2"].telemetry(item=2)
    assert f2.reupload_item(tel) is None  # at its height: nothing to do
    fly(feeds, aircraft, 30.0)  # predicted a lookahead (60 s) ahead, at 20 s: uav2 climbs
    assert f2.commanded_alt_m == LAYER_M + 30.0
    assert f2.reupload_item(tel) == 2  # on Next: re-upload, stay on Next
    f2.uploaded(f2.for_upload(flown), 2)
    assert f2.reupload_item(tel) is None
    assert f2.flown is not None and f2.flown.next.alt_m == LAYER_M + 30.0
    # not in AUTO (RTL, LOITER: the autopilot's own height): no upload changes that
    assert f2.reupload_item(Telemetry(mode=FlightMode.RTL)) is None


def test_the_published_state_round_trips_and_older_states_still_decode() -> None:
    feeds, aircraft = head_on()
    st = published(feeds["uav1"], aircraft["uav1"], 0.0)
    assert st.separation is not None
    assert st.separation.target_alt_m == LAYER_M and st.separation.layer_alt_m == LAYER_M
    assert st.separation.vel_ne_mps == (0.0, SPEED_MPS)
    assert st.separation.mission is not None and st.separation.mission.active_item == 1
    old = wire.state(b'{"vehicle": "uav1", "lat": 37.74, "lon": -92.14, "alt_m": 100.0}')
    assert old.separation is None
    assert feeds["uav2"].peer(old, 0.0)  # a peer without the field is still tracked
    # before activation the holding circle is published (at the start)
    tel = aircraft["uav1"].telemetry()
    hold = feeds["uav1"].published(tel, 0.0, active=False)["hold"]
    start = feeds["uav1"].spec.start
    assert (round(hold["lat"], 5), round(hold["lon"], 5)) == (round(start.lat, 5),
                                                                round(start.lon, 5))


def test_aircraft_keeping_their_heights_to_a_metre_are_not_moved_for_nothing() -> None:
    """Circling home together at heights the vertical minimum apart, one 0.3 m low and the
    other 0.3 m high of it (29.4 m apart: the SITL keeps its height to +-0.5 m): each is
    taken at its commanded height: no conflict. Taken as reported, they are predicted in
    conflict (and found to have lost separation) every time."""
    m = mission()
    home = m.frame.to_geo((0.0, 0.0))
    tel = {"uav1": Telemetry(lat=float(home[0]), lon=float(home[1]), alt_rel_m=100.3,
                             velocity_ne_mps=(0.0, 18.0), mode=FlightMode.AUTO,
                             mission_current=3),
           "uav2": Telemetry(lat=float(home[0]), lon=float(home[1]), alt_rel_m=129.7,
                             velocity_ne_mps=(0.0, -18.0), mode=FlightMode.AUTO,
                             mission_current=3)}
    layers = {"uav1": 100.0, "uav2": 130.0}
    for tolerance_m, flagged in ((None, False), (0.0, True)):
        feeds = {v: SeparationFeed(m, v, layers[v], loiter_radius_m=90.0) for v in layers}
        if tolerance_m is not None:
            for f in feeds.values():
                f.tolerance_m = tolerance_m
        kinds = []
        for step in range(4):
            now = step * DT_S
            for v, f in feeds.items():
                f.own(tel[v], now, active=True)
                other = "uav2" if v == "uav1" else "uav1"
                o = tel[other]
                st = {"vehicle": other, "lat": o.lat, "lon": o.lon, "alt_m": o.alt_rel_m,
                      "separation": feeds[other].published(o, now, active=True)}
                f.peer(wire.state(wire.encode(st)), now)
            for f in feeds.values():
                kinds += [event_kind(e) for e in f.tick(now)[1]]
        assert ("separation_conflict_predicted" in kinds) is flagged, (tolerance_m, kinds)
        assert flagged or kinds == [], kinds


numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                    st.sampled_from([0.0, 1e308, -1e308, 1e-308, 90.0, -180.0]), st.none())
latlon = st.lists(numbers, min_size=2, max_size=2)
separation_fields = st.fixed_dictionaries({}, optional={
    "vel_ne_mps": st.lists(numbers, min_size=2, max_size=2), "target_alt_m": numbers,
    "layer_alt_m": numbers, "offset_m": numbers,
    "hold": st.fixed_dictionaries({"lat": numbers, "lon": numbers, "radius_m": numbers}),
    "mission": st.fixed_dictionaries({"current": latlon, "next": latlon, "home": latlon,
                                      "alt_m": numbers, "home_alt_m": numbers},
                                     optional={"active_item": numbers,
                                               "loiter_radius_m": numbers})})
states = st.fixed_dictionaries(
    {"vehicle": st.sampled_from(["uav1", "uav2", "uav9"])},
    optional={"lat": numbers, "lon": numbers, "alt_m": numbers, "ground_speed_mps": numbers,
              "heading_deg": numbers, "separation": st.one_of(st.none(), separation_fields)})


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(states, min_size=1, max_size=4))
def test_no_peer_state_that_decodes_breaks_the_monitor(docs: list[dict[str, object]]) -> None:
    """States are unsigned: whatever decodes is given to the feed, and the monitor's
    evaluation never fails on it (a NaN circle centre or a 1e308 m/s velocity would make
    every evaluation raise, and the rule would be off for every peer); a genuine peer's
    report after it is still taken."""
    feeds, aircraft = head_on()
    f1 = feeds["uav1"]
    now = 0.0
    for doc in docs:
        try:
            state = wire.state(wire.encode(doc))
        except wire.WireError:
            continue
        f1.own(aircraft["uav1"].telemetry(), now, active=True)
        f1.peer(state, now)
        f1.tick(now)
        now += DT_S
    genuine = published(feeds["uav2"], aircraft["uav2"], now)
    assert f1.peer(genuine, now)
    f1.tick(now)
    track = f1.monitor.peer_track("uav2")
    assert track is not None and track.t_s == now


def test_peer_states_no_aircraft_could_send_are_dropped() -> None:
    """A velocity of 1e308 m/s, a height of 1e308 m, a holding circle or mission on the other
    side of the Earth: each decodes, and each, given to the monitor, made every evaluation
    raise (its predictions overflow), silencing the rule for every peer."""
    feeds, aircraft = head_on()
    f1 = feeds["uav1"]
    good = wire.plain(published(feeds["uav2"], aircraft["uav2"], 0.0))
    sep = good["separation"]
    far = {"lat": -37.7, "lon": 87.8, "radius_m": 90.0}
    hostile = [{**good, "separation": {**sep, "vel_ne_mps": [1e308, 0.0]}},
               {**good, "alt_m": 1e308},
               {**good, "separation": {**sep, "target_alt_m": -1e308}},
               {**good, "separation": {**sep, "hold": far}},
               {**good, "separation": {**sep, "mission": {
                   **sep["mission"], "next": [far["lat"], far["lon"]]}}}]
    for now, doc in enumerate(hostile):
        f1.own(aircraft["uav1"].telemetry(), float(now), active=True)
        st = wire.state(wire.encode(doc))
        f1.peer(st, float(now))
        f1.tick(float(now))  # never raises
    assert f1.peer(wire.state(wire.encode(good)), 10.0)
