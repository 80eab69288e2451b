"""A scripted fault with `after_first_upload` waits, past its `at_s`, for its vehicle's first
mission upload (and every event after it waits too), so a 'vehicle lost while flying for its
tasks' run cannot lose a vehicle still planning its departure on a loaded machine."""

from __future__ import annotations

import signal
from pathlib import Path
from types import SimpleNamespace

import pytest

from ecops.scenario import ScenarioError, parse_scenario
from testbed.fly import Fly, FlyOptions, Vehicle

ROOT = Path(__file__).resolve().parents[2]
LOST = ROOT / "tests" / "integration" / "data" / "faults-lost.toml"


def fly(tmp_path: Path, text: str) -> tuple[Fly, dict[str, list[int]]]:
    mission = parse_scenario(text, "lost")
    f = Fly(mission, text, tmp_path, FlyOptions(progress=False, pictures=False))
    f.pending_events = sorted(mission.events, key=lambda e: e.at_s)
    signals: dict[str, list[int]] = {}
    for spec in mission.vehicles:
        v = Vehicle(spec, 0, 0, 0, tmp_path / f"{spec.id}.toml", departed=True)
        got = signals.setdefault(spec.id, [])
        v.companion = SimpleNamespace(  # type: ignore[assignment]
            alive=lambda: True, signal=got.append, stopped=False)
        f.vehicles[spec.id] = v
    f.event = lambda *a, **k: None  # type: ignore[method-assign]
    f.t = lambda: 0.0  # type: ignore[method-assign]
    return f, signals


def test_a_kill_waits_for_the_vehicles_first_upload(tmp_path: Path) -> None:
    f, signals = fly(tmp_path, LOST.read_text())
    [kill] = [e for e in f.mission.events if e.kind == "kill_companion"]
    assert kill.params["after_first_upload"] is True
    f._play_events(kill.at_s + 30.0)  # long past at_s: the daemon has not uploaded yet
    assert signals["uav3"] == [] and f.pending_events == [kill]
    f.vehicles["uav3"].state = {"uploads": 0}
    f._play_events(kill.at_s + 31.0)
    assert signals["uav3"] == []
    f.vehicles["uav3"].state = {"uploads": 1}
    f._play_events(kill.at_s + 32.0)
    assert signals["uav3"] == [signal.SIGKILL] and f.pending_events == []


def test_without_the_key_a_fault_plays_at_its_time(tmp_path: Path) -> None:
    text = LOST.read_text().replace("after_first_upload = true", "")
    f, signals = fly(tmp_path, text)
    f._play_events(20.0)
    assert signals["uav3"] == [signal.SIGKILL]


def test_the_key_is_a_boolean(tmp_path: Path) -> None:
    text = LOST.read_text().replace("after_first_upload = true", 'after_first_upload = "yes"')
    with pytest.raises(ScenarioError, match=r"events\[0\]\.after_first_upload"):
        parse_scenario(text, "lost")
