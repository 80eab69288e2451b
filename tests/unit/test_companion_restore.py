"""A daemon started again on its state directory (issue 13, data loss): it carries on the flight
whatever its config says — the config's `[vehicle] scenario`, the same mission, is not a new
one — and what its state directory cannot be trusted with is said (ERROR, `state_error`
event, `state_errors` in the state), never silently dropped; with no good progress left it
starts inactive with no claims, so it can fly nothing stale.

Real `Daemon`s with real missions, planners, market nodes and worker threads, started the way
`ecops-companion` does (`companion.cli`: the config's scenario read and handed in), on a real
state directory; only the clock, the stall watch and the zenoh side are stand-ins.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

from companion.config import load_config
from companion.daemon import Daemon
from companion.security import Guard
from ecops.market.auth import TeamKey
from ecops.scenario import parse_scenario

from .daemon_helpers import LEASE_S, ROOT, SPEEDUP, Clock, Stall

FIG11 = ROOT / "scenarios" / "paper-fig11.toml"
FIG13 = ROOT / "scenarios" / "paper-fig13.toml"


class Net:
    """The zenoh side: events kept (what the ground station would see)."""

    is_open = True

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self.market: list[bytes] = []
        self.guard = Guard(None, "uav1", 0)

    def publish_event(self, event: dict[str, Any]) -> None:
        self.events.append(event)

    def publish_market(self, payload: bytes) -> None:
        self.market.append(payload)

    def query_presence(self) -> None:
        pass  # nobody else is present

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.events]


def start(tmp_path: Path, scenario: Path | None = FIG11,
          key: TeamKey | None = None) -> tuple[Daemon, Net]:
    """A daemon started as `ecops-companion --config` starts it (up to its first tick)."""
    cfg_path = tmp_path / "uav1.toml"
    line = "" if scenario is None else f'scenario = "{scenario}"\n'
    cfg_path.write_text(f"""[vehicle]\nid = "uav1"\nteam = "t"\n{line}[mavlink]
