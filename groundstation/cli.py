"""`groundstation ...`: the operator's CLI (SPEC 5.1)."""

from __future__ import annotations

import argparse
import sys

EXIT_USAGE = 2

COMMANDS = {
    "mission": "load a scenario's mission into the team (mission load SCENARIO)",
    "activate": "start the mission on every vehicle",
    "target": "inject a pop-up target (target add ...)",
    "status": "one table of the team's state",
    "watch": "the status table, live",
    "plan": "preview the allocation and routes in memory (plan SCENARIO --json)",
    "report": "pictures and a summary from a run record (report RUN_DIR)",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="groundstation", description="ECoPS ground station.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, text in COMMANDS.items():
        cmd = sub.add_parser(name, help=text, description=text)
        cmd.add_argument("args", nargs=argparse.REMAINDER)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["plan"]:  # its options belong to groundstation.plan, passed through as is
        from groundstation.plan import main as plan_main

        return plan_main(args[1:])
    ns = build_parser().parse_args(argv)
    sys.stderr.write(f"groundstation: '{ns.command}' is not built yet\n")
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
