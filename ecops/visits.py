"""Target visits judged on the vehicle's track, sans I/O.

A target counts as visited when the vehicle passes within the mission's visit radius of it
(SPEC 2.2). `VisitTrack` keeps the position fixes the autopilot reported since the last
judgement, each with its mission time, and judges every stretch between two consecutive fixes:
the judgement does not depend on how often it runs, only on how densely the autopilot reports
(5 Hz of simulation time by default), so a check delayed by a busy market step still sees a
pass that the telemetry saw.

Between two fixes the vehicle and a moving target are both taken to move in straight lines at
constant speed, so their difference does too and the closest approach on the stretch is exact
for that model. A visit is the first stretch that comes within the radius; its time is the
closest approach on that stretch.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

NE = tuple[float, float]

# Fixes kept between two judgements: 5 Hz of telemetry for 2 min of mission time. A longer gap
# (a stopped process) keeps the newest, and the stretch across the gap is still judged.
MAX_FIXES = 600


@dataclass(frozen=True)
class Fix:
    """One position report: mission time and local (north, east) metres."""

    t_s: float
    north_m: float
    east_m: float


@dataclass(frozen=True)
class Visit:
    target: str
    t_s: float  # mission time of the closest approach
    distance_m: float


class VisitTrack:
    """Fixes since the last judgement; `judge` consumes them and keeps the newest as the start
    of the next stretch."""

    def __init__(self, max_fixes: int = MAX_FIXES) -> None:
        self._fixes: deque[Fix] = deque(maxlen=max_fixes)
        self._last: Fix | None = None  # the end of the stretch judged last

    def add(self, t_s: float, position_ne: NE) -> None:
        """Record a fix; non-finite ones are ignored, and so is one older than the newest (the
        track only moves forward)."""
        n, e = float(position_ne[0]), float(position_ne[1])
        if not (math.isfinite(t_s) and math.isfinite(n) and math.isfinite(e)):
            return
        newest = self._fixes[-1] if self._fixes else self._last
        if newest is not None and t_s < newest.t_s:
            return
        self._fixes.append(Fix(float(t_s), n, e))

    @property
    def pending(self) -> int:
        """Fixes not judged yet."""
        return len(self._fixes)

    def reset(self) -> None:
        """Forget the track (a new flight, or a vehicle that must not carry a stretch over)."""
        self._fixes.clear()
        self._last = None

    def judge(self, targets: Iterable[str], position_at: Callable[[str, float], NE | None],
              radius_m: float) -> list[Visit]:
        """The targets among `targets` that the stretches since the last judgement passed
        within `radius_m` of, first pass each, in the order passed. `position_at(target, t_s)`
        is where the target is at mission time `t_s` (None: unknown, not judged)."""
        fixes = list(self._fixes)
        self._fixes.clear()
        if self._last is not None:
            fixes.insert(0, self._last)
        if not fixes:
            return []
        self._last = fixes[-1]
        seen: list[Visit] = []
        for tid in targets:
            visit = _first_pass(tid, fixes, position_at, radius_m)
            if visit is not None:
                seen.append(visit)
        seen.sort(key=lambda v: v.t_s)
        return seen


def _first_pass(tid: str, fixes: list[Fix], position_at: Callable[[str, float], NE | None],
                radius_m: float) -> Visit | None:
    if len(fixes) == 1:
        f = fixes[0]
        p = position_at(tid, max(f.t_s, 0.0))
        if p is None:
            return None
        d = math.hypot(f.north_m - p[0], f.east_m - p[1])
        return Visit(tid, f.t_s, d) if d <= radius_m else None
    for a, b in itertools.pairwise(fixes):
        pa = position_at(tid, max(a.t_s, 0.0))
        pb = position_at(tid, max(b.t_s, 0.0))
        if pa is None or pb is None:
            return None
        # The relative position moves linearly from r0 to r1 over the stretch.
        r0 = (a.north_m - pa[0], a.east_m - pa[1])
        # A stretch that begins within the radius was passed at its start, as a lone fix
        # there is: however often the track is judged, a pass has one time.
        d0 = math.hypot(*r0)
        if d0 <= radius_m:
            return Visit(tid, a.t_s, d0)
        r1 = (b.north_m - pb[0], b.east_m - pb[1])
        dn, de = r1[0] - r0[0], r1[1] - r0[1]
        den = dn * dn + de * de
        u = 0.0 if den <= 0.0 else min(max(-(r0[0] * dn + r0[1] * de) / den, 0.0), 1.0)
        d = math.hypot(r0[0] + u * dn, r0[1] + u * de)
        if d <= radius_m:
            return Visit(tid, a.t_s + u * (b.t_s - a.t_s), d)
    return None
