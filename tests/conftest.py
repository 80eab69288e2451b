"""Fixtures shared by every test: free local ports that never collide with a live MAVLink stack;
and, for a failed flight, how well the machine kept its speed-up."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from testbed.children import RESERVED_PORTS, free_ports

__all__ = ["RESERVED_PORTS", "free_port"]


@pytest.fixture
def free_port() -> Iterator[Callable[[], int]]:
    """Return a function handing out distinct free local ports (free for both UDP and TCP),
    never a well-known MAVLink or zenoh one (`testbed.children.RESERVED_PORTS`)."""
    taken: set[int] = set()

    def allocate() -> int:
        while True:
            [port] = free_ports(1)
            if port not in taken:
                taken.add(port)
                return port

    yield allocate


def _pacing(root: Path) -> list[str]:
    """What kept a flight from its speed-up, from the logs under `root`: the SITLs' re-bases
    (`sitl.runner`: more than 1 s wall behind, its clock then falls behind every daemon's) and
    the daemons' measured stops (`resumed`: the process got no CPU for longer than its lease)."""
    lines: list[str] = []
    for log in sorted(root.rglob("*.log")):
        try:
            text = log.read_text(errors="replace")
        except OSError:
            continue
        behind = re.findall(r"SITL fell ([0-9.]+) s behind the wall clock", text)
        stops = re.findall(r"resumed stopped_s=([0-9.]+)", text)
        if behind:
            lines.append(f"{log.relative_to(root)}: re-based {len(behind)} times, worst "
                         f"{max(map(float, behind)):.1f} s wall behind")
        if stops:
            lines.append(f"{log.relative_to(root)}: stopped (no CPU) {len(stops)} times, "
                         f"worst {max(map(float, stops)):.1f} s mission time")
    return lines


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """A failed test that flew says whether the machine kept its speed-up (a flight judged in
    sim time fails for a loaded CPU, not only for a defect): a "flight pacing" section."""
    outcome = yield
    report = outcome.get_result()
    if report.when != "call" or not report.failed:
        return
    roots = [v for v in getattr(item, "funcargs", {}).values() if isinstance(v, Path)]
    roots += [v.dir for v in getattr(item, "funcargs", {}).values()
              if isinstance(getattr(v, "dir", None), Path)]
    found = [line for root in roots for line in _pacing(root)]
    if found:
        report.sections.append(("flight pacing", "\n".join(found)))
