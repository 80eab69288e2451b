"""`make demo`'s closing table and exit status (testbed.demo.summarise): non-zero when a paper
scenario misses a bar or leaves no run record."""

from __future__ import annotations

import json
from pathlib import Path

from testbed.demo import summarise

OK_TEAM = {"targets_visited": 3, "targets_total": 3, "incursions": 0, "left_field": False,
           "all_home": True, "min_separation_m": 120.0, "mission_time_s": 350.0,
           "distance_flown_m": 12000.0}


def _record(run_dir: Path, **team: object) -> Path:
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text(json.dumps({"team": {**OK_TEAM, **team}}))
    return run_dir


def test_all_bars_met_exit_zero(tmp_path: Path) -> None:
    runs = [(Path("a.toml"), _record(tmp_path / "a"), 0, 70.0)]
    assert summarise(runs, 70.0) == 0


def test_a_missed_bar_or_a_missing_record_exits_one(tmp_path: Path) -> None:
    good = (Path("a.toml"), _record(tmp_path / "a"), 0, 70.0)
    entered = (Path("b.toml"), _record(tmp_path / "b", incursions=3), 1, 70.0)
    missed = (Path("c.toml"), _record(tmp_path / "c", targets_visited=2), 1, 70.0)
    close = (Path("d.toml"), _record(tmp_path / "d", min_separation_m=12.0), 1, 70.0)
    nothing = (Path("e.toml"), tmp_path / "e", 2, 3.0)
    # the record's own verdict (by the scenario's standard), even at 40 m in 3-D
    lost = (Path("f.toml"), _record(tmp_path / "f", separation_lost=True,
                                    min_separation_m=40.0), 0, 70.0)
    for bad in (entered, missed, close, nothing, lost):
        assert summarise([good, bad], 140.0) == 1, bad[0]
