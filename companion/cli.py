"""`ecops-companion --config FILE.toml`: entry point of the per-UAV daemon.

Exit codes: 0 after a clean stop (SIGTERM/SIGINT), 2 for bad command-line arguments, 78
(EX_CONFIG) for a bad config or mission file, so systemd's `RestartPreventExitStatus=78` stops
a restart loop; anything else is a crash that systemd may restart.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys

from companion.config import EX_CONFIG, CompanionConfig, ConfigError, load_config
from groundstation.argparsing import OneLineParser, write_error


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="ecops-companion",
        description="ECoPS companion daemon: one per UAV companion computer.",
    )
    parser.add_argument("--config", required=True, metavar="FILE.toml", help="daemon configuration")
    parser.add_argument("--check", action="store_true",
                        help="validate the config (and its mission file) and exit")
    return parser


def setup_logging(level: str) -> None:
    # Under systemd (JOURNAL_STREAM set) journald stamps each line; elsewhere we do.
    fmt = "%(levelname)s %(name)s: %(message)s"
    if not os.environ.get("JOURNAL_STREAM"):
        fmt = "%(asctime)s " + fmt
    logging.basicConfig(level=level.upper(), format=fmt, stream=sys.stdout, force=True)


def _fail(message: str) -> int:
    write_error("ecops-companion", message)
    return EX_CONFIG


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg: CompanionConfig = load_config(args.config)
    except ConfigError as exc:
        return _fail(str(exc))
    mission = None
    text = None
    if cfg.vehicle.scenario is not None:
        from companion.files import read_scenario
        from ecops.scenario import ScenarioError

        try:
            mission, text = read_scenario(cfg.vehicle.scenario)
            mission.vehicle(cfg.vehicle.id)
        except ScenarioError as exc:
            return _fail(str(exc))
        except KeyError:
            return _fail(f"{cfg.source}: vehicle.id = {cfg.vehicle.id!r}: not a vehicle of "
                         f"{cfg.vehicle.scenario}")
    from companion.security import load_team_key

    try:
        key = load_team_key(cfg.security, cfg.source)  # the key is never printed, only named
    except ConfigError as exc:
        return _fail(str(exc))
    if args.check:
        sys.stdout.write(f"{args.config}: ok\n")
        return 0
    setup_logging(cfg.runtime.log_level)
    from companion.autopilot import route_mavsdk_logs
    from companion.daemon import Daemon

    route_mavsdk_logs()
    rc = asyncio.run(Daemon(cfg, mission=mission, mission_text=text, key=key).run())
    # The zenoh session is closed by now; if MAVSDK's native threads still linger, do not
    # let them hold the exit (systemd would wait for TimeoutStopSec and kill us).
    logging.shutdown()
    sys.stdout.flush()
    os._exit(rc)


if __name__ == "__main__":
    sys.exit(main())
