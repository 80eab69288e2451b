"""Waypoint generation (SPEC 2.2): committed trajectory, evolving path, 4-item missions.

Pure and deterministic: time comes in as `now_s`, positions as local [north_m, east_m].

The 1 Hz behaviour keeps a counter. While it is below `recommit_ticks` (40) each tick updates
the vehicle's position, advances Current when the vehicle is near it, and hands out a new
4-item mission when Current changed. When it reaches 40 the evolving path (the planner's
output beyond the committed part) is appended to the committed trajectory; the total trajectory
is discretised **evenly in time** with a spacing normalised by the field size and a standard
number of waypoints (spacing = field diagonal / N at cruise speed); the committed part is moved
forward; the mission and the display waypoints are sent; the counter goes back to zero.

Every mission has exactly four items, **Home, Current, Next, Home**: Home (the ground station)
first and last for fail-safe, so an aircraft that hears nothing more flies Next and goes Home.
Current is the first waypoint ahead of the vehicle when the mission is made.

The aircraft flies straight legs between waypoints, not the planned curve: where the path bends
round a no-fly area an evenly-timed chord would cut through it (a 180 m chord across a 60 m
turn passes 60 m inside the arc). With a `KeepOut`, legs that come nearer a no-fly area (or the
field edge) than its clearance are split at their mid-time, again and again, until they keep
clear: the even-in-time waypoints stay, and only the legs that need it get more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from ecops.geo import FloatArray, GeoPoint, LocalFrame
from ecops.mission import Mission

BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A timed path: `times_s` (N,) strictly increasing, `ne` (N, 2) [north_m, east_m].

    `marks_s` are times that must become waypoints when the path is discretised: the moments
    the plan visits a target. Evenly spaced samples alone would cut the corner at a target and
    could miss it by more than the visit radius. `mark_ne` (optional, one per mark, in the
    order given) is where that waypoint goes: the target itself. A plan counts a target as
    visited when its path comes within the visit radius, and evolution pushes paths to the edge
    of it (shorter is cheaper); an aircraft sent to a point 49 m from the target passes it
    outside 50 m as soon as it turns in a little early. The path itself is left as planned.
    """

    times_s: FloatArray
    ne: FloatArray
    marks_s: tuple[float, ...] = ()
    mark_ne: tuple[tuple[float, float] | None, ...] = ()

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, dtype=float).reshape(-1)
        p = np.asarray(self.ne, dtype=float).reshape(-1, 2)
        if t.size == 0 or t.size != p.shape[0]:
            raise ValueError("a trajectory needs N >= 1 times and N positions")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("trajectory times and positions must be finite")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("trajectory times must be strictly increasing")
        t.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "times_s", t)
        object.__setattr__(self, "ne", p)
        if self.mark_ne and len(self.mark_ne) != len(self.marks_s):
            raise ValueError("mark_ne needs one entry (or None) per mark")
        where = self.mark_ne or (None,) * len(self.marks_s)
        at: dict[float, tuple[float, float] | None] = {}
        for m, q in zip(self.marks_s, where, strict=True):
            if t[0] <= float(m) <= t[-1] and at.get(float(m)) is None:
                at[float(m)] = None if q is None else (float(q[0]), float(q[1]))
        marks = sorted(at)
        object.__setattr__(self, "marks_s", tuple(marks))
        object.__setattr__(self, "mark_ne", tuple(at[m] for m in marks))

    @classmethod
    def of(cls, times_s: npt.ArrayLike, ne: npt.ArrayLike, marks_s: tuple[float, ...] = (),
           mark_ne: tuple[tuple[float, float] | None, ...] = ()) -> Trajectory:
        return cls(np.asarray(times_s, dtype=float), np.asarray(ne, dtype=float),
                   tuple(marks_s), tuple(mark_ne))

    def mark_position(self, i: int) -> FloatArray:
        """Where mark i's waypoint goes: its given position, else the path there."""
        q = self.mark_ne[i]
        return self.position_at(self.marks_s[i]) if q is None else np.asarray(q, dtype=float)

    def __len__(self) -> int:
        return int(self.times_s.size)

    @property
    def start_s(self) -> float:
        return float(self.times_s[0])

    @property
    def end_s(self) -> float:
        return float(self.times_s[-1])

    def position_at(self, t_s: npt.ArrayLike) -> FloatArray:
        """Linear interpolation in time, clamped at both ends; shape (..., 2)."""
        t = np.asarray(t_s, dtype=float)
        north = np.interp(t, self.times_s, self.ne[:, 0])
        east = np.interp(t, self.times_s, self.ne[:, 1])
        return np.stack([north, east], axis=-1)

    def clipped(self, t0_s: float, t1_s: float) -> Trajectory:
        """The part between t0 and t1 (clamped to the trajectory), ends interpolated."""
        t0 = max(t0_s, self.start_s)
        t1 = min(t1_s, self.end_s)
        if t1 <= t0:
            return Trajectory.of([t0], self.position_at(t0)[None, :])
        inner = (self.times_s > t0) & (self.times_s < t1)
        times = np.concatenate([[t0], self.times_s[inner], [t1]])
        return Trajectory.of(times, self.position_at(times), self.marks_s, self.mark_ne)

    def shifted(self, dt_s: float) -> Trajectory:
        """The same path flown `dt_s` later."""
        return Trajectory.of(self.times_s + dt_s, self.ne, tuple(m + dt_s for m in self.marks_s),
                             self.mark_ne)

    def then(self, other: Trajectory) -> Trajectory:
        """This trajectory followed by the part of `other` after this one's end."""
        tail = other.times_s > self.end_s
        later = [i for i, m in enumerate(other.marks_s) if m > self.end_s]
        return Trajectory.of(
            np.concatenate([self.times_s, other.times_s[tail]]),
            np.concatenate([self.ne, other.ne[tail]]),
            (*self.marks_s, *(other.marks_s[i] for i in later)),
            (*self.mark_ne, *(other.mark_ne[i] for i in later)),
        )


