"""`ecops-sitl fly` and `partition` events before anything starts: the groups played, the checks
the scenario parser cannot make (exit 2, one line, nothing started), and the wiring in
namespaces (configs the daemon accepts, observer links for the ground station)."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import load_config
from ecops.mission import Mission
from ecops.scenario import dump_scenario, mission_to_document, parse_scenario
from testbed import netpart
from testbed.fly import EXIT_USAGE, Fly, FlyOptions, check_partitions, fly, partition_groups

ROOT = Path(__file__).resolve().parents[2]
FIG11 = ROOT / "scenarios" / "paper-fig11.toml"


def three_vehicles(events: list[dict[str, object]]) -> tuple[str, Mission]:
    doc = mission_to_document(parse_scenario(FIG11.read_bytes(), str(FIG11)))
    third = dict(doc["vehicles"][1])
    third["id"] = "uav3"
    doc["vehicles"].append(third)
    doc["events"] = events
    text = dump_scenario(doc)
    return text, parse_scenario(text, "three.toml")


def test_groups_vehicle_form_and_leftovers() -> None:
    _, m = three_vehicles([
        {"at_s": 10.0, "kind": "partition", "vehicle": "uav2", "duration_s": 5.0},
        {"at_s": 20.0, "kind": "partition", "groups": [["uav3"], ["uav1"]], "duration_s": 5.0},
        {"at_s": 30.0, "kind": "partition", "groups": [["uav3", "uav1"], ["uav2"]],
         "duration_s": 5.0}])
    assert [partition_groups(m, e) for e in m.events] == [
        [["uav2"], ["uav1", "uav3"]], [["uav3"], ["uav1"], ["uav2"]],
        [["uav3", "uav1"], ["uav2"]]]
    assert check_partitions(m) is None


def test_overlapping_partitions_and_a_lone_vehicle_are_refused(tmp_path: Path) -> None:
    text, m = three_vehicles([
        {"at_s": 10.0, "kind": "partition", "vehicle": "uav2", "duration_s": 30.0},
        {"at_s": 20.0, "kind": "partition", "vehicle": "uav1", "duration_s": 5.0}])
    problem = check_partitions(m)
    assert problem is not None and "events[1].at_s" in problem and "overlap" in problem
    code, summary = fly(m, text, tmp_path / "run", FlyOptions())
    assert (code, summary) == (EXIT_USAGE, None)
    assert not (tmp_path / "run").exists()  # nothing started, nothing written

    doc = mission_to_document(parse_scenario(FIG11.read_bytes(), str(FIG11)))
    doc["vehicles"] = doc["vehicles"][:1]
    doc["events"] = [{"at_s": 10.0, "kind": "partition", "vehicle": "uav1", "duration_s": 5.0}]
    lone = parse_scenario(dump_scenario(doc), "lone.toml")
    problem = check_partitions(lone)
    assert problem is not None and "two groups" in problem and "\n" not in problem


@pytest.mark.skipif(netpart.unavailable_reason() is not None,
                    reason=f"netpart: {netpart.unavailable_reason()}")
def test_in_namespaces_daemons_listen_on_both_links_and_dial_earlier_peers(
        tmp_path: Path) -> None:
    text, m = three_vehicles([
        {"at_s": 10.0, "kind": "partition", "vehicle": "uav2", "duration_s": 5.0}])
    f = Fly(m, text, tmp_path / "run", FlyOptions(team="t1"))
    try:
        f.prepare()
        topo = f.topo
        assert topo is not None
        for i, (vid, v) in enumerate(f.vehicles.items()):
            cfg = load_config(v.config)
            assert cfg.mavlink.url == f"udpin://127.0.0.1:{v.mav_port}"  # its own loopback
            assert cfg.zenoh.listen == (f"tcp/{topo.address(vid)}:{v.zenoh_port}",
                                        f"tcp/{topo.observer_address(vid)}:{v.zenoh_port}")
            earlier = list(f.vehicles.values())[:i]
            assert cfg.zenoh.connect == tuple(f"tcp/{topo.address(u.id)}:{u.zenoh_port}"
                                              for u in earlier)
            assert f._gs_endpoint(v) == f"tcp/{topo.observer_address(vid)}:{v.zenoh_port}"
            assert f._inside(v, ["x"])[:4] == ["ip", "netns", "exec", topo.netns(vid)]
        run_id = topo.run_id
    finally:
        f.shut_down()
    assert f.topo is None
    links = netpart._links()
    assert not [n for n in links if run_id in n]
