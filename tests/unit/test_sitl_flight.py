"""Flight quality of the SITL core (JSBSim + control laws), no sockets: SPEC issue 5 bars."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from sitl import missions as mi
from sitl.vehicle import Home, ItemReached, Mode, Vehicle, VehicleConfig

HOME = Home(37.7405, -92.1402, 0.0, 0.0)


def _item(v: Vehicle, seq: int, n: float, e: float, alt: float, accept: float = 0.0,
          cmd: int = mi.NAV_WAYPOINT, p1: float = 0.0) -> mi.MissionItem:
    lat, lon = v.frame.to_geo(n, e)
    return mi.MissionItem(seq, mi.FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, p1, accept, 0.0,
                          0.0, round(lat * 1e7), round(lon * 1e7), alt)


@dataclass
class Sample:
    t_s: float
    seq: int
    on_leg: bool
    xtrack_m: float
    airspeed_mps: float
    rel_alt_m: float
    roll_rad: float
    pos: tuple[float, float]


def _fly(v: Vehicle, seconds: float) -> tuple[list[Sample], list[int]]:
    samples: list[Sample] = []
    reached: list[int] = []
    for _ in range(round(seconds / v.ctrl_dt_s)):
        v.step()
        reached += [e.seq for e in v.drain_events() if isinstance(e, ItemReached)]
        s = v.state
        samples.append(Sample(v.t_s, v.current_seq, v.nav.on_leg, v.nav.xtrack_m,
                              s.airspeed_mps, v.rel_alt_m, s.roll_rad, v.pos_ne))
    return samples, reached


@pytest.mark.parametrize("speed_mps", [14.0, 18.0, 22.0])
def test_mission_tracking_quality(speed_mps: float) -> None:
    v = Vehicle(VehicleConfig(home=HOME, cruise_speed_mps=speed_mps))
    _fly(v, 20.0)  # settle in the start loiter
    legs = [(0.0, 0.0), (1400.0, 0.0), (1400.0, 1400.0), (0.0, 0.0)]
    v.replace_mission(tuple(_item(v, i, n, e, 100.0) for i, (n, e) in enumerate(legs)))
    assert v.start_mission()
    samples, reached = _fly(v, 4600.0 / speed_mps + 60.0)

    assert reached == [1, 2, 3]
    assert v.mode is Mode.RTL  # ArduPlane: mission end -> RTL, loiter at home
    # Each waypoint is passed within the default acceptance radius.
    for seq in (1, 2, 3):
        n, e = legs[seq]
        closest = min(math.hypot(s.pos[0] - n, s.pos[1] - e) for s in samples)
        assert closest <= v.cfg.wp_radius_m, (seq, closest)
    # Straight-leg quality once the leg has been captured (40 s after each turn).
    leg_start: dict[int, float] = {}
    steady = []
    for s in samples:
        leg_start.setdefault(s.seq, s.t_s)
        if s.on_leg and s.t_s - leg_start[s.seq] > 40.0 and s.seq in (2, 3):
            steady.append(s)
    assert len(steady) > 1000
    assert max(abs(s.xtrack_m) for s in steady) < 10.0
    assert max(abs(s.airspeed_mps - speed_mps) for s in steady) <= 2.0
    assert max(abs(s.rel_alt_m - 100.0) for s in steady) <= 5.0
    assert max(abs(s.roll_rad) for s in samples) <= math.radians(35.0)


def test_loiter_holds_radius_and_altitude() -> None:
    v = Vehicle(VehicleConfig(home=HOME, loiter_radius_m=80.0))
    samples, _ = _fly(v, 150.0)
    late = [s for s in samples if s.t_s > 60.0]
    radii = [math.hypot(*s.pos) for s in late]
    assert min(radii) >= 70.0 and max(radii) <= 95.0
    assert max(abs(s.rel_alt_m - 100.0) for s in late) <= 5.0
    assert max(abs(s.roll_rad) for s in samples) <= math.radians(35.0)


def test_climb_and_descend_between_waypoints() -> None:
    v = Vehicle(VehicleConfig(home=HOME))
    _fly(v, 10.0)
    v.replace_mission((_item(v, 0, 0, 0, 0), _item(v, 1, 1500.0, 0.0, 150.0),
                       _item(v, 2, 1500.0, 1500.0, 60.0)))
    v.start_mission()
    samples, reached = _fly(v, 200.0)
    assert reached == [1, 2]
    # Altitude when each waypoint is reached (the last sample still flying towards it).
    at1 = [s for s in samples if s.seq == 1 and s.on_leg][-1]
    assert abs(at1.rel_alt_m - 150.0) <= 5.0
    at2 = [s for s in samples if s.seq == 2 and s.on_leg][-1]
    assert abs(at2.rel_alt_m - 60.0) <= 5.0


def test_takeoff_from_the_ground() -> None:
    v = Vehicle(VehicleConfig(home=HOME, on_ground=True))
    assert v.state.on_ground
    assert not v.set_mode(Mode.TAKEOFF)  # disarmed
    assert v.arm(True)
    lat, lon = HOME.lat_deg, HOME.lon_deg
    v.replace_mission((
        _item(v, 0, 0, 0, 0),
        mi.MissionItem(1, mi.FRAME_GLOBAL_RELATIVE_ALT_INT, mi.NAV_TAKEOFF, 0, 1, 10.0, 0, 0, 0,
                       round(lat * 1e7), round(lon * 1e7), 40.0),
        _item(v, 2, 800.0, 0.0, 60.0),
    ))
    assert v.start_mission()
    samples, reached = _fly(v, 150.0)
    assert reached[:2] == [1, 2]
    assert max(s.rel_alt_m for s in samples) > 38.0
    assert max(abs(s.roll_rad) for s in samples) <= math.radians(35.0)


def test_failsafe_resume_keeps_current_item() -> None:
    v = Vehicle(VehicleConfig(home=HOME))
    v.replace_mission((_item(v, 0, 0, 0, 0), _item(v, 1, 1500.0, 0.0, 100.0),
                       _item(v, 2, 1500.0, 1500.0, 100.0), _item(v, 3, 0, 0, 100.0)))
    v.start_mission()
    _fly(v, 100.0)
    assert v.current_seq == 2
    assert v.set_mode(Mode.RTL, "link-loss failsafe")
    samples, _ = _fly(v, 30.0)
    assert v.current_seq == 2  # RTL leaves the mission index alone
    assert math.hypot(*samples[-1].pos) < math.hypot(*samples[0].pos)  # heading home
    assert v.set_mode(Mode.AUTO)
    _, reached = _fly(v, 150.0)
    assert reached[0] == 2


def test_tracking_bars_hold_in_a_steady_wind() -> None:
    from bench.sitl import flight_quality

    q = flight_quality(18.0, wind_mps=6.0, wind_from_deg=270.0)
    assert q.xtrack_max_m < 10.0
    assert q.speed_err_max_mps <= 2.0
    assert q.alt_err_max_m <= 5.0
    assert q.bank_max_deg <= 35.0
    assert q.capture_s < 40.0  # the bars are measured from 40 s after each turn