@dataclass(frozen=True, eq=False)
class KeepOut:
    """Where a straight waypoint leg must not go, in the local frame: the no-fly areas grown by
    `clearance_m` and everything outside the field shrunk by it."""

    clearance_m: float
    no_fly: BaseGeometry | None  # union of the grown no-fly areas (None: there are none)
    inner_field: BaseGeometry | None  # the shrunk field (None: no field constraint)

    @classmethod
    def of_mission(cls, mission: Mission, clearance_m: float) -> KeepOut:
        if not (math.isfinite(clearance_m) and clearance_m >= 0.0):
            raise ValueError("clearance must be finite and >= 0")
        grown = [Polygon(z.polygon_ne).buffer(clearance_m, join_style="mitre")
                 for z in mission.no_fly]
        no_fly = shapely.union_all(grown) if grown else None
        inner = Polygon(mission.field_ne).buffer(-clearance_m) if mission.field_ne else None
        if no_fly is not None:
            shapely.prepare(no_fly)
        if inner is not None:
            shapely.prepare(inner)
        return cls(clearance_m, no_fly, inner)

    def bad_legs(self, ne: npt.ArrayLike) -> BoolArray:
        """One flag per leg of the polyline `ne` (N, 2): True where it is not clear."""
        p = np.asarray(ne, dtype=float).reshape(-1, 2)
        if p.shape[0] < 2:
            return np.zeros(0, dtype=bool)
        lines = shapely.linestrings(np.stack([p[:-1], p[1:]], axis=1))
        bad = np.zeros(p.shape[0] - 1, dtype=bool)
        if self.no_fly is not None:
            bad |= shapely.intersects(lines, self.no_fly)
        if self.inner_field is not None:
            bad |= ~shapely.covers(self.inner_field, lines)
        return np.asarray(bad, dtype=bool)


def field_size_m(field_ne: npt.ArrayLike) -> float:
    """Size of the operating field: the diagonal of its bounding box, metres."""
    pts = np.asarray(field_ne, dtype=float).reshape(-1, 2)
    if pts.shape[0] < 2:
        raise ValueError("a field needs at least two corner points")
    return float(np.hypot(*(pts.max(axis=0) - pts.min(axis=0))))


def waypoint_spacing_s(field_m: float, standard_waypoints: int, speed_mps: float) -> float:
    """Time between waypoints: the field's size split into `standard_waypoints` legs."""
    if field_m <= 0 or standard_waypoints < 1 or speed_mps <= 0:
        raise ValueError("field size, waypoint count and speed must be positive")
    return field_m / standard_waypoints / speed_mps


