"""A pop-up target reaches the market only within the mission's bounds: a `target_add` command
(signed, but from any team member's ground station) is checked as a scenario's target is —
a window inside [0, one day] with its start before its end, a position inside the field."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from ecops.market.messages import TaskSpec

from .daemon_helpers import daemon

INSIDE = {"lat": 37.7440, "lon": -92.1420}  # in paper-fig11's field


@pytest.mark.parametrize("body, why", [
    ({"window_s": [0.0, 1e308]}, "window_s"),
    ({"window_s": [500.0, 100.0]}, "window_s"),
    ({"window_s": [-5.0, 100.0]}, "window_s"),
    ({"lat": 37.80, "lon": -92.1420}, "outside the field"),
    ({"lat": -37.7440}, "outside the field"),
])
def test_target_add_outside_the_bounds_is_refused(tmp_path: Path, body: dict[str, object],
                                                   why: str) -> None:
    d, _clock, _stall, _net = daemon(tmp_path)
    try:
        answer = asyncio.run(d._add_target({"id": "p9", "reward": 50.0, **INSIDE, **body}))
        assert answer["ok"] is False and why in answer["error"], answer
        assert d.worker is not None and d.market is not None
        assert not asyncio.run(d.worker.run(d.market.knows, "p9"))
    finally:
        assert d.worker is not None
        d.worker.close()


def test_target_add_inside_the_bounds_is_taken(tmp_path: Path) -> None:
    d, _clock, _stall, _net = daemon(tmp_path)
    try:
        answer = asyncio.run(d._add_target({"id": "p9", "reward": 50.0, **INSIDE,
                                            "window_s": [0.0, 600.0]}))
        assert answer == {"ok": True}
    finally:
        assert d.worker is not None
        d.worker.close()


def test_the_market_refuses_a_window_past_a_day() -> None:
    with pytest.raises(ValueError, match="window_s"):
        TaskSpec(id="t", lat=0.0, lon=0.0, north_m=0.0, east_m=0.0, reward=1.0,
                 window_s=(0.0, 1e308))
