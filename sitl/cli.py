"""`ecops-sitl run`: one simulated aircraft behind its MAVLink autopilot.

The aircraft's own command line (`python -m sitl.cli run ...` needs nothing but `ecops`,
`shared` and the simulator). The `ecops-sitl` console script is `testbed.cli`, which adds
`fly` (a whole scenario on one machine) to the parser built here.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from ecops.limits import MAX_HEIGHT_M, MAX_TIME_S, SCENARIO_RANGES, Range
from shared.argparsing import OneLineParser, write_error
from shared.files import regular_file_problem

EXIT_NOT_BUILT = 2
EXIT_USAGE = 2
# Shortest failsafe timeout, in heartbeat periods of a 1 Hz-wall controller (MAVSDK). Not a
# whole number: a timeout equal to N periods races the N-th heartbeat's arrival (a dropout
# that eats exactly N-1 of them would trip it or not by a few milliseconds).
FAILSAFE_MIN_PERIODS = 3.5

log = logging.getLogger("sitl")


_Parser = OneLineParser  # one-line errors, exit 2 (shared.argparsing)


def _floats(text: str, n: int, what: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != n:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers {what}, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected finite numbers {what}, got {text!r}")
    return vals


def bounded(what: str, rng: Range) -> Callable[[str], float]:
    """An argparse type: a number within `rng` (the bounds of `ecops.limits`, so the SITL takes
    what a scenario may hold and nothing its model or its MAVLink fields cannot carry)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        problem = rng.problem(value)
        if problem:
            raise argparse.ArgumentTypeError(f"{what} {problem}, got {text!r}")
        return value

    parse.__name__ = what  # argparse names the type in some messages
    return parse


# The aircraft's numbers, bounded as a scenario's are (ecops.limits): beyond them the model's
# arithmetic overflows to NaN and MAVLink's packed fields refuse the values (a traceback).
CRUISE_SPEED = SCENARIO_RANGES["vehicles.cruise_speed_mps"]
LOITER_RADIUS = SCENARIO_RANGES["vehicles.min_turn_radius_m"]
ENDURANCE = SCENARIO_RANGES["vehicles.endurance_s"]
HOME_ALT = SCENARIO_RANGES["home.alt_m"]
RADIUS = Range(0.0, 5_000.0, lo_open=True, unit="m")
HEIGHT = Range(0.0, MAX_HEIGHT_M, lo_open=True, unit="m")
START_HEIGHT = Range(10.0, MAX_HEIGHT_M, unit="m")
SIM_TIME = Range(0.0, MAX_TIME_S, lo_open=True, unit="s")


def _check_latlon(lat: float, lon: float, text: str) -> None:
    if not -90 <= lat <= 90 or not -180 <= lon <= 180:
        raise argparse.ArgumentTypeError(f"latitude/longitude out of range in {text!r}")


def parse_home(text: str) -> tuple[float, float, float, float]:
    lat, lon, alt, hdg = _floats(text, 4, "LAT,LON,ALT_M,HDG_DEG")
    _check_latlon(lat, lon, text)
    problem = HOME_ALT.problem(alt)
    if problem:
        raise argparse.ArgumentTypeError(f"home elevation ALT_M {problem} in {text!r}")
    if not 0 <= hdg <= 360:
        raise argparse.ArgumentTypeError(f"heading must be 0-360 degrees in {text!r}")
    return lat, lon, alt, hdg


def parse_start(text: str) -> tuple[float, float, float]:
    lat, lon, alt = _floats(text, 3, "LAT,LON,ALT_M")
    _check_latlon(lat, lon, text)
    if alt < START_HEIGHT.lo:
        raise argparse.ArgumentTypeError(f"start altitude must be >= 10 m above home: {text!r}")
    problem = START_HEIGHT.problem(alt)
    if problem:
        raise argparse.ArgumentTypeError(f"start altitude above home {problem} in {text!r}")
    return lat, lon, alt


def parse_wind(text: str) -> tuple[float, float]:
    speed, from_deg = _floats(text, 2, "SPEED_MPS,FROM_DEG")
    if not 0 <= speed <= 15:
        raise argparse.ArgumentTypeError(f"wind speed must be 0-15 m/s in {text!r}")
    if not 0 <= from_deg <= 360:
        raise argparse.ArgumentTypeError(f"wind direction must be 0-360 degrees in {text!r}")
    return speed, from_deg


