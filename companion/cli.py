"""`ecops-companion --config FILE.toml`: entry point of the per-UAV daemon."""

from __future__ import annotations

import argparse
import sys

EXIT_NOT_BUILT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ecops-companion",
        description="ECoPS companion daemon: one per UAV companion computer.",
    )
    parser.add_argument("--config", required=True, metavar="FILE.toml", help="daemon configuration")
    return parser


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    sys.stderr.write("ecops-companion: the daemon is not built yet (issue 6)\n")
    return EXIT_NOT_BUILT


if __name__ == "__main__":
    sys.exit(main())