def discretise(traj: Trajectory, spacing_s: float, *, epoch_s: float | None = None,
               from_s: float | None = None, keep_out: KeepOut | None = None,
               max_splits: int = 4) -> Trajectory:
    """Sample `traj` evenly in time every `spacing_s`, on a grid anchored at `epoch_s`.

    Anchoring the grid (e.g. at activation) keeps waypoints where they were from one re-commit
    to the next when the path there did not change. Samples start at the last grid time at or
    before `from_s` (default: the trajectory's start); the trajectory's end (home) is always the
    last waypoint, and so is every mark (target visit) after the first sample, placed at the
    mark's position (the target) when it has one; grid samples closer than a quarter spacing to
    a mark give way to it.
    """
    if spacing_s <= 0:
        raise ValueError("spacing must be positive")
    epoch = traj.start_s if epoch_s is None else epoch_s
    start = traj.start_s if from_s is None else max(from_s, traj.start_s)
    k0 = math.floor((start - epoch) / spacing_s + 1e-9)
    k1 = math.ceil((traj.end_s - epoch) / spacing_s - 1e-9)
    grid = epoch + spacing_s * np.arange(k0, k1 + 1, dtype=float)
    grid = grid[(grid >= traj.start_s - 1e-9) & (grid < traj.end_s - 1e-6 * spacing_s)]
    if grid.size == 0 or grid[0] > start + 1e-9:
        grid = np.concatenate([[max(start, traj.start_s)], grid])
    inside = [i for i, m in enumerate(traj.marks_s) if grid[0] < m < traj.end_s]
    marks = np.asarray([traj.marks_s[i] for i in inside], dtype=float)
    if marks.size:
        near = np.min(np.abs(grid[1:, None] - marks[None, :]), axis=1) < 0.25 * spacing_s
        grid = np.sort(np.concatenate([grid[:1], grid[1:][~near], marks]))
    times = np.concatenate([grid, [traj.end_s]])
    times = times[np.concatenate([np.diff(times) > 1e-9, [True]])]
    ne, kept = _sample(traj, times, inside)
    for _ in range(max_splits if keep_out is not None else 0):
        assert keep_out is not None
        bad = keep_out.bad_legs(ne)
        if not bad.any():
            break
        mid = 0.5 * (times[:-1][bad] + times[1:][bad])
        times = np.sort(np.concatenate([times, mid]))
        ne, kept = _sample(traj, times, inside)
    return Trajectory.of(times, ne, tuple(kept))


def _sample(traj: Trajectory, times: FloatArray, marks: list[int]
            ) -> tuple[FloatArray, list[float]]:
    """The path at `times`, with each mark's waypoint put where the mark says (the target)."""
    ne = traj.position_at(times)
    kept: list[float] = []
    for i in marks:
        hit = np.flatnonzero(np.abs(times - traj.marks_s[i]) <= 1e-9)
        if hit.size:
            ne[hit[0]] = traj.mark_position(i)
            kept.append(float(traj.marks_s[i]))
    return ne, kept


