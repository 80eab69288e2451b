"""Fuzzing the command lines (issue 8, malformed CLI arguments): `groundstation`, `ecops-sitl
run|fly` and `ecops-companion` given one bad argument among good ones exit 2 (78 for a
daemon config) with one line on stderr naming the option, nothing on stdout, no traceback,
and nothing applied: they fail before they open a network session or start a simulation.

Each argv is bad by construction (the bad value is checked against the option's own parser,
so a generated value that happens to be valid is never used), so no example ever gets as far
as talking to a team or flying; the commands run in this process.

And what `status` and `watch` print from what the network brings: any state payload either is
refused by its decoder or renders as a table row and a `--json` document, never an exception
(`current_waypoint: "x"` was a `ValueError` in the table, issue 13).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from companion import wire
from groundstation import cli as gs
from groundstation.status import groundstation_note, status_document, status_table
from sitl import cli as sitl_cli
from testbed import cli as testbed_cli
from tests.unit.fuzz_strategies import FUZZ_EXAMPLES, SAMPLE_STATE, hostile_json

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
    (["status"], "--timeout", gs._WAIT_S, ["--json"]),
    (["status"], "--lease-s", gs._seconds(0.5, 60.0, lo_open=False), []),
    (["status"], "--team", gs._ident, []),
    (["watch"], "--interval", gs._WAIT_S, ["--duration", "1"]),
    (["watch"], "--map-every", gs._WAIT_S, ["--duration", "1"]),
    (["mission", "load", SCENARIO], "--timeout", gs._WAIT_S, []),
]


def test_waits_past_their_bounds_are_named_before_any_network() -> None:
    """`watch --interval 1e308` showed one table, then time.sleep overflowed (a traceback);
    `--lease-s 1e308` failed in zenoh with a line that named neither option nor value."""
    for argv, option in ((["watch", "--interval", "1e308"], "--interval"),
                         (["watch", "--map-every", "1e308"], "--map-every"),
                         (["status", "--timeout", "1e308"], "--timeout"),
                         (["status", "--lease-s", "1e308"], "--lease-s"),
                         (["status", "--lease-s", "0.1"], "--lease-s")):
        code, out, err = _run(gs.main, [*argv, "--connect", "tcp/127.0.0.1:9"])
        _one_line_error(code, out, err, "groundstation")
        assert f"argument {option}: expected seconds in" in err, err


def test_target_add_applies_a_scenarios_bounds_without_one() -> None:
    """Without --scenario, `target add --reward 2e9` (or a window past a day, a target at
    1e5 m/s) went to the team, and with no team said only that it was unreachable."""
    base = ["target", "add", "--id", "p1", "--lat", "37.75", "--lon", "-92.14",
            "--connect", "tcp/127.0.0.1:9", "--timeout", "1"]
    for extra, needle in ((["--reward", "2e9"], "--reward 2e+09: must be <= 1e+09"),
                          (["--window", "0,1e308"], "END_S must be <= 86400 s"),
                          (["--velocity", "1e5,0"], "target speed 100000 m/s is over")):
        code, out, err = _run(gs.main, [*base, *extra])
        _one_line_error(code, out, err, "groundstation")
        assert needle in err, err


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
    ("--failsafe-timeout", sitl_cli.bounded("failsafe timeout", sitl_cli.SIM_TIME)),
    ("--cruise-speed", sitl_cli.bounded("cruise speed", sitl_cli.CRUISE_SPEED)),
    ("--wp-radius", sitl_cli.bounded("waypoint radius", sitl_cli.RADIUS)),
    ("--endurance", sitl_cli.bounded("endurance", sitl_cli.ENDURANCE)),
    ("--duration", sitl_cli.positive),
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


# The aircraft's numbers, each in the word that carries it. Before they were bounded as a
# scenario's are (ecops.limits), `--cruise-speed 1e308`, `--loiter-radius 1e308`,
# `--endurance 1e308` and an ALT_M of 1e308 in --home or --start passed their parsers and then
# ended the SITL with a traceback (NaN to int, MAVLink fields that cannot pack them).
AIRCRAFT_WORDS = ["--cruise-speed={}", "--loiter-radius={}", "--wp-radius={}", "--rtl-alt={}",
                  "--endurance={}", "--failsafe-timeout={}", "--home=37.74,-92.14,{},0",
                  "--start=37.74,-92.14,{}", "--home=-35.36,149.16,584,{}"]
_NUMBER_WORDS = (st.sampled_from(["1e308", "-1e308", "1e20", "1e6", "99999", "86400", "86401",
                                  "9000", "5000", "5001", "100", "100.5", "10", "1", "0.5",
                                  "1e-300", "0", "-0.0", "-1", "nan", "inf"])
                 | st.floats().map(repr) | st.integers(-(10**12), 10**12).map(str))


@settings(max_examples=max(60, FUZZ_EXAMPLES // 2), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(word=st.sampled_from(AIRCRAFT_WORDS), value=_NUMBER_WORDS)
def test_sitl_run_flies_what_its_parser_takes_or_refuses_it_in_one_line(word: str,
                                                                        value: str) -> None:
    """Whatever the SITL's parser takes, the simulation runs with (3 s of sim time, as fast as
    the CPU goes): no value gets past the command line to fail in the model."""
    import signal

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        code, out, err = _run(sitl_cli.main, ["run", "--max-speed", "--duration", "3",
                                              "--out", "udpout:127.0.0.1:9",
                                              word.format(value)])
    finally:  # the SITL installs its own (stop at the next step): give pytest its own back
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    if code != 0:
        _one_line_error(code, out, err, "ecops-sitl")


def test_aircraft_numbers_past_their_bounds_are_named_not_raised() -> None:
    for word, needle in (("--cruise-speed=1e308", "cruise speed must be <= 100 m/s"),
                         ("--loiter-radius=1e308", "loiter radius must be <= 5000 m"),
                         ("--endurance=1e308", "endurance must be <= 86400 s"),
                         ("--start=37.74,-92.14,1e308", "start altitude above home must be <="),
                         ("--home=-35.36,149.16,1e308,0", "home elevation ALT_M must be <= 9000")):
        code, out, err = _run(sitl_cli.main, ["run", "--out", "udpout:127.0.0.1:9", word])
        _one_line_error(code, out, err, "ecops-sitl")
        assert needle in err, err


@settings(max_examples=60, deadline=None)
@given(option=st.sampled_from(["--speedup", "--loss-pct", "--instance", "--mission-capacity"]),
       value=st.sampled_from(["-1", "0", "nan", "inf", "100", "251", "-5", "1e9", "x"]))
def test_sitl_run_range_checks(option: str, value: str) -> None:
    ok = {"--speedup": _float_outside(1e-300, math.inf), "--loss-pct": _float_outside(0.0, 100.0),
          "--instance": lambda t: int(t) if 1 <= int(t) <= 250 else int("x"),
          "--mission-capacity": lambda t: int(t) if 1 <= int(t) <= 10_000 else int("x")}[option]
    assume(_rejects(ok)(value))  # a valid value would fly
    code, out, err = _run(sitl_cli.main, ["run", "--out", "udpout:127.0.0.1:9",
                                          f"{option}={value}"])
    _one_line_error(code, out, err, "ecops-sitl")


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--speedup", "--time-limit", "--hold"]), data=st.data())
def test_sitl_fly_refuses_a_bad_argument_before_it_starts_anything(
        tmp_path: Path, option: str, data: st.DataObject) -> None:
    parse = (sitl_cli.positive if option == "--speedup"
             else sitl_cli.bounded(option, sitl_cli.SIM_TIME))
    value = data.draw(bad_values(parse))
    run_dir = tmp_path / "run"
    code, out, err = _run(testbed_cli.main, ["fly", SCENARIO, "--out", str(run_dir),
                                          f"{option}={value}"])
    _one_line_error(code, out, err, "ecops-sitl")
    assert not run_dir.exists()  # nothing written, nothing started


def test_sitl_run_writes_its_tlog_and_stats_only_to_regular_files(tmp_path: Path) -> None:
    """A FIFO as --tlog blocked the SITL in open() until a reader came, SIGTERM or not."""
    import os
    import subprocess
    import sys

    fifo = tmp_path / "x.tlog"
    os.mkfifo(fifo)
    for option, path, what in (("--tlog", fifo, "a FIFO"), ("--stats", fifo, "a FIFO"),
                               ("--tlog", Path("/dev/full"), "a character device"),
                               ("--stats", tmp_path, "a directory")):
        proc = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--max-speed",
                               "--duration", "1", "--out", "udpout:127.0.0.1:9", option,
                               str(path)], capture_output=True, text=True, timeout=30)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
        assert f"cannot write {option} {path}: not a regular file ({what})" in proc.stderr


def test_fly_times_past_a_day_are_refused_by_the_parser() -> None:
    """A scenario's times are at most a day (ecops.limits): `fly --time-limit 1e308` or
    `--hold 1e308` used to be taken (a run that never ends, or never activates)."""
    import pytest

    for option, what in (("--time-limit", "time limit"), ("--hold", "hold")):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as info:
            testbed_cli.build_parser().parse_args(["fly", SCENARIO, "--out", "run",
                                                f"{option}=1e308"])
        assert info.value.code == 2
        assert f"argument {option}: {what} must be <= 86400 s" in err.getvalue(), err.getvalue()


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.text(min_size=1, max_size=12).filter(lambda s: "/" not in s and "\x00" not in s))
def test_companion_names_a_missing_config_and_exits_78(tmp_path: Path, name: str) -> None:
    from companion import cli as comp

    path = tmp_path / f"missing-{name}.toml"
    code, out, err = _run(comp.main, ["--config", str(path)])
    _one_line_error(code, out, err, "ecops-companion", want=78)
    assert "missing-" in err


# --- coordinates typed the natural way (SPEC 5.5): a value starting with a minus is a value ---

_LAT = st.floats(-90.0, 90.0, allow_nan=False)
_LON = st.floats(-180.0, 180.0, allow_nan=False)
_FORMATS: list[Callable[[float], str]] = [repr, "{:.7f}".format, "{:g}".format, "{:e}".format]


@settings(max_examples=max(200, FUZZ_EXAMPLES), deadline=None)
@given(lat=_LAT, lon=_LON, fmt=st.sampled_from(_FORMATS),
       vel=st.tuples(st.floats(-30, 30), st.floats(-30, 30)))
def test_target_add_takes_any_coordinates_as_separate_words(
        lat: float, lon: float, fmt: Callable[[float], str], vel: tuple[float, float]) -> None:
    la, lo = fmt(lat), fmt(lon)
    ns = gs.build_parser().parse_args(["target", "add", "--id", "p1", "--lat", la, "--lon", lo,
                                       "--velocity", f"{fmt(vel[0])},{fmt(vel[1])}"])
    assert (ns.lat, ns.lon) == (float(la), float(lo))
    assert ns.velocity == (float(fmt(vel[0])), float(fmt(vel[1])))


@settings(max_examples=max(200, FUZZ_EXAMPLES), deadline=None)
@given(lat=_LAT, lon=_LON, fmt=st.sampled_from(_FORMATS), alt=st.floats(-400.0, 5000.0),
       hdg=st.floats(0.0, 360.0), d=st.tuples(st.floats(-0.01, 0.01), st.floats(-0.01, 0.01)))
def test_sitl_run_takes_any_home_and_start_as_separate_words(
        lat: float, lon: float, fmt: Callable[[float], str], alt: float, hdg: float,
        d: tuple[float, float]) -> None:
    slat, slon = max(-90.0, min(90.0, lat + d[0])), max(-180.0, min(180.0, lon + d[1]))
    home = [fmt(lat), fmt(lon), fmt(alt), repr(hdg)]
    start = [fmt(slat), fmt(slon), "100"]
    ns = sitl_cli.build_parser().parse_args(["run", "--home", ",".join(home), "--start",
                                             ",".join(start), "--out", "udpout:127.0.0.1:9"])
    assert ns.home == tuple(float(x) for x in home)
    assert ns.start == tuple(float(x) for x in start)


_MINUS_WORDS = st.from_regex(r"\A-\.?[0-9][0-9eE.,+x-]{0,14}\Z")
NATURAL_CASES: list[tuple[Callable[[Sequence[str]], int], str, list[str], str,
                          Callable[[str], Any]]] = [
    (gs.main, "groundstation", ["target", "add", "--id", "p1", "--lon", "-70.6"], "--lat",
     gs._lat),
    (gs.main, "groundstation", ["target", "add", "--id", "p1", "--lat", "-33.4"], "--lon",
     gs._lon),
    (gs.main, "groundstation", ["target", "add", "--id", "p1", "--lat", "-33.4", "--lon",
                                "-70.6"], "--velocity", gs._pair),
    (gs.main, "groundstation", ["target", "add", "--id", "p1", "--lat", "-33.4", "--lon",
                                "-70.6"], "--window", gs._pair),
    (sitl_cli.main, "ecops-sitl", ["run", "--out", "udpout:127.0.0.1:9"], "--home",
     sitl_cli.parse_home),
    (sitl_cli.main, "ecops-sitl", ["run", "--out", "udpout:127.0.0.1:9"], "--start",
     sitl_cli.parse_start),
]


@settings(max_examples=max(200, FUZZ_EXAMPLES // 10), deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(case=st.sampled_from(NATURAL_CASES), data=st.data())
def test_a_bad_value_starting_with_a_minus_is_refused_by_its_own_option(
        case: tuple[Callable[[Sequence[str]], int], str, list[str], str, Callable[[str], Any]],
        data: st.DataObject) -> None:
    main, prog, others, option, parse = case
    value = data.draw(_MINUS_WORDS.filter(_rejects(parse)))
    code, out, err = _run(main, [*others, option, value])
    _one_line_error(code, out, err, prog)
    # the option's own check speaks, not argparse's "expected one argument"
    assert f"argument {option}: " in err and "expected one argument" not in err, err

@settings(max_examples=max(100, FUZZ_EXAMPLES), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(payloads=st.lists(hostile_json([SAMPLE_STATE]), min_size=1, max_size=3))
def test_status_renders_or_refuses_any_state(payloads: list[bytes]) -> None:
    from rich.console import Console

    states: dict[str, dict[str, Any]] = {}
    refused = 0
    for i, data in enumerate(payloads):
        try:
            st_ = wire.state(data)
        except wire.WireError:
            refused += 1
            continue
        states[f"{st_.vehicle}-{i}"] = wire.plain(st_)
    here = {"sender": "gs-x", "authenticated": False,
            "rejected": {"total": refused, "by_reason": {"malformed": refused},
                         "by_channel": {"answer": refused}}}
    console = Console(file=io.StringIO(), width=200)
    console.print(status_table("t", states, ["uav9"], note=groundstation_note(here)))
    json.dumps(status_document("t", states, ["uav9"], groundstation=here))
