"""Issue 8 end to end: losing a vehicle, the coordinator (killed or silent), a daemon restart and
a lossy command link lose no target — real SITLs, real daemons, real zenoh, judged from the run
record (tlogs for what the aircraft did, events.jsonl for who owned what when).

Two `ecops-sitl fly` runs (speed-up 5, three UAVs, six targets in a small field), each proving
several things, read by `groundstation.faults` on the orchestrator's clock:

- `faults-lost.toml`, with `--loss-pct uav1=20 --loss-pct uav2=20`: uav3's daemon is SIGKILLed
  (vehicle lost) while the other two fly over command links that lose a fifth of the packets
  each way (uploads retried at the call site).
- `faults-coord.toml`: uav1's daemon, the coordinator, is SIGSTOPped for 15 s and continued
  (silent coordinator); then uav2's, the coordinator by then, is SIGKILLed (coordinator lost);
  then uav3's is SIGKILLed and started again 4 s later (systemd's `Restart=`), carrying on
  from its state directory.

Every bound is in simulation seconds and derived from the trading protocol's own time limits
for this speed-up and lease (`companion.coordination.market_config`), never from wall time.
Cost: about 2 x 70 s.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from companion.coordination import market_config
from ecops.market.config import MarketConfig
from groundstation.faults import (
    Timeline,
    companion,
    market_when,
    overlaps,
    ownership,
    read_record,
    timelines,
    visits,
    when,
)
from groundstation.record import read_jsonl

pytestmark = pytest.mark.slow

DATA = Path(__file__).parent / "data"
SPEEDUP = 5.0


@dataclass
class Run:
    rc: int
    out: str
    dir: Path
    summary: dict[str, Any]
    events: list[dict[str, Any]]  # the orchestrator's and the daemons' (from their logs)
    raw: list[dict[str, Any]]  # events.jsonl as written (the daemons' as heard on zenoh)
    faults: list[Timeline]
    cfg: MarketConfig

    @property
    def end_t(self) -> float:
        """When the orchestrator began to stop the daemons: its `stopped` event (the summary's
        figure is rounded to 0.1 s, and a re-election 0.03 s after the stop read before it)."""
        stops = [float(e["t"]) for e in self.raw if e.get("kind") == "stopped"
                 and e.get("source") == "fly" and e.get("t") is not None]
        return min(stops) if stops else float(self.summary["run"]["mission_time_s"])

    def before_stop(self, evs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Events before the orchestrator began to stop the daemons (they re-elect then)."""
        return [e for e in evs if when(e) < self.end_t]

    def fault(self, kind: str, vehicle: str) -> Timeline:
        [tl] = [f for f in self.faults if f.fault == kind and f.vehicle == vehicle]
        return tl

    def trading_round_s(self) -> float:
        """The longest a trading round may take: four phases (sell, buy, confirm; an alloc
        round is one) at their time limit, and the pause after it."""
        return 4 * self.cfg.phase_limit_s + self.cfg.round_gap_s


def fly(tmp: Path, scenario: str, *extra: str) -> Run:
    run_dir = tmp / scenario
    cmd = [sys.executable, "-m", "testbed.cli", "fly", str(DATA / f"{scenario}.toml"),
           "--speedup", f"{SPEEDUP:g}", "--out", str(run_dir), "--team", scenario,
           "--quiet", "--no-pictures", *extra]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    out = p.stdout + p.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    lease_s = tomllib.loads((run_dir / "config" / "uav1.toml").read_text())["zenoh"]["lease_s"]
    events = read_record(run_dir)
    return Run(p.returncode, out, run_dir, summary, events, read_jsonl(run_dir / "events.jsonl"),
               timelines(run_dir, events), market_config(SPEEDUP, float(lease_s)))