url = "udpin://127.0.0.1:1"\nsystem_id = 1\n[runtime]\nspeedup = {SPEEDUP}
state_dir = "{tmp_path / 'state'}"\n[zenoh]\nlease_s = {LEASE_S}\n[security]
authenticate = false\n""")
    cfg = load_config(cfg_path)
    mission = text = None
    if cfg.vehicle.scenario is not None:  # as companion.cli does
        text = cfg.vehicle.scenario.read_text()
        mission = parse_scenario(text, str(cfg.vehicle.scenario))
    d = Daemon(cfg, mission=mission, mission_text=text, key=key)
    net = Net()
    d.clock, d.stall, d.network = Clock(), Stall(), net  # type: ignore[assignment]
    d.state_dir.prepare()
    d.incarnation = d.state_dir.next_incarnation()
    net.guard = d._make_guard()
    asyncio.run(d.start_mission())
    return d, net


def fly_a_while(d: Daemon) -> None:
    """Activated, one target visited, two tasks held: what `progress.json` then holds."""
    d._activate("groundstation")
    d.visited["t1"] = 42.5
    d._saved_claims = {"t2": (1, 7), "t3": (1, 8)}
    d._save_progress()


def flown_progress(tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    """A daemon that flew a while and stopped: its state directory and its progress.json."""
    first, _ = start(tmp_path)
    fly_a_while(first)
    stop(first)
    state = tmp_path / "state"
    return state, json.loads((state / "progress.json").read_text())


def stop(*daemons: Daemon) -> None:
    for d in daemons:
        if d.worker is not None:
            d.worker.close()


def test_a_restart_carries_on_although_the_config_names_the_scenario(tmp_path: Path) -> None:
    first, _ = start(tmp_path)
    assert first.mission is not None and not first.active
    fly_a_while(first)
    stop(first)
    # systemd restarts it: same config, same scenario file
    again, net = start(tmp_path)
    try:
        assert again.active, "the restart lost the flight"
        assert again.visited == {"t1": 42.5}
        assert again._saved_claims == {"t2": (1, 7), "t3": (1, 8)}
        assert again.incarnation > first.incarnation
        assert "restored" in net.kinds() and "state_error" not in net.kinds()
        saved = json.loads((tmp_path / "state" / "progress.json").read_text())
        assert saved["visited"] == {"t1": 42.5}
        mission_time = again.mission_time()
        assert mission_time is not None and mission_time >= 0.0
    finally:
        stop(again)


def test_another_mission_in_the_config_is_a_new_flight_and_the_old_one_is_kept(
        tmp_path: Path) -> None:
    first, _ = start(tmp_path)
    fly_a_while(first)
    stop(first)
    again, net = start(tmp_path, FIG13)
    try:
        assert again.mission is not None and again.mission.name == "paper-fig13"
        assert not again.active and again.visited == {} and "restored" not in net.kinds()
        state = tmp_path / "state"
        assert not (state / "progress.json").exists()
        assert json.loads((state / "progress.json.replaced").read_text())["visited"] == {
            "t1": 42.5}
        assert (state / "mission.toml").read_text() == FIG13.read_text()
    finally:
        stop(again)


def test_with_no_scenario_in_the_config_the_saved_mission_carries_on(tmp_path: Path) -> None:
    first, _ = start(tmp_path)
    fly_a_while(first)
    stop(first)
    again, net = start(tmp_path, None)
    try:
        assert again.active and again.visited == {"t1": 42.5} and "restored" in net.kinds()
    finally:
        stop(again)


def test_truncated_progress_is_restored_from_the_write_before_and_said(tmp_path: Path) -> None:
    first, _ = start(tmp_path)
    fly_a_while(first)
    first.visited["t2"] = 80.0
    first._save_progress()  # the one before becomes progress.json.prev
    stop(first)
    path = tmp_path / "state" / "progress.json"
    path.write_bytes(path.read_bytes()[:50])
    again, net = start(tmp_path)
    try:
        assert again.active and again.visited == {"t1": 42.5}  # one write older
        errors = [e for e in net.events if e["kind"] == "state_error"]
        assert errors and str(path) in errors[0]["problem"]
        assert again.state()["state_errors"] == [e["problem"] for e in errors]
    finally:
        stop(again)


def test_with_no_good_progress_left_it_starts_inactive_with_no_claims_and_says_so(
        tmp_path: Path) -> None:
    state, doc = flown_progress(tmp_path)
    doc["activated_mono_s"] = float("nan")  # mission time would be nan: the market fails
    (state / "progress.json").write_text(json.dumps(doc))
    (state / "progress.json.prev").unlink(missing_ok=True)
    again, net = start(tmp_path)
    try:
        assert not again.active and again.activated_at_s is None
        assert again._saved_claims == {} and again.visited == {}
        problems = [e["problem"] for e in net.events if e["kind"] == "state_error"]
        assert any("activated_mono_s" in p and "finite" in p for p in problems), problems
        assert any("no good copy left" in p for p in problems), problems
    finally:
        stop(again)


def test_an_activation_the_clocks_put_in_the_future_is_not_restored(tmp_path: Path) -> None:
    state, doc = flown_progress(tmp_path)
    doc["boot_id"] = "another boot"  # so the wall clock counts
    doc["activated_unix_s"] += 3600.0
    (state / "progress.json").write_text(json.dumps(doc))
    again, net = start(tmp_path)
    try:
        assert not again.active and again.mission_time() is None
        problems = [e["problem"] for e in net.events if e["kind"] == "state_error"]
        assert any("in the future" in p for p in problems), problems
    finally:
        stop(again)


KEY = TeamKey(b"a team key of at least thirty-two bytes")


def test_the_replay_windows_survive_a_restart(tmp_path: Path) -> None:
    first, net = start(tmp_path, key=KEY)
    ch = "ecops/t/market/uav2"
    chans = frozenset({ch})
    frame = Guard(KEY, "uav2", 5).seal(ch, b"a market message")
    assert net.guard.verify("market", frame, channels=chans, sender="uav2") is not None
    asyncio.run(first._coordinate(0.0))  # the next tick saves a sender first heard
    assert first._replay_writing is not None
    first._replay_writing.join(10.0)  # (written off the event loop)
    assert (tmp_path / "state" / "replay.json").exists()
    stop(first)
    again, net = start(tmp_path, key=KEY)
    try:
        assert net.guard.check("market", frame, channels=chans, sender="uav2") == (
            None, "replay")
        assert Guard(KEY, "uav1", 9).verify("market", frame, channels=chans) is not None, \
            "(a guard that knows nothing would take it)"
    finally:
        stop(again)


def test_a_flight_older_than_the_vehicles_endurance_is_over_not_restored(
        tmp_path: Path) -> None:
    state, doc = flown_progress(tmp_path)
    doc["boot_id"] = "another boot"  # rebooted the next morning
    doc["activated_unix_s"] -= 12 * 3600.0
    (state / "progress.json").write_text(json.dumps(doc))
    again, net = start(tmp_path)
    try:
        assert not again.active and again._saved_claims == {}
        [ev] = [e for e in net.events if e["kind"] == "not_restored"]
        assert ev["reason"] == "over"
        assert (state / "progress.json").exists()  # kept, not forgotten
    finally:
        stop(again)


def test_after_a_reboot_the_saved_activation_is_in_this_boots_clocks(tmp_path: Path) -> None:
    state, doc = flown_progress(tmp_path)
    doc["boot_id"] = "the boot before"  # the machine rebooted: its CLOCK_MONOTONIC restarted
    doc["activated_mono_s"] = 1.0e6
    doc["activated_unix_s"] -= 30.0
    (state / "progress.json").write_text(json.dumps(doc))
    again, _ = start(tmp_path)
    again.visited["t2"] = 60.0
    again._save_progress()  # the next visit, saved by this boot
    stop(again)
    third, _ = start(tmp_path)  # restarted once more (same boot)
    try:
        assert third.active and set(third.visited) == {"t1", "t2"}
        t = third.mission_time()
        assert t is not None and 0.0 <= t <= 60.0 * SPEEDUP  # about 30 s (wall) ago
    finally:
        stop(third)


def test_a_mission_the_state_directory_cannot_hold_is_refused_and_nothing_changes(
        tmp_path: Path) -> None:
    """A mission load whose mission cannot be saved (here `mission.toml` and its backup are
    directories with files in them; on a real vehicle, a full disk) was taken: the restart
    then had no mission to carry on. It is refused with the reason, and the daemon keeps its
    mission and its flight's progress."""
    first, _ = start(tmp_path)
    fly_a_while(first)
    first.active = False  # (a mission load needs an inactive daemon)
    state = tmp_path / "state"
    before = (state / "progress.json").read_text()
    for name in ("mission.toml", "mission.toml.prev"):
        (state / name).unlink(missing_ok=True)
        (state / name).mkdir()
        (state / name / "x").write_text("x")
    fig13 = parse_scenario(FIG13.read_text(), str(FIG13))
    try:
        try:
            asyncio.run(first.load_mission(fig13, FIG13.read_text()))
        except ValueError as exc:
            assert "cannot save the mission" in str(exc) and "mission.toml" in str(exc)
            assert "nothing was changed" in str(exc)
        else:
            raise AssertionError("the load was taken")
        assert first.mission is not None and first.mission.name == "paper-fig11"
        assert (state / "progress.json").read_text() == before
        assert not (state / "progress.json.replaced").exists()
    finally:
        stop(first)
