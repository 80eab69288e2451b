"""Fuzzing the command lines (issue 8, malformed CLI arguments): `groundstation`, `ecops-sitl
run|fly` and `ecops-companion` given one bad argument among good ones exit 2 (78 for a
daemon config) with one line on stderr naming the option, nothing on stdout, no traceback,
and nothing applied: they fail before they open a network session or start a simulation.

Each argv is bad by construction (the bad value is checked against the option's own parser,
so a generated value that happens to be valid is never used), so no example ever gets as far
as talking to a team or flying; the commands run in this process.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from groundstation import cli as gs
from sitl import cli as sitl_cli
from tests.unit.fuzz_strategies import FUZZ_EXAMPLES

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = str(ROOT / "scenarios" / "paper-fig13.toml")


def _rejects(parse: Callable[[str], Any]) -> Callable[[str], bool]:
    def bad(text: str) -> bool:
        try:
            parse(text)
        except (argparse.ArgumentTypeError, ValueError):
            return True
        return False
    return bad


# A value the option's own type refuses: known traps, or any text it refuses.
_TRAPS = ["", "--", "nan", "inf", "-inf", "1e999", "abc", "1,2,3", ",", "0x10", " ", "-1",
          "1,", ",1", "1;2", "∞", "\x00", "1e-400,5", "adv\n", "p1\n"]


def test_ids_are_matched_whole() -> None:
    """`^...$` with re.match took "adv\n" ($ matches before a final newline)."""
    for text in ("adv\n", "p1\n", "t1\r", "\nt1"):
        assert _rejects(gs._ident)(text), repr(text)
    assert gs._ident("t1.b-2_c") == "t1.b-2_c"
    code, out, err = _run(gs.main, ["status", "--team", "adv\n"])
    _one_line_error(code, out, err, "groundstation")


def bad_values(parse: Callable[[str], Any]) -> st.SearchStrategy[str]:
    return (st.sampled_from(_TRAPS) | st.text(max_size=24)).filter(_rejects(parse))


# groundstation: (command words, option, its parser, other options that are fine)
GS_CASES: list[tuple[list[str], str, Callable[[str], Any], list[str]]] = [
    (["target", "add"], "--lat", gs._lat, ["--id", "p1", "--lon", "-92.14"]),
    (["target", "add"], "--lon", gs._lon, ["--id", "p1", "--lat", "37.75"]),
    (["target", "add"], "--id", gs._ident, ["--lat", "37.75", "--lon", "-92.14"]),
    (["target", "add"], "--reward", gs._number, ["--id", "p1", "--lat", "37.75", "--lon", "-92"]),
    (["target", "add"], "--window", gs._pair, ["--id", "p1", "--lat", "37.75", "--lon", "-92"]),
    (["target", "add"], "--velocity", gs._pair, ["--id", "p1", "--lat", "37.7", "--lon", "-92"]),
    (["activate"], "--vehicles", gs._ids, []),
    (["status"], "--timeout", gs._positive, ["--json"]),
    (["status"], "--lease-s", gs._positive, []),
    (["status"], "--team", gs._ident, []),
    (["watch"], "--interval", gs._positive, ["--duration", "1"]),
    (["mission", "load", SCENARIO], "--timeout", gs._positive, []),
]


def _run(main: Callable[[Sequence[str]], int], argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return code, out.getvalue(), err.getvalue()


def _one_line_error(code: int, out: str, err: str, prog: str, want: int = 2) -> None:
    assert code == want, (code, out, err)
    assert out == "", out
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith(prog), err
    assert "Traceback" not in err


@settings(max_examples=max(200, FUZZ_EXAMPLES // 20), deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(case=st.sampled_from(GS_CASES), data=st.data())
def test_groundstation_refuses_a_bad_argument_in_one_line(
        case: tuple[list[str], str, Callable[[str], Any], list[str]], data: st.DataObject) -> None:
    words, option, parse, others = case
    value = data.draw(bad_values(parse))
    argv = [*words, *others, f"{option}={value}"]
    code, out, err = _run(gs.main, argv)
    _one_line_error(code, out, err, "groundstation")


@settings(max_examples=100, deadline=None)
@given(junk=st.lists(st.sampled_from(["--bogus", "-x", "target", "remove", "mission", "unload",
                                      "--lat", "--json=1", "status", "add"]), max_size=4))
def test_groundstation_refuses_unknown_commands_and_options(junk: list[str]) -> None:
    argv = [*junk, "--no-such-option"]
    code, out, err = _run(gs.main, argv)
    _one_line_error(code, out, err, "groundstation")


SITL_RUN_CASES: list[tuple[str, Callable[[str], Any]]] = [
    ("--home", sitl_cli.parse_home), ("--start", sitl_cli.parse_start),
    ("--wind", sitl_cli.parse_wind), ("--controller", sitl_cli._controller),
    ("--failsafe-timeout", sitl_cli._positive), ("--cruise-speed", sitl_cli._positive),
    ("--wp-radius", sitl_cli._positive), ("--duration", sitl_cli._positive),
    ("--dropout", sitl_cli._dropout),
]


def _float_outside(lo: float, hi: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        x = float(text)
        if not lo <= x < hi:
            raise ValueError(text)
        return x
    return parse


@settings(max_examples=max(150, FUZZ_EXAMPLES // 30), deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(case=st.sampled_from(SITL_RUN_CASES), data=st.data())
def test_sitl_run_refuses_a_bad_argument_before_it_flies(
        case: tuple[str, Callable[[str], Any]], data: st.DataObject) -> None:
    option, parse = case
    value = data.draw(bad_values(parse))
    code, out, err = _run(sitl_cli.main, ["run", "--out", "udpout:127.0.0.1:9",
                                          f"{option}={value}"])
    _one_line_error(code, out, err, "ecops-sitl")


@settings(max_examples=60, deadline=None)
@given(option=st.sampled_from(["--speedup", "--loss-pct", "--instance", "--mission-capacity"]),
       value=st.sampled_from(["-1", "0", "nan", "inf", "100", "251", "-5", "1e9", "x"]))
def test_sitl_run_range_checks(option: str, value: str) -> None:
    ok = {"--speedup": _float_outside(1e-300, math.inf), "--loss-pct": _float_outside(0.0, 100.0),
          "--instance": lambda t: int(t) if 1 <= int(t) <= 250 else int("x"),
          "--mission-capacity": lambda t: int(t) if 1 <= int(t) <= 10_000 else int("x")}[option]
    if not _rejects(ok)(value):
        return  # a valid value: it would fly
    code, out, err = _run(sitl_cli.main, ["run", "--out", "udpout:127.0.0.1:9",
                                          f"{option}={value}"])
    _one_line_error(code, out, err, "ecops-sitl")


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--speedup", "--time-limit", "--hold"]), data=st.data())
def test_sitl_fly_refuses_a_bad_argument_before_it_starts_anything(
        tmp_path: Path, option: str, data: st.DataObject) -> None:
    value = data.draw(bad_values(sitl_cli._positive))
    run_dir = tmp_path / "run"
    code, out, err = _run(sitl_cli.main, ["fly", SCENARIO, "--out", str(run_dir),
                                          f"{option}={value}"])
    _one_line_error(code, out, err, "ecops-sitl")
    assert not run_dir.exists()  # nothing written, nothing started


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.text(min_size=1, max_size=12).filter(lambda s: "/" not in s and "\x00" not in s))
def test_companion_names_a_missing_config_and_exits_78(tmp_path: Path, name: str) -> None:
    from companion import cli as comp

    path = tmp_path / f"missing-{name}.toml"
    code, out, err = _run(comp.main, ["--config", str(path)])
    _one_line_error(code, out, err, "ecops-companion", want=78)
    assert "missing-" in err
