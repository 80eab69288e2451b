"""`ecops-companion --config FILE.toml`: entry point of the per-UAV daemon.

Exit codes: 0 after a clean stop (SIGTERM/SIGINT), 2 for bad command-line arguments, 78
(EX_CONFIG) for a bad config or mission file, or a start that fails on the configuration (the
state directory cannot be used, zenoh refuses an endpoint), so systemd's
`RestartPreventExitStatus=78` stops a restart loop; 75 (EX_TEMPFAIL) when zenoh cannot open
for a reason a retry may cure (an address not up yet or still in use); each with one line on
stderr. Anything else is a crash that systemd may restart.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import re
import sys

from companion.config import (
    EX_CONFIG,
    CompanionConfig,
    ConfigError,
    check_state_dir,
    load_config,
)
from shared.argparsing import OneLineParser, write_error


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


EX_TEMPFAIL = 75

# zenoh's errors end with the Rust source location: " at /root/.cargo/.../lib.rs:62."
_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:[0-9]+\.?\Z")


def _fail(message: str, code: int = EX_CONFIG) -> int:
    write_error("ecops-companion", message)
    return code


def _zenoh_open_failure(cfg: CompanionConfig, exc: Exception) -> int:
    """One line for a zenoh session that would not open at start. What --check can see is
    checked there; what is left is a malformed endpoint zenoh still refuses (configuration,
    78) or the network not letting us bind or resolve yet (75, systemd retries)."""
    detail = _RUST_LOCATION.sub("", str(exc)).strip()
    config = "invalid" in detail.lower() or "tls" in detail.lower()
    return _fail(f"{cfg.source}: zenoh: cannot open the session: {detail}",
                 EX_CONFIG if config else EX_TEMPFAIL)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg: CompanionConfig = load_config(args.config)
    except ConfigError as exc:
        return _fail(str(exc))
    mission = None
    text = None
    if cfg.vehicle.scenario is not None:
        from ecops.scenario import ScenarioError
        from shared.files import read_scenario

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
    try:
        check_state_dir(cfg)
    except ConfigError as exc:
        return _fail(str(exc))
    if args.check:
        sys.stdout.write(f"{args.config}: ok\n")
        return 0
    setup_logging(cfg.runtime.log_level)
    import zenoh

    from companion.autopilot import route_mavsdk_logs
    from companion.daemon import Daemon

    route_mavsdk_logs()
    try:
        rc = asyncio.run(Daemon(cfg, mission=mission, mission_text=text, key=key).run())
    except OSError as exc:
        # Raised bare only before the daemon's task group runs: the state directory at start
        # (disk full, removed or made read-only since --check). It cannot keep its state.
        name = exc.filename2 or exc.filename  # os.replace: the file it was to replace
        where = f" {name}" if name else ""
        return _fail(f"{cfg.source}: runtime.state_dir: cannot write{where}: "
                     f"{exc.strerror or exc}")
    except zenoh.ZError as exc:
        return _zenoh_open_failure(cfg, exc)
    # The zenoh session is closed by now; if MAVSDK's native threads still linger, do not
    # let them hold the exit (systemd would wait for TimeoutStopSec and kill us).
    logging.shutdown()
    sys.stdout.flush()
    os._exit(rc)


if __name__ == "__main__":
    sys.exit(main())
