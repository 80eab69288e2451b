"""The peers' committed plans a planner keeps clear of: received, checked, kept, expired.

Every vehicle publishes its plan at each re-commit (`plan/<vehicle>` in the daemon, the fleet
harness's plan sharing): timed waypoints, the end of the part it has committed to fly, and
the height it flies them at. `PeerPlanBook` keeps the newest acceptable one per peer and hands
the committed parts to the planner as `TimedPath`s (`VehiclePlanner.set_peers`).

Clock: every time here is **mission time**, seconds since the team's activation. Each
daemon's clock is its own, but the activation is one event for the whole team, so mission
time is the one clock two vehicles' plans can be compared on. Plans made before activation
(the off-line phase) are not commitments and never come here.

Sans-I/O and deterministic: `now_s` is passed in.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ecops.separation.tracks import TimedPath

FloatArray = npt.NDArray[np.float64]

MAX_PLAN_AGE_S = 180.0
"""A peer's plan published longer ago than this is not taken (it re-commits every 40 s)."""

MAX_PLAN_AHEAD_S = 10.0
"""A plan stamped further in this vehicle's future than this is malformed (clocks and
activations differ by delivery delays, not by more)."""

TAKEN = "taken"
ENDED = "ended"  # newer, but committed to nothing ahead (its plan is flown): the peer's kept
# plan is dropped; not a refusal (a vehicle circling home re-commits to nothing every 40 s)
STALE = "stale"  # not newer than the one kept, or too old
MALFORMED = "malformed"


@dataclass(frozen=True, eq=False)
class PeerPlan:
    """One published plan of a peer, in local metres and mission time.

    `times_s` (N,) strictly increasing, `ne_m` (N, 2), flown at `alt_m` above home; the
    peer is committed to fly it up to `committed_until_s` (inf: all of it). `sent_s`: the
    peer's mission time when it published it."""

    vehicle: str
    sent_s: float
    times_s: FloatArray
    ne_m: FloatArray
    alt_m: float
    committed_until_s: float = math.inf

    def problem(self) -> str | None:
        """Why the plan cannot be used (one line), None if it can."""
        t = np.asarray(self.times_s, dtype=np.float64).reshape(-1)
        ne = np.asarray(self.ne_m, dtype=np.float64)
        if t.size < 2:
            return "fewer than 2 timed waypoints"
        if ne.shape != (t.size, 2):
            return f"{ne.shape[0] if ne.ndim else 0} waypoints for {t.size} times"
        if not (np.isfinite(t).all() and np.isfinite(ne).all()):
            return "times and waypoints must be finite"
        if (np.diff(t) <= 0.0).any():
            return "times must increase"
        if not (math.isfinite(self.sent_s) and math.isfinite(self.alt_m)):
            return "sent time and height must be finite"
        if math.isnan(self.committed_until_s):
            return "committed end must be a number"
        return None

    def committed(self) -> TimedPath:
        """The committed part as a path: the waypoints up to `committed_until_s`, cut there."""
        t = np.asarray(self.times_s, dtype=np.float64)
        ne = np.asarray(self.ne_m, dtype=np.float64).reshape(-1, 2)
        end = min(self.committed_until_s, float(t[-1]))
        keep = t < end
        if not keep.any():  # committed no further than the first waypoint
            return TimedPath.straight(t[:1], ne[:1], self.alt_m, label=self.vehicle)
        cut = np.array([np.interp(end, t, ne[:, 0]), np.interp(end, t, ne[:, 1])])
        return TimedPath.straight(np.append(t[keep], end), np.vstack([ne[keep], cut]),
                                  self.alt_m, label=self.vehicle)


class PeerPlanBook:
    """The newest acceptable committed plan of each peer of `own_id`.

    `offer` takes a plan, drops the peer's for a newer one committed to nothing ahead
    (`ended`), or says why not (`stale`, `malformed`; counted in `refused`);
    `paths(now)` gives the committed parts not flown yet, the same tuple of the same objects
    until something changes (the planner re-scores only then); `revision` counts changes."""

    def __init__(self, own_id: str, *, max_age_s: float = MAX_PLAN_AGE_S,
                 max_ahead_s: float = MAX_PLAN_AHEAD_S) -> None:
        self.own_id = own_id
        self.max_age_s = max_age_s
        self.max_ahead_s = max_ahead_s
        self.refused: Counter[str] = Counter()
        self.taken = 0
        self.ended = 0
        self.revision = 0
        self._plans: dict[str, tuple[PeerPlan, TimedPath]] = {}
        self._last_sent: dict[str, float] = {}  # per peer: the newest plan taken or ended
        self._paths: tuple[TimedPath, ...] = ()

    def offer(self, plan: PeerPlan, now_s: float) -> str:
        """A peer's plan arrived at mission time `now_s`: keep it, or count why not."""
        reason = self._judge(plan, now_s)
        if reason == ENDED:
            self.ended += 1
            self._last_sent[plan.vehicle] = plan.sent_s
            self.forget(plan.vehicle)
            return reason
        if reason != TAKEN:
            self.refused[reason] += 1
            return reason
        self._last_sent[plan.vehicle] = plan.sent_s
        self._plans[plan.vehicle] = (plan, plan.committed())
        self.taken += 1
        self._rebuild()
        return TAKEN

    def _judge(self, plan: PeerPlan, now_s: float) -> str:
        if plan.vehicle == self.own_id or plan.problem() is not None:
            return MALFORMED
        if plan.sent_s > now_s + self.max_ahead_s:
            return MALFORMED
        if plan.sent_s <= self._last_sent.get(plan.vehicle, -math.inf):
            return STALE  # out of order, or the same again
        if now_s - plan.sent_s > self.max_age_s:
            return STALE
        if min(plan.committed_until_s, float(plan.times_s[-1])) < now_s:
            return ENDED
        return TAKEN

    def forget(self, vehicle: str) -> None:
        if self._plans.pop(vehicle, None) is not None:
            self._rebuild()

    def paths(self, now_s: float) -> tuple[TimedPath, ...]:
        """The committed parts still ahead at `now_s` (a part flown by then is dropped)."""
        gone = [v for v, (_, p) in self._plans.items() if p.end_s < now_s]
        for v in gone:
            del self._plans[v]
        if gone:
            self._rebuild()
        return self._paths

    def plan_of(self, vehicle: str) -> PeerPlan | None:
        kept = self._plans.get(vehicle)
        return None if kept is None else kept[0]

    def _rebuild(self) -> None:
        self._paths = tuple(self._plans[v][1] for v in sorted(self._plans))
        self.revision += 1
