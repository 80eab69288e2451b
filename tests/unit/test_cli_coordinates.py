"""Coordinates typed the natural way on every command line (SPEC 5.5): a southern latitude or a
western longitude is a separate word starting with a minus, `--home -35.36,149.16,584,0`,
`--lat -35.1`, and it is a value, never taken for an unknown option."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Sequence

import pytest

from groundstation import cli as gs
from shared.argparsing import OneLineParser
from sitl import cli as sitl_cli

OUT = ["--out", "udpout:127.0.0.1:9"]
# (lat, lon, ground alt): every sign combination
SITES = {
    "canberra": (-35.3632, 149.1652, 584.0),
    "santiago": (-33.4489, -70.6693, 520.0),
    "missouri": (37.7405, -92.1402, 0.0),
    "gulf-of-guinea": (-0.5, -0.25, 0.0),
    "tokyo": (35.68, 139.77, 40.0),
}


def _run(main: Callable[[Sequence[str]], int], argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return code, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("site", sorted(SITES))
def test_sitl_run_takes_home_and_start_in_every_hemisphere(site: str) -> None:
    lat, lon, alt = SITES[site]
    ns = sitl_cli.build_parser().parse_args(
        ["run", "--home", f"{lat},{lon},{alt},0", "--start", f"{lat + 0.001},{lon - 0.002},120",
         *OUT])
    assert ns.home == (lat, lon, alt, 0.0)
    assert ns.start == (lat + 0.001, lon - 0.002, 120.0)


@pytest.mark.parametrize("text", ["-35.3632,149.1652,584,0", "-.5,-70,0,0", "-1e-3,-2E1,0,90",
                                  "-0,-0,-10,0"])
def test_sitl_run_home_starting_with_a_minus_is_a_value(text: str) -> None:
    ns = sitl_cli.build_parser().parse_args(["run", "--home", text, *OUT])
    assert ns.home == tuple(float(x) for x in text.split(","))


@pytest.mark.parametrize("site", sorted(SITES))
def test_target_add_takes_lat_and_lon_in_every_hemisphere(site: str) -> None:
    lat, lon, _ = SITES[site]
    ns = gs.build_parser().parse_args(["target", "add", "--id", "p1", "--lat", str(lat),
                                       "--lon", str(lon), "--velocity", "-3.5,-1e0",
                                       "--reward", "50"])
    assert (ns.lat, ns.lon) == (lat, lon)
    assert ns.velocity == (-3.5, -1.0)


def test_a_negative_window_is_refused_for_what_it_is() -> None:
    code, out, err = _run(gs.main, ["target", "add", "--id", "p1", "--lat", "-35.1", "--lon",
                                    "149.2", "--window", "-5,10"])
    assert code == 2 and out == ""
    assert err == "groundstation: --window -5,10: need 0 <= START_S <= END_S\n"


@pytest.mark.parametrize(("argv", "option", "why"), [
    (["--lat", "-35.1x", "--lon", "1"], "--lat", "expected a number"),
    (["--lat", "-95", "--lon", "1"], "--lat", "latitude must be in [-90, 90]"),
    (["--lat", "1", "--lon", "-1e999"], "--lon", "expected a finite number"),
    (["--lat", "1", "--lon", "-180.5"], "--lon", "longitude must be in [-180, 180]"),
])
def test_a_bad_negative_value_is_named_by_its_option(argv: list[str], option: str,
                                                     why: str) -> None:
    code, out, err = _run(gs.main, ["target", "add", "--id", "p1", *argv])
    assert code == 2 and out == ""
    assert err.startswith(f"groundstation target add: error: argument {option}: {why}"), err
    assert err.count("\n") == 1


@pytest.mark.parametrize(("text", "why"), [
    ("-35.36,149.16,584", "expected LAT,LON,ALT_M,HDG_DEG"),
    ("-95,149.16,584,0", "out of range"),
    ("-35.36,149.16,584,-10", "heading must be 0-360"),
])
def test_sitl_run_names_a_bad_negative_home(text: str, why: str) -> None:
    code, out, err = _run(sitl_cli.main, ["run", "--home", text, *OUT])
    assert code == 2 and out == ""
    assert err.startswith("ecops-sitl run: error: argument --home:") and why in err, err


def test_words_that_are_not_numbers_are_still_options() -> None:
    p = OneLineParser(prog="t")
    p.add_argument("--lat", type=float)
    p.add_argument("-v", action="store_true")
    assert p.parse_args(["--lat", "-3", "-v"]).v is True
    code, _, err = _run(lambda argv: p.parse_args(argv) and 0, ["--lat", "-v"])
    assert code == 2 and "argument --lat: expected one argument" in err