def first_ahead(waypoints: FloatArray, position_ne: npt.ArrayLike, *, from_index: int = 0,
                near_m: float | npt.ArrayLike = 0.0, window: int | None = 4) -> int:
    """Index of the first waypoint ahead of the vehicle, never before `from_index`.

    The vehicle is projected onto the nearest of the next `window` legs (all remaining legs if
    None); the waypoint that ends that leg is ahead. The window keeps progress local: a path
    that comes back near itself (out and home again) must not make Current jump to the return
    leg. If the vehicle is already within `near_m` of it, the next one is (advancing the
    waypoint data, SPEC 2.2). The last waypoint (home) is never passed.
    """
    wp = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    n = wp.shape[0]
    last = n - 1
    floor = min(max(from_index, 0), last)
    # Legs start at the one leading into `from_index`: the vehicle may still be on it.
    i0 = max(floor - 1, 0)
    pos = np.asarray(position_ne, dtype=float).reshape(2)
    if floor == last:
        return last
    stop = last if window is None else min(last, i0 + window)
    a = wp[i0:stop]
    b = wp[i0 + 1:stop + 1]
    ab = b - a
    len2 = np.einsum("ij,ij->i", ab, ab)
    u = np.clip(np.einsum("ij,ij->i", pos - a, ab) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
    closest = a + u[:, None] * ab
    dist = np.hypot(*(closest - pos).T)
    leg = int(np.argmin(dist))  # first of equals: the earliest leg, so we never skip ahead
    ahead = i0 + leg + 1
    if u[leg] >= 1.0:  # abeam of or past the end of that leg: its end is not ahead any more
        ahead += 1
    ahead = max(min(ahead, last), floor)
    near = np.broadcast_to(np.asarray(near_m, dtype=float), (n,))
    while ahead < last and float(np.hypot(*(wp[ahead] - pos))) <= near[ahead]:
        ahead += 1
    return ahead


class ItemKind(Enum):
    WAYPOINT = "waypoint"  # MAV_CMD_NAV_WAYPOINT
    LOITER = "loiter"  # MAV_CMD_NAV_LOITER_UNLIM: hold there until told otherwise


@dataclass(frozen=True)
class MissionItem:
    """One mission item in the form autopilots take: lat/lon, altitude above home."""

    lat: float
    lon: float
    alt_m: float  # relative to home (MAV_FRAME_GLOBAL_RELATIVE_ALT)
    acceptance_radius_m: float
    kind: ItemKind = ItemKind.WAYPOINT


@dataclass(frozen=True)
class FourItemMission:
    """Home, Current, Next, Home (SPEC 2.2). `current_index` points into the waypoint list."""

    home: MissionItem
    current: MissionItem
    next: MissionItem
    final_home: MissionItem
    current_index: int
    made_at_s: float

    @property
    def items(self) -> tuple[MissionItem, MissionItem, MissionItem, MissionItem]:
        return (self.home, self.current, self.next, self.final_home)

    def same_route(self, other: FourItemMission | None, tol_m: float = 1.0) -> bool:
        """True when `other` would send the vehicle to the same places (no re-upload needed)."""
        if other is None:
            return False
        for a, b in zip(self.items, other.items, strict=True):
            d_lat = (a.lat - b.lat) * 111_320.0
            d_lon = (a.lon - b.lon) * 111_320.0 * math.cos(math.radians(a.lat))
            if math.hypot(d_lat, d_lon) > tol_m or abs(a.alt_m - b.alt_m) > tol_m:
                return False
            if a.kind != b.kind:
                return False
        return True


def four_item_mission(frame: LocalFrame, home: GeoPoint, current_ne: npt.ArrayLike,
                      next_ne: npt.ArrayLike, *, alt_m: float, acceptance_radius_m: float,
                      current_index: int = 0, now_s: float = 0.0,
                      final_loiter: bool = True) -> FourItemMission:
    """Build Home, Current, Next, Home from local positions."""
    cur = frame.to_geo(np.asarray(current_ne, dtype=float))
    nxt = frame.to_geo(np.asarray(next_ne, dtype=float))
    home_item = MissionItem(home.lat, home.lon, alt_m, acceptance_radius_m)
    return FourItemMission(
        home=home_item,
        current=MissionItem(float(cur[0]), float(cur[1]), alt_m, acceptance_radius_m),
        next=MissionItem(float(nxt[0]), float(nxt[1]), alt_m, acceptance_radius_m),
        final_home=MissionItem(home.lat, home.lon, alt_m, acceptance_radius_m,
                               ItemKind.LOITER if final_loiter else ItemKind.WAYPOINT),
        current_index=current_index,
        made_at_s=now_s,
    )


@dataclass(frozen=True)
class WaypointParams:
    field_size_m: float
    cruise_speed_mps: float
    altitude_m: float  # above home
    recommit_ticks: int = 40
    tick_period_s: float = 1.0  # the 1 Hz behaviour's period (sim s): the counter's unit
    standard_waypoints: int = 24
    commit_horizon_s: float = 30.0
    near_waypoint_m: float = 40.0
    acceptance_radius_m: float = 30.0
    retime_min_s: float = 2.0  # re-time the plan when the vehicle is this late (or early)
    # The longest a plan's visit (first inside the visit radius, what the planner counts) comes
    # before its mark (the closest approach): 2 x visit radius / speed. The committed part never
    # ends in between (see `_commit_end`).
    visit_span_s: float = 0.0
    final_loiter: bool = True  # last item holds at home (NAV_LOITER_UNLIM)
    visit_radius_m: float = 0.0  # a target's mark is reached once its target is visited

    @property
    def spacing_s(self) -> float:
        return waypoint_spacing_s(self.field_size_m, self.standard_waypoints,
                                  self.cruise_speed_mps)

    @property
    def join_tolerance_m(self) -> float:
        """How far an evolving path may start from the committed end and still be joined."""
        return max(self.near_waypoint_m, self.cruise_speed_mps * self.spacing_s)


@dataclass(frozen=True)
class CommitPoint:
    """Where the committed trajectory ends: the planner evolves the path from here."""

    t_s: float
    ne: tuple[float, float]
    heading_rad: float  # compass heading of the last committed leg


@dataclass(frozen=True)
class WaypointOutput:
    upload: FourItemMission | None = None  # send this to the autopilot
    display: Trajectory | None = None  # waypoints for the ground station (on re-commit)
    recommitted: bool = False
    rejected_evolving: bool = False  # the evolving path did not start at the commit point


class WaypointGenerator:
    """The 1 Hz waypoint behaviour of one vehicle (SPEC 2.2), as a pure state machine."""

    def __init__(self, params: WaypointParams, frame: LocalFrame, home: GeoPoint,
                 keep_out: KeepOut | None = None) -> None:
        self.params = params
        self.keep_out = keep_out
        self.frame = frame
        self.home = home
        self.home_ne = frame.point(home).reshape(2)
        self.counter = 0
        self._last_tick_s: float | None = None
        self.epoch_s: float | None = None
        self.total: Trajectory | None = None
        self.committed: Trajectory | None = None
        self.waypoints: Trajectory | None = None
        self.current_index = 0
        self.last_upload: FourItemMission | None = None
        self.time_shift_s = 0.0  # total re-timing applied so far (the planner must follow)
        self._last_ne: FloatArray | None = None  # the vehicle at the last tick
        self._from_ne: FloatArray | None = None  # ...and at the one before (this tick's start)
        self._visited_ne: list[FloatArray] = []  # targets visited, where (`note_visit`)

    @property
    def active(self) -> bool:
        return self.waypoints is not None

    def commit_point(self) -> CommitPoint | None:
        if self.committed is None:
            return None
        c = self.committed
        end = c.ne[-1]
        if len(c) >= 2:
            d = c.ne[-1] - c.ne[-2]
        elif self.total is not None and self.total.end_s > c.end_s:
            d = self.total.position_at(c.end_s + 1.0) - end
        else:
            d = np.zeros(2)
        heading = math.atan2(float(d[1]), float(d[0])) % (2 * math.pi)
        return CommitPoint(c.end_s, (float(end[0]), float(end[1])), heading)

    def tick(self, now_s: float, position_ne: npt.ArrayLike,
             evolving: Trajectory | None = None, *, force_upload: bool = False) -> WaypointOutput:
        """One 1 Hz tick. `evolving` is the planner's latest path beyond the commit point."""
        pos = np.asarray(position_ne, dtype=float).reshape(2)
        p = self.params
        # Where the vehicle flew since the last tick (a tick may come seconds late on a busy
        # CPU): a target's waypoint counts as reached if that stretch came near it.
        self._from_ne = pos if self._last_ne is None else self._last_ne
        self._last_ne = pos
        if self.waypoints is None:
            # The first time: set the initial flight plan and the Home waypoint.
            if evolving is None:
                return WaypointOutput()
            self.epoch_s = now_s
            self._last_tick_s = now_s
            return self._recommit(now_s, pos, evolving, first=True)
        # The counter counts 1 Hz periods of (sim) time, not calls: on a busy CPU ticks are
        # skipped, and counting calls would stretch "40 ticks" to minutes, long after the
        # committed part has been flown.
        last = self._last_tick_s if self._last_tick_s is not None else now_s - p.tick_period_s
        self._last_tick_s = now_s
        steps = max(1, round((now_s - last) / p.tick_period_s))
        moved = self._leave_visited_mark(pos)
        if self.counter >= p.recommit_ticks:
            return self._recommit(now_s, pos, evolving, first=False)
        self.counter = min(self.counter + steps, p.recommit_ticks)
        return WaypointOutput(upload=self._advance(now_s, pos, force=force_upload or moved))

    def _leave_visited_mark(self, pos: FloatArray) -> bool:
        """Current is a visited target's waypoint: on to the first waypoint ahead (before any
        re-timing, which measures the lag to Current). Whether Current moved."""
        assert self.waypoints is not None
        wp, i = self.waypoints, self.current_index
        if not (self._is_mark(i) and self._visited(wp.ne[i])) or i >= len(wp) - 1:
            return False
        self.current_index = max(i + 1, first_ahead(wp.ne, pos, from_index=i,
                                                    near_m=self._near()))
        return True

    def note_visit(self, target_ne: npt.ArrayLike) -> None:
        """The target at `target_ne` was visited (the daemon saw the track pass within the
        visit radius, between ticks or not): its mark counts as reached, however far the
        1 Hz positions' straight stretches stayed from it. Otherwise Current is held at that
        mark for good, the same route is never sent again, and the aircraft, its mission
        flown, circles home with the rest of its plan unflown."""
        self._visited_ne.append(np.asarray(target_ne, dtype=float).reshape(2))

    def rejoin(self, now_s: float, position_ne: npt.ArrayLike) -> FourItemMission | None:
        """The autopilot link is back: Current from the vehicle's position now, wherever it is.

        Current is never before the waypoint it was heading for when the link dropped, so the
        vehicle rejoins the commanded path instead of re-flying it; the search looks
        two legs ahead at most and never past a target's waypoint (a vehicle off the path may be
        nearer a later leg than the one it was flying).
        """
        if self.waypoints is None:
            return None
        pos = np.asarray(position_ne, dtype=float).reshape(2)
        self._last_tick_s = now_s  # the counter stood still while the link was down
        self._from_ne = self._last_ne = pos  # (where it flew meanwhile is not known)
        floor = self.current_index
        idx = first_ahead(self.waypoints.ne, pos, from_index=floor, near_m=self._near(),
                          window=2)
        # Never rejoin past a target the vehicle was still on its way to: off the path, a
        # later leg (the way back home, say) can be nearer than the one it was flying.
        marks = [i for i in range(floor, idx)
                 if self._is_mark(i) and not self._visited(self.waypoints.ne[i])]
        self.current_index = self._clear_rejoin(pos, marks[0] if marks else idx)
        self._retime(now_s, pos)
        self.last_upload = self._mission(now_s)
        return self.last_upload

    def _clear_rejoin(self, pos: FloatArray, idx: int) -> int:
        """The vehicle flies straight from where it is to Current. Off its path (it turned for
        home in a dropout) that line can cross a no-fly area the path goes round: then rejoin
        at the nearest waypoint it can reach clear, ahead first (never past a target's
        waypoint), else back along the path."""
        if self.keep_out is None:
            return idx
        assert self.waypoints is not None
        wp = self.waypoints.ne
        keep = self.keep_out

        def clear(j: int) -> bool:
            return not bool(keep.bad_legs(np.stack([pos, wp[j]])).any())

        if clear(idx):
            return idx
        ahead: list[int] = []
        for j in range(idx + 1, min(idx + 3, len(wp) - 1) + 1):
            if self._is_mark(j - 1):
                break
            ahead.append(j)
        behind = list(range(idx - 1, max(idx - 6, -1), -1))
        for j in ahead + behind:
            if clear(j):
                return j
        return idx

    def lag_s(self, now_s: float, position_ne: npt.ArrayLike) -> float:
        """How late the vehicle is on the plan: its straight-line arrival at Current minus the
        time the plan has it there (negative: early)."""
        if self.waypoints is None:
            return 0.0
        pos = np.asarray(position_ne, dtype=float).reshape(2)
        i = self.current_index
        eta = now_s + float(np.hypot(*(self.waypoints.ne[i] - pos))) / self.params.cruise_speed_mps
        return eta - float(self.waypoints.times_s[i])

    def _retime(self, now_s: float, pos: FloatArray) -> float:
        """Shift the plan in time to where the vehicle really is (SPEC 2.2 discretises evenly in
        *time*: a vehicle held up by a dropout must not have the waypoints it has not flown yet
        cut away as past). Returns the shift applied (0 below `retime_min_s`)."""
        dt = self.lag_s(now_s, pos)
        if abs(dt) < self.params.retime_min_s:
            return 0.0
        assert self.waypoints is not None and self.total is not None
        assert self.committed is not None and self.epoch_s is not None
        self.waypoints = self.waypoints.shifted(dt)
        self.total = self.total.shifted(dt)
        self.committed = self.committed.shifted(dt)
        self.epoch_s += dt
        self.time_shift_s += dt
        return dt

    def _recommit(self, now_s: float, pos: FloatArray, evolving: Trajectory | None,
                  *, first: bool) -> WaypointOutput:
        p = self.params
        rejected = False
        on_way_s: float | None = None  # the plan time of Current: marks from here not reached
        if first:
            assert evolving is not None
            total = evolving
        else:
            assert self.committed is not None and self.total is not None
            assert self.waypoints is not None
            dt = self._retime(now_s, pos)
            on_way_s = float(self.waypoints.times_s[self.current_index])
            if evolving is not None and dt != 0.0:
                evolving = evolving.shifted(dt)  # planned from the commit point before the shift
            total = self.total
            if evolving is not None:
                start = evolving.position_at(self.committed.end_s)
                gap = float(np.hypot(*(start - self.committed.ne[-1])))
                if evolving.end_s > self.committed.end_s and gap <= p.join_tolerance_m:
                    total = self.committed.then(evolving)
                else:
                    rejected = True
        # Keep a little flown history only: waypoints are cut from just behind the vehicle.
        total = total.clipped(max(total.start_s, now_s - 2.0 * p.spacing_s), total.end_s)
        self.total = total
        prev_end = self.committed.end_s if self.committed is not None else total.start_s
        commit_end = self._commit_end(total, max(prev_end, now_s + p.commit_horizon_s))
        self.committed = total.clipped(total.start_s, commit_end)
        assert self.epoch_s is not None
        self.waypoints = discretise(total, p.spacing_s, epoch_s=self.epoch_s,
                                    from_s=now_s - p.spacing_s, keep_out=self.keep_out)
        idx = first_ahead(self.waypoints.ne, pos, from_index=0, near_m=self._near())
        self.current_index = self._not_past_unreached(idx, pos, on_way_s)
        self.counter = 0
        mission = self._mission(now_s)
        # Bandwidth is scarce: an unchanged route is not sent again.
        upload = None if mission.same_route(self.last_upload) else mission
        self.last_upload = mission
        return WaypointOutput(upload=upload, display=self.waypoints, recommitted=True,
                              rejected_evolving=rejected)

    def _not_past_unreached(self, idx: int, pos: FloatArray, on_way_s: float | None) -> int:
        """Current on new waypoints is found by where the vehicle is, which can be past a
        target's waypoint it never reached: a vehicle held up off its path (it turned for home
        while an upload kept failing) was 236 m from its target, on the path's way back, and
        the re-commit made a waypoint beyond the target Current. A target's waypoint at or
        after the old Current is kept as Current until the vehicle has been near it (as
        `_advance` does)."""
        if on_way_s is None:
            return idx
        assert self.waypoints is not None
        wp = self.waypoints
        for i in range(idx):
            if (self._is_mark(i) and float(wp.times_s[i]) >= on_way_s - 1e-6
                    and not self._been_near(wp.ne[i], pos)):
                return i
        return idx

    def _been_near(self, q: FloatArray, pos: FloatArray) -> bool:
        """Did the vehicle come within twice the acceptance radius of `q` since the last tick
        (the straight stretch from where it was then to `pos`), or is `q` a visited target?"""
        if self._visited(q):
            return True
        a = pos if self._from_ne is None else self._from_ne
        ab = pos - a
        denom = float(ab @ ab)
        u = 0.0 if denom <= 0.0 else min(1.0, max(0.0, float((q - a) @ ab) / denom))
        closest = a + u * ab
        return float(np.hypot(*(q - closest))) <= 2.0 * self.params.acceptance_radius_m

    def _visited(self, q: FloatArray) -> bool:
        """Is `q` (a mark: a target's waypoint) where a visited target was?"""
        near = max(self.params.visit_radius_m, self.params.acceptance_radius_m)
        return any(float(np.hypot(*(q - v))) <= near for v in self._visited_ne)

    def _commit_end(self, total: Trajectory, want_s: float) -> float:
        """The committed part ends at `want_s`, or at a mark up to `visit_span_s` later. The
        planner, re-rooted at the commit point, drops the tasks its plan has visited by then
        (first inside the visit radius); a mark (the closest approach, where the waypoint
        is) a few seconds after the end would be left to the evolving part, whose plan no
        longer visits that task: the target's waypoint vanished at the re-commit and the
        aircraft passed it at 52 m (Fig. 11, two vehicles, a fresh-clone `make test`)."""
        end = min(total.end_s, want_s)
        for m in total.marks_s:
            if end < m <= end + self.params.visit_span_s:
                end = min(total.end_s, m)
        return end

    def _advance(self, now_s: float, pos: FloatArray, *, force: bool) -> FourItemMission | None:
        assert self.waypoints is not None
        idx = first_ahead(self.waypoints.ne, pos, from_index=self.current_index,
                          near_m=self._near())
        # A target's waypoint is only passed once the vehicle has been near it: the leg
        # projection alone may call it passed when the vehicle went wide of it.
        for i in range(self.current_index, idx):
            if self._is_mark(i) and not self._been_near(self.waypoints.ne[i], pos):
                idx = i
                break
        if idx == self.current_index and not force:
            return None
        self.current_index = idx
        mission = self._mission(now_s)
        if not force and mission.same_route(self.last_upload):
            return None
        self.last_upload = mission
        return mission

    def _is_mark(self, i: int) -> bool:
        assert self.waypoints is not None
        t = float(self.waypoints.times_s[i])
        return any(abs(t - m) <= 1e-9 for m in self.waypoints.marks_s)

    def _near(self) -> FloatArray:
        """Per waypoint: how near counts as reached. A target's waypoint (a mark) is left to
        the autopilot's own acceptance radius: advancing at `near_waypoint_m` would have the
        aircraft turn for the next one early and pass the target outside the visit radius.
        Nor is a waypoint reached farther out than half the leg into it: where legs were split
        to keep clear of a no-fly area, advancing at `near_waypoint_m` would skip several and
        send the aircraft straight across the corner the split was for."""
        assert self.waypoints is not None
        wp = self.waypoints
        near = np.full(len(wp), self.params.near_waypoint_m)
        if len(wp) >= 2:
            legs = np.hypot(*np.diff(wp.ne, axis=0).T)
            near[1:] = np.minimum(near[1:], 0.5 * legs)
        for m in wp.marks_s:
            near[np.abs(wp.times_s - m) <= 1e-9] = 0.5 * self.params.acceptance_radius_m
        return near

    def _mission(self, now_s: float) -> FourItemMission:
        assert self.waypoints is not None
        wp = self.waypoints.ne
        i = self.current_index
        j = min(i + 1, wp.shape[0] - 1)
        p = self.params
        return four_item_mission(self.frame, self.home, wp[i], wp[j], alt_m=p.altitude_m,
                                 acceptance_radius_m=p.acceptance_radius_m,
                                 current_index=i, now_s=now_s, final_loiter=p.final_loiter)


@dataclass
class RanOutWatch:
    """Says when a vehicle has flown its whole 4-item mission with its plan unflown.

    The autopilot on the final Home item (flying there or holding) while the generator's Current
    is not the plan's end and tasks remain means no upload came in time (a rule that held
    Current back, a lost upload). Held for `after_s` (an upload just sent is not yet the
    autopilot's mission), it asks once for the mission to be made again from where the vehicle
    is; then it watches afresh."""

    after_s: float = 10.0
    since_s: float | None = None

    def update(self, now_s: float, *, on_final_home: bool, plan_left: bool) -> bool:
        if not (on_final_home and plan_left):
            self.since_s = None
            return False
        if self.since_s is None:
            self.since_s = now_s
            return False
        if now_s - self.since_s < self.after_s:
            return False
        self.since_s = None
        return True
