"""What `ecops-sitl fly` hands its children: configs the daemon accepts, SITL arguments the SITL
accepts (heights above home from the scenario's AMSL altitudes), distinct free ports."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import load_config
from ecops.scenario import dump_scenario, mission_to_document, parse_scenario
from groundstation.cli import without_popups
from testbed.cli import build_parser
from testbed.fly import RESERVED_PORTS, Fly, FlyOptions, free_ports

ROOT = Path(__file__).resolve().parents[2]


def test_free_ports_are_distinct_and_never_the_well_known_ones() -> None:
    ports = free_ports(40)
    assert len(set(ports)) == 40
    assert not set(ports) & RESERVED_PORTS
    assert 14540 in RESERVED_PORTS and 14550 in RESERVED_PORTS


def test_children_get_valid_configs_and_heights_above_home(tmp_path: Path) -> None:
    src = ROOT / "scenarios" / "paper-fig11.toml"
    doc = mission_to_document(parse_scenario(src.read_bytes(), str(src)))
    doc["home"]["alt_m"] = 250.0  # a field on high ground: AMSL altitudes move up with it
    for v, height in zip(doc["vehicles"], (100.0, 130.0), strict=True):
        v["start"]["alt_m"] = 250.0 + height
    text = dump_scenario(doc)
    mission = parse_scenario(text, "high.toml")
    f = Fly(mission, text, tmp_path / "run", FlyOptions(speedup=7.0, team="t1"))
    f.prepare()
    ports = [p for v in f.vehicles.values() for p in (v.relay_port, v.mav_port, v.zenoh_port)]
    assert len(set(ports)) == len(ports) == 6
    for i, (vid, v) in enumerate(f.vehicles.items()):
        cfg = load_config(v.config)
        assert cfg.vehicle.id == vid and cfg.vehicle.team == "t1"
        assert cfg.mavlink.system_id == i + 1
        assert cfg.mavlink.url == f"udpin://127.0.0.1:{v.mav_port}"
        assert cfg.runtime.speedup == 7.0
        assert cfg.zenoh.listen == (f"tcp/127.0.0.1:{v.zenoh_port}",)
        assert len(cfg.zenoh.connect) == i  # each dials the ones started before it
        args = f._sitl_args(v)
        ns = build_parser().parse_args(args[3:])
        assert ns.command == "run" and ns.instance == i + 1 and ns.speedup == 7.0
        assert ns.home[2] == 250.0
        assert ns.start[2] == (100.0, 130.0)[i]  # height above home, not AMSL
        assert ns.out == [f"udpout:127.0.0.1:{v.relay_port}"]
        assert ns.tlog == tmp_path / "run" / f"{vid}.tlog"
    assert (tmp_path / "run" / "scenario.toml").read_text() == text
    f.events.close()  # type: ignore[union-attr]
    f.plans.close()  # type: ignore[union-attr]


def test_popups_are_held_back_from_the_mission() -> None:
    src = ROOT / "scenarios" / "paper-fig12.toml"
    mission = parse_scenario(src.read_bytes(), str(src))
    held = parse_scenario(without_popups(mission), "held")
    assert [t.id for t in held.targets] == ["t1", "t2"]
    assert held.vehicles == mission.vehicles and held.no_fly == mission.no_fly


def test_a_relative_run_dir_still_gives_the_daemons_their_key(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # `make demo` writes to runs/<scenario>: the daemon reads key_file relative to its config
    # file's directory, so the path fly writes must not be relative to the working directory.
    from companion.security import load_team_key

    src = ROOT / "scenarios" / "paper-fig13.toml"
    mission = parse_scenario(src.read_bytes(), str(src))
    monkeypatch.chdir(tmp_path)
    f = Fly(mission, src.read_text(), Path("runs") / "fig13", FlyOptions(speedup=5.0, team="t1"))
    f.prepare()
    try:
        for v in f.vehicles.values():
            cfg = load_config(v.config)
            assert cfg.security.key_file is not None and cfg.security.key_file.is_absolute()
            assert load_team_key(cfg.security, cfg.source) is not None
    finally:
        f.events.close()  # type: ignore[union-attr]
        f.plans.close()  # type: ignore[union-attr]


def test_children_get_negative_coordinates_in_a_form_no_parser_misreads(tmp_path: Path) -> None:
    # South and west of (0, 0) every coordinate is negative: `fly` attaches each value that may
    # start with a minus to its option (`--home=-33.45,...`), and the SITL reads it back.
    src = ROOT / "tests" / "integration" / "data" / "southwest-santiago.toml"
    mission = parse_scenario(src.read_bytes(), str(src))
    f = Fly(mission, src.read_text(), tmp_path / "run", FlyOptions(speedup=10.0))
    f.prepare()
    try:
        home = mission.home
        for v in f.vehicles.values():
            args = f._sitl_args(v)
            assert not [a for a in args if a[:1] == "-" and a[1:2].isdigit()], args
            ns = build_parser().parse_args(args[3:])
            assert ns.home == (home.lat, home.lon, home.alt_m, 0.0) and home.lon < 0 > home.lat
            start = v.spec.start
            assert ns.start == (start.lat, start.lon, start.alt_m - home.alt_m)
    finally:
        f.events.close()  # type: ignore[union-attr]
        f.plans.close()  # type: ignore[union-attr]


def test_a_relative_run_dir_gives_the_daemons_their_own_state_dir(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The daemon reads a relative state_dir from its config file's directory: `make demo`'s
    # runs/<scenario> once gave it runs/<scenario>/config/runs/<scenario>/state/<vehicle>.
    src = ROOT / "scenarios" / "paper-fig11.toml"
    mission = parse_scenario(src.read_bytes(), str(src))
    monkeypatch.chdir(tmp_path)
    f = Fly(mission, src.read_text(), Path("runs") / "fig11", FlyOptions(speedup=5.0))
    f.prepare()
    try:
        for vid, v in f.vehicles.items():
            cfg = load_config(v.config)
            assert cfg.runtime.state_dir == tmp_path / "runs" / "fig11" / "state" / vid
            assert cfg.runtime.state_dir.is_dir()
    finally:
        f.events.close()  # type: ignore[union-attr]
        f.plans.close()  # type: ignore[union-attr]


def test_a_run_dir_with_characters_toml_must_escape_gives_valid_configs(
        tmp_path: Path) -> None:
    """The daemons' configs are written by a TOML writer: a quote, a backslash or a '#' in the
    run directory's path used to end the string early (the daemon then refused its config)."""
    src = ROOT / "scenarios" / "paper-fig11.toml"
    mission = parse_scenario(src.read_bytes(), str(src))
    run = tmp_path / 'my "runs" \\ #1'
    f = Fly(mission, src.read_text(), run, FlyOptions(speedup=5.0))
    f.prepare()
    try:
        for vid, v in f.vehicles.items():
            cfg = load_config(v.config)
            assert cfg.runtime.state_dir == run.resolve() / "state" / vid
            assert cfg.security.key_file is not None and cfg.security.key_file.parent == (
                run.resolve() / "config")
    finally:
        f.events.close()  # type: ignore[union-attr]
        f.plans.close()  # type: ignore[union-attr]


