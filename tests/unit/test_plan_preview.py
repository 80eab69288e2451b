"""`groundstation plan` and `ecops.preview`: the SPEC 5.3 contract on the paper scenarios."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from ecops.mission import Mission
from ecops.preview import PreviewConfig, plan_mission
from ecops.scenario import parse_scenario
from groundstation import cli
from groundstation.plan import main as plan_main

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
FIG11 = SCENARIOS / "paper-fig11.toml"
LIGHT = PreviewConfig(polish_generations=30)


def _mission(name: str) -> Mission:
    path = SCENARIOS / f"{name}.toml"
    return parse_scenario(path.read_bytes(), str(path))


def _check_contract(mission: Mission, obj: dict[str, object]) -> None:
    assert obj["scenario"] == mission.name
    assignments = obj["assignments"]
    routes = obj["routes"]
    objective = obj["objective"]
    assert isinstance(assignments, dict) and isinstance(routes, dict)
    assert isinstance(objective, dict)
    ids = sorted(v.id for v in mission.vehicles)
    assert sorted(assignments) == ids and sorted(routes) == ids
    known = sorted(t.id for t in mission.targets if not t.is_popup)
    assert sorted(t for ts in assignments.values() for t in ts) == known  # each exactly once
    per = objective["per_vehicle"]
    assert objective["J"] == pytest.approx(sum(per.values()), abs=1e-2)
    assert isinstance(obj["planning_time_s"], float)
    field = Polygon(mission.field_ne)
    nofly = [Polygon(z.polygon_ne) for z in mission.no_fly]
    for v, pts in routes.items():
        ll = np.asarray(pts, float)
        ne = mission.frame.to_local(ll[:, 0], ll[:, 1])
        spec = mission.vehicle(v)
        assert np.linalg.norm(ne[0] - np.asarray(spec.start_ne)) < 1.0  # from the start...
        assert np.linalg.norm(ne[-1] - np.asarray(mission.home_ne)) < 1.0  # ... to home
        steps = np.linalg.norm(np.diff(ne, axis=0), axis=1)
        assert steps.max() <= 20.0
        line = LineString(ne)
        assert field.contains(line), v
        assert all(not line.intersects(z) for z in nofly), v
        for t in assignments[v]:  # the route passes each of its targets
            tgt = np.asarray(mission.target(t).position_ne)
            assert np.linalg.norm(ne - tgt, axis=1).min() <= mission.visit_radius_m


@pytest.mark.heavy
def test_fig11_preview_keeps_the_contract_and_is_repeatable() -> None:
    mission = _mission("paper-fig11")
    a = plan_mission(mission, 3, config=LIGHT)
    assert a.converged
    obj = a.to_json()
    _check_contract(mission, obj)
    assert all(a.plans[v].feasible for v in a.plans)
    b = plan_mission(mission, 3, config=LIGHT).to_json()
    assert json.dumps(b, sort_keys=True) == json.dumps(obj, sort_keys=True)


def test_fig12_popup_is_left_out() -> None:
    mission = _mission("paper-fig12")
    popups = {t.id for t in mission.targets if t.is_popup}
    assert popups
    obj = plan_mission(mission, 0, config=LIGHT).to_json()
    _check_contract(mission, obj)
    assignments = obj["assignments"]
    assert isinstance(assignments, dict)
    assert not popups & {t for ts in assignments.values() for t in ts}


def test_cli_json_out_and_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, png = tmp_path / "plan.json", tmp_path / "plan.png"
    rc = cli.main(["plan", str(FIG11), "--seed", "1", "--json", "--out", str(out),
                   "--png", str(png), "--budget-s", "60"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == printed
    _check_contract(_mission("paper-fig11"), printed)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*"))  # no temporary files left


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["missing.toml"], "missing.toml"),
        (["BAD", "--seed", "-1"], "seed"),
        (["BAD", "--budget-s", "nan"], "budget"),
        (["BAD"], "vehicles[0].cruise_speed_mps"),
        ([str(FIG11), "--out", "/nonexistent/dir/plan.json"], "--out"),
        ([], "scenario"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(FIG11.read_text().replace("cruise_speed_mps = 18.0", "cruise_speed_mps = -5",
                                             1))
    argv = [str(bad) if a == "BAD" else a for a in args]
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(plan_main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and "Traceback" not in err
    if needle.startswith("vehicles"):
        assert str(bad) in err and "-5" in err


def test_route_spacing_constant_matches_the_spec() -> None:
    from ecops.preview import ROUTE_STEP_M

    assert ROUTE_STEP_M <= 20.0
    # chord error of a ROUTE_STEP_M chord on the tightest turn of the paper's aircraft
    assert 60.0 - math.sqrt(60.0**2 - (ROUTE_STEP_M / 2) ** 2) < 2.0


@pytest.mark.heavy
def test_a_mission_at_the_edges_of_the_bounds_plans_to_finite_numbers() -> None:
    """Every numeric key at its largest allowed value (ecops.limits) still plans: no overflow
    in the planner's sample counts (endurance 1e308 used to raise OverflowError there)."""
    text = FIG11.read_text()
    for old, new in (("endurance_s = 3600.0", "endurance_s = 86400.0"),
                     ("reward = 100.0", "reward = 1e9"), ("vehicle_value = 500.0",
                                                          "vehicle_value = 1e9"),
                     ("fuel_value = 50.0", "fuel_value = 1e9"),
                     ("time_limit_s = 900.0", "time_limit_s = 86400.0"),
                     ("radius_m = 180.0", "radius_m = 50000.0"),
                     ("sigma_m = 50.0", "sigma_m = 50000.0"),
                     ("visit_radius_m = 50.0", "visit_radius_m = 5000.0")):
        assert old in text
        text = text.replace(old, new)
    mission = parse_scenario(text, "edges.toml")
    obj = plan_mission(mission, 1, config=LIGHT).to_json()
    assert math.isfinite(obj["objective"]["J"])
    assert sorted(t for ts in obj["assignments"].values() for t in ts) == ["t1", "t2", "t3"]