def _dropout(text: str) -> object:
    from sitl.link import parse_dropout

    try:
        return parse_dropout(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _controller(text: str) -> tuple[int, int]:
    sysid, _, comp = text.partition(":")
    try:
        pair = (int(sysid), int(comp) if comp else 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SYSID[:COMPID], got {text!r}") from None
    if not 1 <= pair[0] <= 255 or not 0 <= pair[1] <= 255:
        raise argparse.ArgumentTypeError(f"system/component id out of range: {text!r}")
    return pair


def positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def add_run_arguments(run: argparse.ArgumentParser) -> None:
    run.add_argument("--home", type=parse_home, default=(37.7405, -92.1402, 0.0, 0.0),
                     metavar="LAT,LON,ALT_M,HDG_DEG",
                     help="home / ground station: ALT_M is ground elevation AMSL, HDG_DEG the "
                          "runway and initial heading (default 37.7405,-92.1402,0,0)")
    run.add_argument("--start", type=parse_start, default=None, metavar="LAT,LON,ALT_M",
                     help="start airborne, holding (loiter) here; ALT_M above home "
                          "(default: over home at 100 m)")
    run.add_argument("--on-ground", action="store_true",
                     help="start disarmed on the ground at home instead (for NAV_TAKEOFF)")
    run.add_argument("--instance", type=int, default=1, metavar="N",
                     help="instance number = MAVLink system id (1-250, default 1)")
    run.add_argument("--speedup", type=float, default=1.0, metavar="S",
                     help="simulation speed as a multiple of the wall clock (default 1)")
    run.add_argument("--max-speed", action="store_true",
                     help="run as fast as the CPU allows (no pacing; failsafe off)")
    run.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                     help="personality: mode numbers and mission item 0 semantics")
    run.add_argument("--out", action="append", default=[], metavar="ENDPOINT",
                     help="MAVLink endpoint, repeatable: udpout:HOST:PORT, udpin:HOST:PORT, "
                          "tcpin:HOST:PORT")
    run.add_argument("--tlog", type=Path, default=None, metavar="PATH",
                     help="record every MAVLink packet sent and received (tlog format)")
    run.add_argument("--failsafe-timeout", type=bounded("failsafe timeout", SIM_TIME),
                     default=5.0, metavar="SECONDS",
                     help="controller heartbeat silence (simulation s) before RTL (default 5)")
    run.add_argument("--controller", type=_controller, default=None, metavar="SYSID[:COMPID]",
                     help="the controlling component watched by the failsafe; COMPID 0 or "
                          "none: any component of SYSID (default: whichever component last "
                          "commanded the vehicle)")
    run.add_argument("--dropout", type=_dropout, action="append", default=[],
                     metavar="START_S:DURATION_S[:OUT_INDEX]",
                     help="link blackout in simulation time, both directions, repeatable")
    run.add_argument("--loss-pct", type=float, default=0.0, metavar="PCT",
                     help="random packet loss per packet and direction, percent")
    run.add_argument("--seed", type=int, default=0, help="seed for the packet-loss generator")
    run.add_argument("--cruise-speed", type=bounded("cruise speed", CRUISE_SPEED),
                     default=18.0, metavar="MPS")
    run.add_argument("--wp-radius", type=bounded("waypoint radius", RADIUS),
                     default=30.0, metavar="M",
                     help="default waypoint acceptance radius (item param2 overrides)")
    run.add_argument("--loiter-radius", type=bounded("loiter radius", LOITER_RADIUS),
                     default=80.0, metavar="M")
    run.add_argument("--rtl-alt", type=bounded("RTL altitude", HEIGHT),
                     default=100.0, metavar="M",
                     help="RTL altitude above home")
    run.add_argument("--endurance", type=bounded("endurance", ENDURANCE),
                     default=3600.0, metavar="S",
                     help="battery endurance at cruise, seconds")
    run.add_argument("--wind", type=parse_wind, default=(0.0, 0.0), metavar="SPEED_MPS,FROM_DEG",
                     help="steady wind blowing from FROM_DEG (compass), default calm")
    run.add_argument("--mission-capacity", type=int, default=256, metavar="N")
    run.add_argument("--duration", type=positive, default=None, metavar="S",
                     help="stop after this much simulation time")
    run.add_argument("--stats", type=Path, default=None, metavar="PATH",
                     help="write run statistics (sim/wall/CPU seconds, real-time factor, "
                          "packets) as JSON here on exit")
    run.add_argument("--log-level", default="INFO",
                     choices=("DEBUG", "INFO", "WARNING", "ERROR"))


Commands = Callable[["argparse._SubParsersAction[_Parser]"], None]


def build_parser(more: Commands | None = None) -> argparse.ArgumentParser:
    """The `ecops-sitl` parser: `run`, and whatever subcommands `more` adds (`testbed.cli`)."""
    parser = _Parser(prog="ecops-sitl", description="ECoPS SITL.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=_Parser)
    run = sub.add_parser("run", help="one simulated aircraft + MAVLink autopilot")
    add_run_arguments(run)
    if more is not None:
        more(sub)
    return parser


def run_main(ns: argparse.Namespace) -> int:
    from sitl.link import EndpointError
    from sitl.personality import PERSONALITIES
    from sitl.protocol import ServerConfig
    from sitl.runner import RunConfig, Runner
    from sitl.vehicle import Home, VehicleConfig

    def fail(message: str) -> int:
        write_error("ecops-sitl", f"error: {message}")
        return EXIT_USAGE

    if not ns.out:
        return fail("give at least one --out ENDPOINT (e.g. --out udpout:127.0.0.1:14550)")
    if not 1 <= ns.instance <= 250:
        return fail(f"--instance must be 1-250, got {ns.instance}")
    if not ns.max_speed and not (ns.speedup > 0 and math.isfinite(ns.speedup)):
        return fail(f"--speedup must be a positive number, got {ns.speedup}")
    if not 0 <= ns.loss_pct < 100:
        return fail(f"--loss-pct must be in [0, 100), got {ns.loss_pct}")
    if ns.mission_capacity < 1:
        return fail("--mission-capacity must be at least 1")
    # Files it writes must be regular files or new: opening a FIFO for writing blocks until
    # a reader comes (for ever, and SIGTERM cannot end it), and a device is no record.
    for option, path in (("--tlog", ns.tlog), ("--stats", ns.stats)):
        if path is not None and os.path.exists(path):
            problem = regular_file_problem(path)
            if problem:
                return fail(f"cannot write {option} {path}: {problem}")
    logging.basicConfig(level=ns.log_level, stream=sys.stdout,
                        format=f"%(asctime)s sitl[{ns.instance}] %(levelname)s %(message)s")
    personality = PERSONALITIES[ns.autopilot]
    lat, lon, alt, hdg = ns.home
    start = ns.start
    speed = 0.0 if ns.max_speed else ns.speedup
    failsafe_s = ns.failsafe_timeout
    if ns.max_speed:
        failsafe_s = math.inf
        log.warning("max-speed mode: the link-loss failsafe is off")
    elif failsafe_s < FAILSAFE_MIN_PERIODS * speed:
        # A MAVSDK controller heartbeats at 1 Hz of wall time, i.e. every `speed` sim seconds.
        floor_s = FAILSAFE_MIN_PERIODS * speed
        log.warning("--failsafe-timeout %.1f s is shorter than %g controller heartbeat periods "
                    "at speed-up %g; using %.1f s", failsafe_s, FAILSAFE_MIN_PERIODS, speed,
                    floor_s)
        failsafe_s = floor_s
    vcfg = VehicleConfig(
        home=Home(lat, lon, alt, hdg),
        start_lat_deg=None if start is None else start[0],
        start_lon_deg=None if start is None else start[1],
        start_rel_alt_m=100.0 if start is None else start[2],
        on_ground=ns.on_ground,
        cruise_speed_mps=ns.cruise_speed,
        wp_radius_m=ns.wp_radius,
        loiter_radius_m=ns.loiter_radius,
        rtl_rel_alt_m=ns.rtl_alt,
        endurance_s=ns.endurance,
        wind_speed_mps=ns.wind[0],
        wind_from_deg=ns.wind[1],
        item0_is_home=personality.item0_is_home,
        rtl_at_mission_end=personality.rtl_at_mission_end,
    )
    scfg = ServerConfig(
        system_id=ns.instance,
        personality=personality,
        failsafe_timeout_s=failsafe_s,
        controller=ns.controller,
        mission_capacity=ns.mission_capacity,
        unix_base_us=int(time.time() * 1e6),
    )
    cfg = RunConfig(vehicle=vcfg, server=scfg, endpoints=tuple(ns.out), speedup=speed,
                    tlog=ns.tlog, dropouts=tuple(ns.dropout), loss_pct=ns.loss_pct,
                    seed=ns.seed, duration_s=ns.duration)
    runner = Runner(cfg)
    try:
        runner.open()
    except EndpointError as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"cannot write --tlog {ns.tlog}: {exc.strerror or exc}")
    runner.install_signal_handlers()
    log.info("%s SITL, system id %d, %s, speed-up %s, endpoints %s", ns.autopilot,
             ns.instance, "on the ground" if ns.on_ground else "airborne, holding",
             "max" if ns.max_speed else f"{speed:g}", ", ".join(ns.out))
    try:
        stats = runner.run()
    finally:
        runner.close()
    log.info("stopped at sim %.1f s after %.1f s wall (real-time factor %.3f, cpu %.1f s, "
             "%d sent, %d received, %d dropped)", stats.sim_s, stats.wall_s,
             stats.realtime_factor, stats.cpu_s, stats.sent, stats.received, stats.dropped)
    if ns.stats is not None:
        try:
            ns.stats.write_text(json.dumps(stats.as_dict(), indent=1) + "\n")
        except OSError as exc:
            return fail(f"cannot write --stats {ns.stats}: {exc.strerror or exc}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
