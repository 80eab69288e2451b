"""`ecops-sitl run|fly`: the console script. `run` is the aircraft (`sitl.cli`); `fly` flies a
whole scenario on one machine (`testbed.fly`)."""

from __future__ import annotations

import argparse
import sys

from shared.argparsing import OneLineParser
from sitl import cli as sitl_cli


def _add_fly(sub: argparse._SubParsersAction[OneLineParser]) -> None:
    from testbed.fly import add_fly_arguments

    add_fly_arguments(sub.add_parser("fly", help="fly a scenario: SITL + companion per vehicle"))


def build_parser() -> argparse.ArgumentParser:
    return sitl_cli.build_parser(more=_add_fly)


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    if ns.command == "run":
        return sitl_cli.run_main(ns)
    from testbed.fly import fly_main

    return fly_main(ns)


if __name__ == "__main__":
    sys.exit(main())
