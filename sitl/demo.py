"""`make demo`: fly the paper's three scenarios in SITL and write run records and pictures."""

from __future__ import annotations

import logging
import sys

log = logging.getLogger("ecops.demo")

PLAN = """\
make demo will fly the paper's three scenarios on this machine, each with one
ecops-sitl and one ecops-companion process per UAV:
  scenarios/paper-fig11.toml  two UAVs, three targets, three obstacle areas
  scenarios/paper-fig12.toml  the same, target 3 pops up on the way
  scenarios/paper-fig13.toml  one UAV, a command-link dropout, rejoin
and write runs/<scenario>/ (tlogs, events.jsonl, summary.json, PNGs)."""


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    log.info(PLAN)
    log.error("error: the end-to-end demo is not built yet (issue 7: ecops-sitl fly)")
    return 2


if __name__ == "__main__":
    sys.exit(main())
