"""When `ecops-sitl fly` calls a run done ("all_home"): every target seen visited (or nobody with
anything left to do) and every aircraft back inside the home circle — decided far enough inside
the record's 200 m that the tlog's last sample agrees. A running daemon whose plan still goes to
one of its tasks is not done wherever it is (runs ended with an aircraft crossing home on its
way to a target another aircraft had flown over, and with one that had just bought it); one
holding a task its plan skips is done once all have stayed home a while; and every one must
have stayed inside for `HOME_HOLD_S` (a fixed wing arriving swings out before it holds)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from ecops.scenario import parse_scenario
from groundstation.record import HOME_RADIUS_M
from testbed.fly import HOME_ARRIVED_M, HOME_HOLD_S, HOME_SETTLE_S, Fly, FlyOptions, Vehicle
from testbed.relay import Fix

ROOT = Path(__file__).resolve().parents[2]


def fly_at(tmp_path: Path) -> tuple[Fly, dict[str, SimpleNamespace]]:
    text = (ROOT / "scenarios" / "paper-fig11.toml").read_text()
    mission = parse_scenario(text, "fig11")
    f = Fly(mission, text, tmp_path, FlyOptions(progress=False, pictures=False))
    f.pending_events = []
    relays = {}
    for spec in mission.vehicles:
        v = Vehicle(spec, 0, 0, 0, tmp_path / f"{spec.id}.toml", departed=True)
        v.companion = SimpleNamespace(alive=lambda: True)  # type: ignore[assignment]
        relays[spec.id] = SimpleNamespace(fix=None, blacked_out=False)
        v.relay = relays[spec.id]  # type: ignore[assignment]
        f.vehicles[spec.id] = v
    f.visited = {t.id: mission.vehicles[0].id for t in mission.targets}
    return f, relays


def put(f: Fly, relays: dict[str, SimpleNamespace], vid: str, north_m: float) -> None:
    lat, lon = f.mission.frame.to_geo([north_m, 0.0])
    relays[vid].fix = Fix(0.0, 0.0, float(lat), float(lon), 100.0, 0.0, 0.0)


def test_done_once_all_stayed_home_when_nobody_flies_for_anything(tmp_path: Path) -> None:
    f, relays = fly_at(tmp_path)
    for vid in f.vehicles:
        put(f, relays, vid, 100.0)
    assert not f._all_home(120.0)
    assert f._all_home(120.0 + HOME_HOLD_S)


def test_an_aircraft_swinging_out_of_its_loiter_entry_is_not_home_yet(tmp_path: Path) -> None:
    """Arriving at its loiter point a fixed wing swings out past the circle before it holds: a
    run ended inside the radius live and was judged 228 m out at its last sample."""
    f, relays = fly_at(tmp_path)
    for vid in f.vehicles:
        put(f, relays, vid, 100.0)
    assert not f._all_home(100.0)
    put(f, relays, "uav1", HOME_RADIUS_M + 28.0)  # swung out
    assert not f._all_home(100.0 + HOME_HOLD_S)
    put(f, relays, "uav1", 90.0)  # holding: the wait starts again
    assert not f._all_home(110.0 + HOME_HOLD_S)
    assert f._all_home(110.0 + 2 * HOME_HOLD_S)


def test_decided_inside_the_records_radius(tmp_path: Path) -> None:
    assert HOME_ARRIVED_M < HOME_RADIUS_M - 20.0  # 22 m/s for a telemetry period, and more
    f, relays = fly_at(tmp_path)
    for vid in f.vehicles:
        put(f, relays, vid, 100.0)
    put(f, relays, "uav2", 0.5 * (HOME_ARRIVED_M + HOME_RADIUS_M))
    assert not f._all_home(120.0)
    put(f, relays, "uav2", HOME_ARRIVED_M - 1.0)
    assert not f._all_home(121.0)
    assert f._all_home(121.0 + HOME_HOLD_S)


def test_a_daemon_whose_plan_goes_to_a_task_is_not_done_wherever_it_is(tmp_path: Path) -> None:
    f, relays = fly_at(tmp_path)
    for vid in f.vehicles:
        put(f, relays, vid, 100.0)
    # another aircraft passed over t3; uav2's plan goes there (it is crossing home)
    f.vehicles["uav2"].state = {"tasks": ["t3"], "plan": {"order": ["t3"], "J": 80.0}}
    for t in range(300, 300 + 5 * int(HOME_SETTLE_S)):
        assert not f._all_home(float(t)), t
    # ...also once t3 is in the committed part (uploaded), which the evolving order leaves out
    f.vehicles["uav2"].state = {"tasks": ["t3"], "plan": {"order": [], "committed": ["t3"]}}
    assert not f._all_home(300.0 + 6 * HOME_SETTLE_S)
    f.vehicles["uav2"].state = {"tasks": [], "visited": ["t3"],  # it visited t3
                                "plan": {"order": [], "J": -1.0}}
    assert not f._all_home(600.0)
    assert f._all_home(600.0 + HOME_HOLD_S)


def test_a_daemon_holding_a_task_its_plan_skips_is_done_once_all_stayed_home(
        tmp_path: Path) -> None:
    f, relays = fly_at(tmp_path)
    for vid in f.vehicles:
        put(f, relays, vid, 100.0)
    # just bought t3: its plan has not taken it up yet (a trade at 331 s, plan at 332 s)
    f.vehicles["uav2"].state = {"tasks": ["t3"], "plan": {"order": [], "J": -4.1}}
    assert not f._all_home(300.0)
    assert not f._all_home(300.0 + HOME_SETTLE_S - 1.0)
    put(f, relays, "uav2", 600.0)  # away from home: the wait starts again when it is back
    assert not f._all_home(300.0 + HOME_SETTLE_S + 1.0)
    put(f, relays, "uav2", 50.0)  # back, circling with a task it skips: it gave up on it
    assert not f._all_home(400.0)
    assert f._all_home(400.0 + HOME_SETTLE_S)


def test_not_done_while_a_target_is_unvisited_and_someone_has_work(tmp_path: Path) -> None:
    f, relays = fly_at(tmp_path)
    for vid in f.vehicles:
        put(f, relays, vid, 100.0)
    f.visited.pop(next(iter(f.visited)))
    f.vehicles["uav1"].state = {"tasks": ["t1"]}
    assert not f._all_home(1000.0)
    assert not f._all_home(1000.0 + 2 * HOME_SETTLE_S)
    f.vehicles["uav1"].state = {"tasks": []}  # nobody has anything left: done (idle)...
    t = 1000.0 + 2 * HOME_SETTLE_S
    assert not f._all_home(t)  # ...once nobody has taken up what uav1 let go of
    assert f._all_home(t + HOME_SETTLE_S)


def test_not_done_while_a_task_goes_from_one_owner_to_another(tmp_path: Path) -> None:
    """Every target seen visited (a dead daemon's aircraft flew over t3), all home, and uav1
    sells t3 to uav2: uav1's state drops it a second before uav2's has it. A run ended in that
    second, and nobody visited t3."""
    f, relays = fly_at(tmp_path)
    for vid in f.vehicles:
        put(f, relays, vid, 100.0)
    f.vehicles["uav1"].state = {"tasks": ["t3"], "plan": {"order": [], "J": -4.1}}
    for t in range(400, 400 + int(HOME_SETTLE_S)):
        assert not f._all_home(float(t))
    f.vehicles["uav1"].state = {"tasks": [], "visited": ["t1"], "plan": {"order": []}}
    assert not f._all_home(441.0)  # sold, and uav2's state does not say so yet
    f.vehicles["uav2"].state = {"tasks": ["t3"], "plan": {"order": ["t3"], "J": 80.0}}
    for t in range(442, 442 + 3 * int(HOME_SETTLE_S)):
        assert not f._all_home(float(t))  # its plan goes there
    f.vehicles["uav2"].state = {"tasks": [], "visited": ["t3"], "plan": {"order": []}}
    assert not f._all_home(600.0)  # visited: nothing handed over, home once all stayed
    assert f._all_home(600.0 + HOME_HOLD_S)
