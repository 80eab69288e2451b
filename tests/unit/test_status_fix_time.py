"""A status sample says when its position was true, on a clock a tlog can be read with; the
record says when a link that dropped came back, also before the flight began.

`state()`'s `lat`/`lon` are the latest fix the daemon heard; `t` is when it answered. On a
loaded machine the two are wall seconds apart, speed-up times as many in mission time (at
speed-up 5 and 18 m/s, 0.6 s wall late is 54 m), so the state carries `fix_t`, the mission
time that fix arrived at. And the daemon's mission clock starts when `activate` reached it,
later than the orchestrator's: `daemon_clock_offset_s` bounds the difference from the events
that carry both clocks."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from companion import wire
from groundstation.record import daemon_clock_offset_s

from .daemon_helpers import daemon


def fix(lat: float, lon: float) -> SimpleNamespace:
    return SimpleNamespace(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=100.0,
                           absolute_altitude_m=400.0)


def test_the_state_stamps_its_position_with_when_it_arrived_not_when_asked(
        tmp_path: Path) -> None:
    d, clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None
    d.worker.close()
    d.network = None
    d.autopilot._set_position(fix(37.74, -92.14))  # before activation: no mission time
    assert d.state()["fix_t"] is None
    clock.t = 100.0
    d._activate("test")
    clock.t = 110.0
    d.autopilot._set_position(fix(37.741, -92.141))
    clock.t = 113.5  # the status request is answered 3.5 s (mission) later
    st = d.state()
    assert st["t"] == 13.5 and st["fix_t"] == 10.0 and st["lat"] == 37.741
    assert wire.plain(wire.state(wire.encode(st)))["fix_t"] == 10.0  # status --json keeps it


def test_the_daemon_clock_offset_is_the_least_gap_between_its_clock_and_the_orchestrators(
        ) -> None:
    ev = [{"t": None, "t_fly": None, "kind": "dropout", "source": "companion", "vehicle": "uav1"},
          {"t": 0.0, "t_fly": 5.3, "kind": "activated", "source": "companion", "vehicle": "uav1"},
          {"t": 20.0, "t_fly": 25.1, "kind": "upload", "source": "companion", "vehicle": "uav1"},
          {"t": 30.0, "t_fly": 31.0, "kind": "upload", "source": "companion", "vehicle": "uav2"},
          {"t": 40.0, "kind": "fault", "source": "fly", "vehicle": "uav1"}]
    assert daemon_clock_offset_s(ev, "uav1") == 5.1
    assert daemon_clock_offset_s(ev, "uav2") == 1.0
    assert daemon_clock_offset_s(ev, "uav3") is None


def test_a_dropout_before_activation_is_followed_by_its_link_back(tmp_path: Path) -> None:
    d, _clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None
    d.worker.close()
    d.network = None
    kinds: list[str] = []
    d._journal = lambda kind, **fields: kinds.append(kind)  # type: ignore[method-assign]
    d._set_link(True, reason="connected")  # the first connect is no link_back
    d._set_link(False, reason="telemetry")  # telemetry late at start (a loaded CPU)
    d._set_link(True, reason="telemetry")
    assert [k for k in kinds if k in ("dropout", "link_back")] == ["dropout", "link_back"]
    assert not d._rejoin  # nothing flies yet: nothing to rejoin