# --- RUN_DIR: written new or empty; replaced only with --overwrite, only a run record --------

FIG13 = ROOT / "scenarios" / "paper-fig13.toml"


def _fly_cli(run_dir: Path, *extra: str) -> tuple[int, str, str]:
    """`ecops-sitl fly` in this process; every case here is refused before anything starts."""
    import contextlib
    import io

    from testbed.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["fly", str(FIG13), "--out", str(run_dir), "--quiet", *extra])
    return code, out.getvalue(), err.getvalue()


def _tree(root: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def _old_record(run_dir: Path) -> None:
    """What an earlier run of fig13 leaves: its record, its daemon's state, its logs."""
    from companion.state import Progress, StateDir

    mission = parse_scenario(FIG13.read_bytes(), str(FIG13))
    f = Fly(mission, FIG13.read_text(), run_dir, FlyOptions(speedup=5.0))
    f.prepare()
    f.event("started", vehicles="uav1")
    f.events.close()  # type: ignore[union-attr]
    f.plans.close()  # type: ignore[union-attr]
    state = StateDir(load_config(f.vehicles["uav1"].config).runtime.state_dir)
    state.save_mission(FIG13.read_text())
    state.save_progress(Progress(mission=mission.name, activated_mono_s=1.0,
                                 activated_unix_s=2.0, boot_id="b", visited={"t1": 50.0}))
    (run_dir / "uav1.tlog").write_bytes(b"\0" * 64)
    (run_dir / "logs" / "uav1-companion.log").write_text("the first run\n")


@pytest.mark.parametrize("content", ["notes.txt", "scenario.toml", "logs/", "state/uav1/"])
def test_a_non_empty_dir_that_is_no_run_record_is_refused(tmp_path: Path, content: str) -> None:
    run_dir = tmp_path / "mine"
    (run_dir / content).parent.mkdir(parents=True, exist_ok=True)
    if content.endswith("/"):
        (run_dir / content).mkdir(parents=True, exist_ok=True)
    else:
        (run_dir / content).write_text("keep me\n")
    before = _tree(run_dir)
    for extra in ((), ("--overwrite",)):
        code, out, err = _fly_cli(run_dir, *extra)
        assert code == 2 and out == "", (code, out, err)
        assert err.count("\n") == 1 and f"--out {run_dir}: not empty" in err, err
        assert _tree(run_dir) == before  # nothing written, nothing removed


def test_a_run_record_is_replaced_only_with_overwrite(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    _old_record(run_dir)
    before = _tree(run_dir)
    code, out, err = _fly_cli(run_dir)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert f"--out {run_dir}: holds a run record already (use --overwrite" in err
    assert _tree(run_dir) == before


def test_an_interrupted_runs_record_counts_as_a_record(tmp_path: Path) -> None:
    from testbed import rundir

    run_dir = tmp_path / "run"
    _old_record(run_dir)  # no summary.json: the run was killed
    assert not (run_dir / "summary.json").exists()
    with pytest.raises(rundir.RunDirError, match="holds a run record already"):
        rundir.check(run_dir, overwrite=False)
    rundir.check(run_dir, overwrite=True)


def test_overwrite_starts_clean_and_keeps_what_is_not_the_records(tmp_path: Path) -> None:
    from companion.state import StateDir
    from testbed import rundir

    run_dir = tmp_path / "run"
    _old_record(run_dir)
    (run_dir / "summary.json").write_text("{}\n")
    (run_dir / "uav9.tlog").write_bytes(b"\0")  # a vehicle of an earlier scenario
    (run_dir / "notes.txt").write_text("mine\n")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "precious").write_text("x\n")
    (run_dir / "state" / "link").symlink_to(outside)  # never followed
    rundir.check(run_dir, overwrite=True)
    removed = rundir.clear(run_dir)
    assert {"summary.json", "events.jsonl", "scenario.toml", "config", "logs", "state",
            "uav1.tlog", "uav9.tlog"} <= set(removed)
    assert sorted(p.name for p in run_dir.iterdir()) == ["notes.txt"]
    assert (outside / "precious").read_text() == "x\n"
    # the new run's daemon finds nothing of the former flight to restore
    mission = parse_scenario(FIG13.read_bytes(), str(FIG13))
    f = Fly(mission, FIG13.read_text(), run_dir, FlyOptions(speedup=5.0, overwrite=True))
    f.prepare()
    try:
        state = StateDir(load_config(f.vehicles["uav1"].config).runtime.state_dir)
        assert state.load_progress() is None
        assert state.load_mission(lambda text, source: text) is None
        assert (run_dir / "events.jsonl").read_text() == ""
        assert not (run_dir / "logs" / "uav1-companion.log").exists()
    finally:
        f.events.close()  # type: ignore[union-attr]
        f.plans.close()  # type: ignore[union-attr]


def test_overwrite_moves_all_of_the_record_or_none(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from testbed import rundir

    run_dir = tmp_path / "run"
    _old_record(run_dir)
    before = _tree(run_dir)
    real = os.rename

    def rename(src: object, dst: object) -> None:
        if Path(str(src)).name == "state":  # a rename the file system refuses half-way
            raise PermissionError(13, "Permission denied")
        real(src, dst)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(rundir.RunDirError, match=r"cannot replace the run record: state: "):
        rundir.clear(run_dir)
    monkeypatch.undo()
    assert _tree(run_dir) == before  # put back as it was, no trash left


def test_a_file_or_a_dangling_link_is_no_run_dir(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    code, _, err = _fly_cli(tmp_path / "f", "--overwrite")
    assert code == 2 and "exists and is not a directory" in err
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    code, _, err = _fly_cli(tmp_path / "dangling")
    assert code == 2 and "dangling symbolic link" in err


def test_fly_records_only_what_the_daemons_publish() -> None:
    """State, plan and event payloads go through the ground station's typed decoding before
    fly keeps, records or judges them; refused ones are counted by key."""
    from collections import Counter

    from testbed.fly import checked_payload

    refused: Counter[str] = Counter()
    good = b'{"vehicle": "uav1", "current_waypoint": 2, "active": true}'
    assert checked_payload("state", good, refused) == {
        "vehicle": "uav1", "current_waypoint": 2, "active": True}
    for junk in (b'{"vehicle": "uav1", "current_waypoint": "x"}', b"[" * 200_000, b"\xff",
                 b"[1, 2]", b'{"kind": "visited"}'):
        assert checked_payload("state", junk, refused) is None
    assert checked_payload("events", b'{"kind": "visited", "vehicle": "uav1", "target": "T1"}',
                           refused) == {"kind": "visited", "vehicle": "uav1", "target": "T1"}
    assert checked_payload("plan", b'{"vehicle": "uav1", "waypoints": [[91, 0]]}',
                           refused) is None
    assert refused == Counter({"state": 5, "plan": 1})
