"""The daemon flies at its vehicle's altitude layer (issue 21): the scenario asks three
vehicles to hold at one altitude; `uav1` is given 70 m and every item it uploads (Current,
Next and the final Home it circles) is at 70 m. A configured `[vehicle] altitude_m` still
overrides, with a warning that separation is then not assured."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

import pytest

from companion.config import parse_config
from companion.daemon import Daemon
from ecops.scenario import parse_scenario
from tests.unit.daemon_helpers import SPEEDUP, Clock, Net, Stall
from tests.unit.test_companion_upload import eastward

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "tests" / "integration" / "data" / "separation-same-alt.toml"


def loaded(tmp_path: Path, extra: str = "") -> Daemon:
    cfg = parse_config(f"""[vehicle]\nid = "uav1"\nteam = "t"\n{extra}[mavlink]
url = "udpin://127.0.0.1:1"\nsystem_id = 1\n[runtime]\nspeedup = {SPEEDUP}
state_dir = "{tmp_path / 'state'}"\n[zenoh]\nlease_s = 1.0\n[security]
authenticate = false\n""", "uav1.toml", env={})
    d = Daemon(cfg)
    d.clock, d.stall, d.network = Clock(), Stall(), Net()  # type: ignore[assignment]
    mission = parse_scenario(SCENARIO.read_text(), "same-alt.toml")
    asyncio.run(d.load_mission(mission))
    assert d.worker is not None
    d.worker.close()
    return d


def uploaded_heights(d: Daemon) -> set[float]:
    assert d.generator is not None
    d.generator.tick(0.0, (150.0, -150.0), eastward(0.0))
    m = d.generator.last_upload
    assert m is not None
    return {m.home.alt_m, m.current.alt_m, m.next.alt_m, m.final_home.alt_m}


def test_the_daemon_flies_its_layer(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="companion"):
        d = loaded(tmp_path)
    assert d.mission is not None and d.mission.vehicle("uav1").start.alt_m == 100.0
    assert uploaded_heights(d) == {70.0}  # before layers: 100 m, the others' altitude
    assert "not assured" not in caplog.text


def test_a_configured_altitude_overrides_with_a_warning(tmp_path: Path,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="companion"):
        d = loaded(tmp_path, "altitude_m = 120.0\n")
    assert uploaded_heights(d) == {120.0}
    assert "overrides the altitude layer 70 m above home" in caplog.text
    assert "separation from the other vehicles' layers is not assured" in caplog.text