@pytest.mark.parametrize(("old", "new", "needle"), [
    ("reward = 100.0", "reward = 2e9", "targets[0].reward = 2000000000.0: must be <= 1e+09"),
    ("endurance_s = 3600.0", "endurance_s = 1e308", "vehicles[0].endurance_s = 1e+308"),
    ("visit_radius_m = 50.0", "visit_radius_m = 1e308", "visit_radius_m = 1e+308"),
])
def test_values_the_market_or_planner_cannot_take_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, needle: str
) -> None:
    """These passed the parser and ended in a traceback (TaskSpec, planner OverflowError)."""
    bad = tmp_path / "bad.toml"
    bad.write_text(FIG11.read_text().replace(old, new, 1))
    assert plan_main([str(bad), "--json", "--budget-s", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and "Traceback" not in err, err


def _random_mission(n_vehicles: int, n_targets: int) -> Mission:
    from bench.scenario_gen import random_scenario
    from ecops.scenario import dump_scenario

    doc = random_scenario(np.random.default_rng(14), n_vehicles, n_targets, 0, 0,
                          field_size_m=(5000.0, 5000.0), name="budget")
    return parse_scenario(dump_scenario(doc).encode(), "budget.toml")


def test_the_budget_stops_value_queries_once_the_clock_has_passed_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A clock that runs one second per value query: the preview must hand out no query once
    # 25 s have passed, not finish the simulated second (hundreds of queries) it was in.
    from ecops.planner import VehiclePlanner

    mission = _random_mission(4, 12)
    now = [0.0]
    real = VehiclePlanner.value_of

    def one_second_each(self: VehiclePlanner, task_ids: frozenset[str]) -> float:
        now[0] += 1.0
        return real(self, task_ids)

    monkeypatch.setattr(VehiclePlanner, "value_of", one_second_each)
    preview = plan_mission(mission, 0, config=LIGHT, budget_s=25.0, clock=lambda: now[0])
    assert now[0] <= 25.0
    assert not preview.converged
    obj = preview.to_json()
    # Nothing lost: each known target is planned (visited or skipped) by one vehicle, or
    # listed as not yet allocated.
    assignments, skipped, unassigned = obj["assignments"], obj["skipped"], obj["unassigned"]
    assert isinstance(assignments, dict) and isinstance(skipped, dict)
    assert isinstance(unassigned, list)
    held = [t for v in assignments for t in (*assignments[v], *skipped[v])]
    known = sorted(t.id for t in mission.targets if not t.is_popup)
    assert sorted(held + unassigned) == known



def test_a_team_of_8_allocates_48_targets_within_a_work_budget(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Issue 14's case (8 UAVs, 48 targets, 9 x 9 km): the clock counts scored candidate
    # plans (1 ms each), not seconds, so the budget is a work count. 12,000 candidates are
    # about two value queries per target and vehicle: enough for every target to be
    # allocated (the old auction spent them before a single award).
    from bench.scenario_gen import random_scenario
    from ecops.planner import VehiclePlanner
    from ecops.scenario import dump_scenario

    doc = random_scenario(np.random.default_rng(14), 8, 48, 0, 0,
                          field_size_m=(9000.0, 9000.0), name="preview-8x48")
    mission = parse_scenario(dump_scenario(doc).encode(), "preview-8x48.toml")
    scored = [0]
    real = VehiclePlanner._evaluate_all

    def counted(self: VehiclePlanner, g: object, table: object) -> object:
        scored[0] += g.size  # type: ignore[attr-defined]
        return real(self, g, table)  # type: ignore[arg-type]

    monkeypatch.setattr(VehiclePlanner, "_evaluate_all", counted)
    preview = plan_mission(mission, 3, config=PreviewConfig(polish_generations=0),
                           budget_s=12.0, clock=lambda: scored[0] * 1e-3)
    assert scored[0] <= 12_000 + 2_000  # the budget bounds the work (one query may finish)
    assert preview.unassigned == ()
    held = sorted(t for v in preview.assignments
                  for t in (*preview.assignments[v], *preview.skipped[v]))
    assert held == sorted(t.id for t in mission.targets)


def test_the_budget_counts_the_process_start_up(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # `groundstation plan --budget-s` bounds the command's wall time: the interpreter's
    # start-up and imports before `main` (0.6 s on the loaded machine, 12 % of `--budget-s 5`)
    # count. Run as the command (argv from sys.argv), a process already older than its budget
    # hands out no value query at all; a call inside a long-lived process (a test, a tool)
    # counts from the call.
    from ecops.planner import VehiclePlanner
    from groundstation import plan

    assert 0.0 <= plan.process_age_s() <= plan.process_age_s()
    queries = [0]
    real = VehiclePlanner.value_of

    def counted(self: VehiclePlanner, task_ids: frozenset[str]) -> float:
        queries[0] += 1
        return real(self, task_ids)

    monkeypatch.setattr(VehiclePlanner, "value_of", counted)
    monkeypatch.setattr(plan, "process_age_s", lambda: 6.0)
    mission = _mission("paper-fig11")
    known = sorted(t.id for t in mission.targets if not t.is_popup)
    # as `python -m groundstation.plan` and as `groundstation plan`
    for prog, entry in (([], plan_main), (["plan"], cli.main)):
        queries[0] = 0
        monkeypatch.setattr(sys, "argv", ["groundstation", *prog, str(FIG11), "--json",
                                          "--budget-s", "5"])
        assert entry(None) == 0
        obj = json.loads(capsys.readouterr().out)
        assert queries[0] == 0, prog
        assert sorted(obj["unassigned"]) == known, prog
    # called with its arguments in a process that is long past the budget: from the call
    monkeypatch.setattr(plan, "process_age_s", lambda: 1e6)
    queries[0] = 0
    assert cli.main(["plan", str(FIG11), "--json", "--budget-s", "5"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert queries[0] > 0 and not obj["unassigned"], obj["unassigned"]
    # and an explicit start is taken as given
    queries[0] = 0
    assert plan_main([str(FIG11), "--json", "--budget-s", "5"],
                     started_s=time.monotonic() - 6.0) == 0
    assert queries[0] == 0
