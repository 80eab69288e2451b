"""The bounds of every number a mission may hold, in one place.

The scenario parser (`ecops.scenario`) refuses a value outside these, and the market's wire
messages (`ecops.market.messages.TaskSpec`) check the same constants, so a mission the parser
accepts is one every peer's market takes. The bounds are wide enough for any real mission of a
small fixed-wing team and narrow enough that nothing downstream (squared distances, planner
sample counts, fuel ranges, times) can overflow or ask for unbounded memory.
docs/scenario-format.md lists them (a test compares that list with `SCENARIO_RANGES`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

MAX_SCENARIO_BYTES: Final = 1 << 20
"""Largest scenario text (1 MiB; the shipped scenarios are 3-4 kB, 250 vehicles ~100 kB)."""

MAX_TIME_S: Final = 86_400.0
"""Largest mission time: time limit, endurance, windows, event durations (one day)."""

MAX_FIELD_EXTENT_M: Final = 100_000.0
"""Field vertices and threat centres farther than this from home are refused: the local
frame is for a field, not a continent."""

MAX_OFFSET_M: Final = 1.0e6
"""Largest local-frame coordinate a market task may have; every target of a parsed mission
lies in the field, well inside it."""

MAX_REWARD: Final = 1.0e9
"""Largest target reward, and largest objective weight (they are added and compared)."""

MAX_TARGET_SPEED_MPS: Final = 1.0e3
"""Largest speed of a moving target (the length of its `velocity_mps`)."""

MAX_HEIGHT_M: Final = 5_000.0
"""Largest holding height above home (the companion's `altitude_m` has the same bound)."""

MAX_NESTING: Final = 32
"""Deepest nesting of tables and arrays in a scenario or config document (a scenario needs
4: `events[0].groups[1][0]`)."""

INT64: Final = (-(2**63), 2**63 - 1)
"""TOML integers are 64-bit: a file with a larger one is not TOML (Python would take it)."""


@dataclass(frozen=True)
class Range:
    """A closed (or, with `lo_open`, left-open) interval a number must lie in."""

    lo: float
    hi: float
    lo_open: bool = False
    unit: str = ""
    within: bool = False  # say "must be within [lo, hi]" (fractions), not the bound crossed

    def problem(self, x: float) -> str | None:
        """Why `x` is outside, as the end of a one-line error, or None."""
        if not math.isfinite(x):
            return "must be a finite number"
        outside = x < self.lo or (self.lo_open and x <= self.lo) or x > self.hi
        if self.within and outside:
            return f"must be within {self.text()}"
        if x < self.lo or (self.lo_open and x <= self.lo):
            return f"must be {'>' if self.lo_open else '>='} {self.lo:g}"
        if x > self.hi:
            return f"must be <= {self.hi:g}{' ' + self.unit if self.unit else ''}"
        return None

    def text(self) -> str:
        """The interval as docs/scenario-format.md writes it: `(0, 86400]`."""
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"


SCENARIO_RANGES: Final[dict[str, Range]] = {
    "time_limit_s": Range(0.0, MAX_TIME_S, lo_open=True, unit="s"),
    "visit_radius_m": Range(1.0, 5_000.0, unit="m"),
    "no_fly_margin_m": Range(0.0, 5_000.0, unit="m"),
    "home.alt_m": Range(-500.0, 9_000.0, unit="m"),
    "objective.vehicle_value": Range(0.0, MAX_REWARD),
    "objective.fuel_value": Range(0.0, MAX_REWARD),
    "objective.loss_scale": Range(0.0, 1_000.0, lo_open=True),
    "objective.out_of_window_fraction": Range(0.0, 1.0, within=True),
    "vehicles.start.alt_m - home.alt_m": Range(0.0, MAX_HEIGHT_M, lo_open=True, unit="m"),
    "vehicles.cruise_speed_mps": Range(1.0, 100.0, unit="m/s"),
    "vehicles.min_turn_radius_m": Range(1.0, 5_000.0, unit="m"),
    "vehicles.endurance_s": Range(0.0, MAX_TIME_S, lo_open=True, unit="s"),
    "targets.reward": Range(0.0, MAX_REWARD),
    "targets.window_s[]": Range(0.0, MAX_TIME_S, unit="s"),
    "targets.velocity_mps (speed)": Range(0.0, MAX_TARGET_SPEED_MPS, unit="m/s"),
    "targets.appears_at_s": Range(0.0, MAX_TIME_S, unit="s"),
    "obstacles.radius_m": Range(1.0, 50_000.0, unit="m"),
    "obstacles.sigma_m": Range(0.0, 50_000.0, unit="m"),
    "obstacles.lethality": Range(0.0, 1.0, within=True),
    "events.at_s": Range(0.0, MAX_TIME_S, unit="s"),
    "events.duration_s": Range(0.0, MAX_TIME_S, lo_open=True, unit="s"),
}
"""The range of each numeric scenario key (array entries by their key path with indices left
out). Keys with a rule relative to another key (`appears_at_s <= time_limit_s`, a window's
start <= its end, a start above home) are checked on top of these."""


def target_speed_problem(velocity_mps: tuple[float, float]) -> str | None:
    """Why a target velocity [north, east] is refused (market and scenario alike), or None."""
    speed = math.hypot(*velocity_mps)
    if not math.isfinite(speed) or speed > MAX_TARGET_SPEED_MPS:
        return f"target speed {speed:g} m/s is over {MAX_TARGET_SPEED_MPS:g} m/s"
    return None
