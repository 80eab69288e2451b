"""`ecops-sitl run|fly`: one simulated aircraft, or a whole scenario on one machine."""

from __future__ import annotations

import argparse
import sys

EXIT_NOT_BUILT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ecops-sitl", description="ECoPS SITL.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = sub.add_parser("run", help="one simulated aircraft + MAVLink autopilot")
    run.add_argument("args", nargs=argparse.REMAINDER)
    fly = sub.add_parser("fly", help="fly a scenario: SITL + companion per vehicle")
    fly.add_argument("args", nargs=argparse.REMAINDER)
    return parser


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    sys.stderr.write(f"ecops-sitl: '{ns.command}' is not built yet (issues 5 and 7)\n")
    return EXIT_NOT_BUILT


if __name__ == "__main__":
    sys.exit(main())