@pytest.fixture(scope="module")
def lost(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return fly(tmp_path_factory.mktemp("faults"), "faults-lost", "--loss-pct", "uav1=20",
               "--loss-pct", "uav2=20")


@pytest.fixture(scope="module")
def coord(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return fly(tmp_path_factory.mktemp("faults"), "faults-coord")


def check_mission(run: Run) -> None:
    """Every target visited (the tlogs say so), everyone home, nothing visited twice, never
    two running daemons flying for one task longer than a phase limit (a trade's hand-over
    reaches the two parties a moment apart)."""
    s = run.summary
    assert "Traceback" not in run.out, run.out[-3000:]
    assert s["run"]["ended"] == "all_home", (s["run"], run.out[-2000:])
    assert s["team"]["targets_visited"] == s["team"]["targets_total"], s["targets"]
    assert s["team"]["all_home"] and not s["team"]["left_field"]
    assert run.rc == 0, run.out[-2000:]
    for vid, v in s["vehicles"].items():
        assert v["uploads"] > 0 and v["uploads"] == v["uploads_four_item"], vid
    twice = {t: vs for t, vs in visits(run.events).items() if len({v for v, _ in vs}) > 1}
    assert not twice, twice
    long = [o for o in overlaps(run.before_stop(run.events), run.end_t)
            if o.duration > run.cfg.phase_limit_s]
    assert not long, long
    for vid in s["vehicles"]:
        log = (run.dir / "logs" / f"{vid}-companion.log").read_text()
        assert "Traceback" not in log, vid


def never_reassigned(run: Run, victim: str, visited: list[str], after: float) -> None:
    """Targets the victim visited are in nobody else's allocation after `after`."""
    own = ownership(run.events)
    for v, series in own.items():
        if v == victim:
            continue
        for t, tasks in series:
            assert t < after or not (tasks & set(visited)), (v, t, sorted(tasks), visited)


# --- faults-lost: vehicle lost, coordinator lost, lossy link -----------------------------------

def test_lost_run_completes_the_mission(lost: Run) -> None:
    check_mission(lost)


def test_a_lost_vehicles_targets_are_reowned_within_lease_and_two_rounds(lost: Run) -> None:
    tl = lost.fault("kill_companion", "uav3")
    assert not tl.was_coordinator
    orphans = sorted(set(tl.tasks) - set(tl.visited_before))
    assert orphans, f"uav3 flew for nothing unvisited when it was killed: {tl}"
    bound = lost.cfg.presence_timeout_s + 2 * lost.trading_round_s()
    assert set(tl.reowned) == set(orphans), tl
    for task in orphans:
        assert tl.reowned[task] - tl.at <= bound, (task, tl)
        assert tl.reowned_by[task] != "uav3"
        assert task in tl.visited, (task, tl)  # ...and a survivor visited it
    never_reassigned(lost, "uav3", tl.visited_before, tl.at)
    # its aircraft went home on the autopilot's own failsafe (nobody commanded it)
    assert lost.summary["vehicles"]["uav3"]["final_distance_to_home_m"] <= 200.0


def test_uploads_over_a_lossy_link_are_retried_and_get_through(lost: Run) -> None:
    lossy = ("uav1", "uav2")
    retries = [e for v in lossy for e in companion(lost.events, "upload_retry", v)]
    assert retries, "20 % loss each way and not one upload step timed out?"
    assert all(e["attempt"] < 4 for e in retries)  # each got through within its attempts
    for v in lossy:
        s = lost.summary["vehicles"][v]
        assert s["uploads"] == s["uploads_four_item"] > 0, v
    ok = [e for v in lossy for e in companion(lost.events, "upload", v) if e.get("retries")]
    assert ok, "no upload reported success after a retry"
    assert not companion(lost.events, "upload_retry", "uav3")  # its link is clean


# --- faults-coord: silent coordinator, restart -------------------------------------------------

def test_coord_run_completes_the_mission(coord: Run) -> None:
    check_mission(coord)


def test_a_silent_coordinator_is_replaced_and_rejoins_without_two_owners(coord: Run) -> None:
    tl = coord.fault("stop_companion", "uav1")
    assert tl.was_coordinator and tl.ended is not None, tl
    assert tl.tasks, f"uav1 flew for nothing when it was stopped: {tl}"
    # one new coordinator within the lease (the peers' presence timeout) and a phase
    assert tl.new_coordinator == "uav2" and tl.elected is not None, tl
    assert tl.elected - tl.at <= coord.cfg.presence_timeout_s + coord.cfg.phase_limit_s, tl
    killed = coord.fault("kill_companion", "uav2").at  # the next fault
    elected = [e for e in companion(coord.events, "market_coordinator_elected")
               if tl.at - 1.0 <= market_when(e) < killed]
    assert [e["coordinator"] for e in elected] == ["uav2"], elected
    # continued, it measured its stop, resigned and suspended its claims at once
    assert tl.resumed is not None and tl.resumed - tl.ended <= coord.cfg.phase_limit_s, tl
    assert tl.resigned is not None, tl
    # (events from the daemon's log: what it publishes in the first moment after SIGCONT is
    # lost while its zenoh sessions open again). The stopped process wrote nothing, so every
    # line later than the middle of the stop is from after it, whichever of its loops noticed
    # the stop first (the log's t has a tenth of a second and its offset to this clock is an
    # estimate: `resumed` itself may read a little later than the first line after the stop).
    mid = (tl.at + tl.ended) / 2.0
    first = [e for e in companion(coord.events, "allocation", "uav1") if when(e) >= mid]
    assert first and first[0]["tasks"] == "-", first[:2]
    # the orphaned tasks: re-owned by the others, each visited once. The protocol re-owns a
    # vanished vehicle's tasks within a presence timeout and two trading rounds (46 s here):
    # if the next fault (the new coordinator killed, 35 s after this stop) comes sooner, the
    # term after it may give one back to uav1, running again by then: owned, not lost.
    orphans = sorted(set(tl.tasks) - set(tl.visited_before))
    due = tl.at + coord.cfg.presence_timeout_s + 2 * coord.trading_round_s()
    own = ownership(coord.events)
    for task in orphans:
        back = [t for t, tasks in own.get("uav1", []) if t >= killed and task in tasks]
        assert task in tl.reowned or (killed < due and back), (task, tl)
        assert task in tl.visited, (task, tl)
    # ...and before the market had spoken, it neither rejoined its old plan nor kept flying
    # for its old tasks (beyond the moment it takes a continued process to run)
    stale = [e for e in companion(coord.events, "rejoin", "uav1")
             if tl.ended - 1e-6 <= when(e) < tl.resumed]
    assert stale == [], stale
    assert [p for p in overlaps(coord.before_stop(coord.events), coord.end_t)
            if "uav1" in p.vehicles and p.start >= tl.ended - 1e-6
            and p.duration > coord.cfg.phase_limit_s] == []


def test_a_lost_coordinator_is_replaced_by_exactly_one(coord: Run) -> None:
    tl = coord.fault("kill_companion", "uav2")
    assert tl.was_coordinator, tl
    assert tl.new_coordinator == "uav1" and tl.elected is not None, tl  # lowest left
    assert tl.elected - tl.at <= coord.cfg.presence_timeout_s + coord.cfg.phase_limit_s, tl
    after = [e for e in coord.before_stop(companion(coord.events,
                                                   "market_coordinator_elected"))
             if market_when(e) >= tl.at - 1.0]
    assert [e["coordinator"] for e in after] == ["uav1"], after
    # trading went on under the new term: the lost coordinator's targets went to the others
    orphans = sorted(set(tl.tasks) - set(tl.visited_before))
    for task in orphans:
        assert task in tl.reowned and task in tl.visited, (task, tl)
    assert [e for e in companion(coord.events, "market_term_synced", "uav1")
            if market_when(e) >= tl.elected - 1e-6]
    never_reassigned(coord, "uav2", tl.visited_before, tl.at)


def test_a_restarted_daemon_carries_on_from_its_state_directory(coord: Run) -> None:
    tl = coord.fault("kill_companion", "uav3")
    # Started again when the scenario says (killed at 85 s, restarted 0.5 + 3.5 s later), up
    # to one wall second of the orchestrator's own lag (its loop, the 0.2 s wall re-tries
    # until the killed process is reaped, the Popen): 5 s of sim at this speed-up.
    assert tl.ended is not None and tl.ended - tl.at <= 4.0 + SPEEDUP * 1.0, tl
    assert tl.restored is not None, tl
    assert tl.restored_visited == tl.visited_before, tl
    assert set(tl.restored_claims) <= set(tl.tasks), tl
    [back] = [e for e in coord.events if e["kind"] == "rejoined" and e["vehicle"] == "uav3"]
    assert back["ok"] and back.get("restored"), back  # nothing re-sent by the ground station
    # the same mission clock: its events' own t against the orchestrator's (as heard on
    # zenoh), before and after
    mine = companion(coord.raw, vehicle="uav3")
    skew_before = [when(e) - e["t"] for e in mine if e.get("t") is not None
                   and when(e) < tl.at]
    skew_after = [when(e) - e["t"] for e in mine if e.get("t") is not None
                  and when(e) > tl.restored]
    assert skew_before and skew_after
    assert abs(min(skew_after) - min(skew_before)) <= coord.cfg.phase_limit_s
    progress = json.loads((coord.dir / "state" / "uav3" / "progress.json").read_text())
    assert progress["mission"] == "faults-coord"
    assert sorted(progress["visited"]) == sorted(
        t for t, vs in visits(coord.events).items() if any(v == "uav3" for v, _ in vs))
    log = (coord.dir / "logs" / "uav3-companion.log").read_text()
    assert log.count("ecops-companion uav3 (team") == 2
    lives = [int(line.rsplit("incarnation ", 1)[1].split()[0]) for line in log.splitlines()
             if "ecops-companion uav3 (team" in line]
    assert lives[1] > lives[0], lives  # the restarted life's frames are newer
    # no target lost (check_mission), none flown for twice: what uav3 had visited before it
    # died never went to anyone else
    never_reassigned(coord, "uav3", tl.visited_before, tl.at)
    for task in sorted(set(tl.tasks) - set(tl.visited_before)):
        assert task in tl.reowned or task in tl.restored_claims, (task, tl)
