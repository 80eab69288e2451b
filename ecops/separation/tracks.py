"""Predicted 3-D paths: what other aircraft will do over the next tens of seconds.

* `PeerTrack`: a reported state (position, velocity, height, climb rate, the time of the
  report, and optionally the height the aircraft is commanded to and the circle it holds on).
  Predicted at constant velocity, levelling off at its commanded height.
* `TimedPath`: a piecewise-linear path in time, the common form of every prediction: straight
  pieces, and circling pieces on which the aircraft is anywhere on a circle (the phase of a
  loiter is not worth predicting). Committed plans of peers are `TimedPath.straight`.
* `LastMission` + `autopilot_path`: what an aircraft whose companion died flies by itself. Its
  autopilot holds the last 4-item mission (Home, Current, Next, Home): it carries on to the
  active item (Current, or Next once Current was reached), then Next, then flies Home and
  circles there forever (`NAV_LOITER_UNLIM`). If its link-loss failsafe is on, it turns for
  home in RTL once the failsafe fires (at the RTL altitude, on the RTL circle).

Positions are local [north_m, east_m], heights metres above home, times seconds of one clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ecops.geo import GeoPoint, LocalFrame
from ecops.waypoints import FourItemMission

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
NE = tuple[float, float]


@dataclass(frozen=True)
class Hold:
    """Circling `centre_ne_m` at `radius_m` (the position on the circle is not predicted)."""

    centre_ne_m: NE
    radius_m: float


@dataclass(frozen=True, eq=False)
class TimedPath:
    """Samples of a predicted path, linear in time between them.

    `radius_m[k] > 0` makes the piece from sample k to k + 1 a circling piece: the aircraft is
    somewhere on the circle of that radius around `ne_m[k]` (which equals `ne_m[k + 1]`).
    Times never decrease; equal times mark a jump between a straight and a circling piece
    (reaching the loiter circle). Before the first sample the path says nothing; after the last
    one it says nothing either, unless `hold_after` (it stays in its last state forever: the
    aircraft circles home). The position is uncertain by `uncertainty_m` plus
    `uncertainty_growth_mps` per second after the first sample: conflict checks add it to the
    horizontal minimum."""

    times_s: FloatArray
    ne_m: FloatArray
    alt_m: FloatArray
    radius_m: FloatArray
    hold_after: bool = False
    uncertainty_m: float = 0.0
    uncertainty_growth_mps: float = 0.0
    label: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, dtype=np.float64).reshape(-1)
        ne = np.asarray(self.ne_m, dtype=np.float64).reshape(-1, 2)
        alt = np.asarray(self.alt_m, dtype=np.float64).reshape(-1)
        rad = np.asarray(self.radius_m, dtype=np.float64).reshape(-1)
        if t.size == 0 or not (t.size == ne.shape[0] == alt.size == rad.size):
            raise ValueError("TimedPath needs as many times, positions, heights and radii, >= 1")
        if not (np.isfinite(np.concatenate([t, ne.ravel(), alt, rad])).all()
                and math.isfinite(self.uncertainty_m)
                and math.isfinite(self.uncertainty_growth_mps)):
            raise ValueError("TimedPath values must be finite")
        if (t[1:] < t[:-1]).any():
            raise ValueError("TimedPath times must not decrease")
        if (rad < 0.0).any() or self.uncertainty_m < 0.0 or self.uncertainty_growth_mps < 0.0:
            raise ValueError("TimedPath radii and uncertainties must be >= 0")
        for name, arr in (("times_s", t), ("ne_m", ne), ("alt_m", alt), ("radius_m", rad)):
            object.__setattr__(self, name, arr)

    @staticmethod
    def straight(times_s: npt.ArrayLike, ne_m: npt.ArrayLike, alt_m: npt.ArrayLike,
                 label: str = "", uncertainty_m: float = 0.0) -> TimedPath:
        """A polyline flown in time (a committed plan): `alt_m` one height or one per sample."""
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        alt = np.broadcast_to(np.asarray(alt_m, dtype=np.float64), t.shape).copy()
        return TimedPath(t, np.asarray(ne_m, dtype=np.float64).reshape(-1, 2), alt,
                         np.zeros(t.size), label=label, uncertainty_m=uncertainty_m)

    @property
    def start_s(self) -> float:
        return float(self.times_s[0])

    @property
    def end_s(self) -> float:
        return math.inf if self.hold_after else float(self.times_s[-1])

    def uncertainty_at(self, t_s: npt.ArrayLike) -> FloatArray:
        dt = np.maximum(np.asarray(t_s, dtype=np.float64) - self.start_s, 0.0)
        return np.asarray(self.uncertainty_m + self.uncertainty_growth_mps * dt)

    def box(self, until_s: float) -> tuple[FloatArray, FloatArray]:
        """Corners (2,), (2,) of a box holding every position of the path up to `until_s`
        (circles and the uncertainty then included)."""
        grow = self.radius_m + float(self.uncertainty_at(np.array(until_s)))
        return (np.min(self.ne_m - grow[:, None], axis=0),
                np.max(self.ne_m + grow[:, None], axis=0))

    def pieces(self, t_lo: FloatArray, t_hi: FloatArray) -> PathPieces:
        """The path on each interval [t_lo, t_hi] (each inside one of its pieces, as the
        merged breakpoints of `encounter` guarantee): ends, heights, circle radius, known."""
        t = self.times_s
        n = t.size
        mid = 0.5 * (t_lo + t_hi)
        k = np.searchsorted(t, mid, side="right") - 1
        known = k >= 0
        if not self.hold_after:
            known &= (k < n - 1) | (mid == t[-1])
        kk = np.clip(k, 0, n - 1)
        k1 = np.minimum(kk + 1, n - 1)
        span = t[k1] - t[kk]
        beyond = (kk == n - 1) | (span <= 0.0)
        radius = self.radius_m[kk]
        circling = radius > 0.0

        def at(tq: FloatArray) -> tuple[FloatArray, FloatArray]:
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                w = np.where(beyond, 0.0, (tq - t[kk]) / np.where(beyond, 1.0, span))
            w = np.clip(w, 0.0, 1.0)
            wn = np.where(circling, 0.0, w)
            ne = self.ne_m[kk] + (self.ne_m[k1] - self.ne_m[kk]) * wn[..., None]
            alt = self.alt_m[kk] + (self.alt_m[k1] - self.alt_m[kk]) * w
            return ne, alt

        ne_lo, alt_lo = at(t_lo)
        ne_hi, alt_hi = at(t_hi)
        return PathPieces(ne_lo, ne_hi, alt_lo, alt_hi, np.where(circling, radius, 0.0), known,
                          self.uncertainty_at(t_hi))

    def position_at(self, t_s: float) -> tuple[NE, float, float] | None:
        """(north/east, height, circle radius) at `t_s`, None where the path says nothing."""
        tq = np.array([float(t_s)])
        p = self.pieces(tq, tq)
        if not bool(p.known[0]):
            return None
        return ((float(p.ne_lo[0, 0]), float(p.ne_lo[0, 1])), float(p.alt_lo[0]),
                float(p.radius_m[0]))


@dataclass(frozen=True, eq=False)
class PathPieces:
    ne_lo: FloatArray  # (M, 2): position (or circle centre) at the start of each interval
    ne_hi: FloatArray
    alt_lo: FloatArray
    alt_hi: FloatArray
    radius_m: FloatArray  # 0 on straight pieces
    known: BoolArray
    uncertainty_m: FloatArray


@dataclass(frozen=True)
class PeerTrack:
    """One aircraft's reported state at `t_s`.

    `target_alt_m`: the height it is commanded to (its layer, or layer + a resolution offset);
    the prediction climbs or descends there at the standard climb rate and levels off. Without
    it the height is extrapolated at `climb_mps` (pure constant velocity). `hold`: it is
    circling (holding pattern, loiter at home); the prediction is then its circle."""

    vehicle: str
    system_id: int
    t_s: float
    ne_m: NE
    alt_m: float
    vel_ne_mps: NE = (0.0, 0.0)
    climb_mps: float = 0.0
    target_alt_m: float | None = None
    hold: Hold | None = None

    def __post_init__(self) -> None:
        nums = (self.t_s, *self.ne_m, self.alt_m, *self.vel_ne_mps, self.climb_mps)
        if not all(math.isfinite(x) for x in nums):
            raise ValueError(f"track of {self.vehicle!r}: values must be finite")
        if self.target_alt_m is not None and not math.isfinite(self.target_alt_m):
            raise ValueError(f"track of {self.vehicle!r}: target_alt_m must be finite")

    @property
    def speed_mps(self) -> float:
        return math.hypot(*self.vel_ne_mps)

    def ne_at(self, t_s: npt.ArrayLike) -> FloatArray:
        """Constant-velocity position at `t_s` (..., 2)."""
        dt = np.asarray(t_s, dtype=np.float64) - self.t_s
        return np.asarray(np.asarray(self.ne_m) + np.asarray(self.vel_ne_mps) * dt[..., None])

    def alt_at(self, t_s: float, climb_mps: float) -> float:
        """Height at `t_s`: towards `target_alt_m` at `climb_mps` when given, else at the
        reported climb rate."""
        dt = t_s - self.t_s
        if self.target_alt_m is None:
            return self.alt_m + self.climb_mps * dt
        return _toward(self.alt_m, self.target_alt_m, climb_mps * max(dt, 0.0))

    def predict(self, now_s: float, until_s: float, climb_mps: float,
                uncertainty_m: float = 0.0, growth_mps: float = 0.0) -> TimedPath:
        """The path from `now_s` to `until_s` (> now_s)."""
        until_s = max(until_s, now_s)
        alt_now = self.alt_at(now_s, climb_mps)
        times = [now_s]
        if self.target_alt_m is not None and climb_mps > 0.0:
            level_s = now_s + abs(self.target_alt_m - alt_now) / climb_mps
            if now_s < level_s < until_s:
                times.append(level_s)
        times.append(until_s)
        t = np.array(times)
        alt = np.array([self.alt_at(x, climb_mps) for x in times])
        if self.hold is not None:
            ne = np.broadcast_to(np.asarray(self.hold.centre_ne_m, dtype=np.float64),
                                 (t.size, 2)).copy()
            rad = np.full(t.size, self.hold.radius_m)
        else:
            ne = self.ne_at(t)
            rad = np.zeros(t.size)
        return TimedPath(t, ne, alt, rad, uncertainty_m=uncertainty_m,
                         uncertainty_growth_mps=growth_mps, label=self.vehicle)


def _toward(x: float, target: float, step: float) -> float:
    if abs(target - x) <= step:
        return target
    return x + math.copysign(step, target - x)


@dataclass(frozen=True)
class LastMission:
    """The 4-item mission an autopilot holds (Home, Current, Next, Home), as local points.

    `active_item` is its MISSION_CURRENT: 1 flying to Current, 2 to Next, 3 home (item 0,
    home, is never flown: ArduPilot keeps it for home, the daemon moves PX4 past it).
    `alt_m` is the height of Current and Next, `home_alt_m` that of the final Home (default
    the same): a vehicle flying a resolution offset should still return at its layer.
    `loiter_radius_m` is the final item's circle."""

    current_ne_m: NE
    next_ne_m: NE
    home_ne_m: NE
    alt_m: float
    active_item: int = 1
    loiter_radius_m: float = 90.0
    home_alt_m: float | None = None

    @property
    def final_alt_m(self) -> float:
        return self.alt_m if self.home_alt_m is None else self.home_alt_m

    def __post_init__(self) -> None:
        nums = (*self.current_ne_m, *self.next_ne_m, *self.home_ne_m, self.alt_m,
                self.loiter_radius_m, self.final_alt_m)
        if not all(math.isfinite(x) for x in nums) or self.loiter_radius_m <= 0.0:
            raise ValueError("LastMission: values must be finite, loiter radius > 0")

    @staticmethod
    def of(mission: FourItemMission, frame: LocalFrame, active_item: int,
           loiter_radius_m: float) -> LastMission:
        """From the mission as uploaded (lat/lon items; one height for all four)."""

        def ne(lat: float, lon: float) -> NE:
            p = frame.point(GeoPoint(lat, lon))
            return (float(p[0]), float(p[1]))

        return LastMission(
            current_ne_m=ne(mission.current.lat, mission.current.lon),
            next_ne_m=ne(mission.next.lat, mission.next.lon),
            home_ne_m=ne(mission.final_home.lat, mission.final_home.lon),
            alt_m=mission.current.alt_m,
            active_item=active_item,
            loiter_radius_m=loiter_radius_m,
            home_alt_m=mission.final_home.alt_m,
        )

    def remaining(self) -> tuple[NE, ...]:
        """The points still to fly, in order; the last is home (circled)."""
        if self.active_item <= 1:
            return (self.current_ne_m, self.next_ne_m, self.home_ne_m)
        if self.active_item == 2:
            return (self.next_ne_m, self.home_ne_m)
        return (self.home_ne_m,)


@dataclass(frozen=True)
class Failsafe:
    """The autopilot's link-loss failsafe: RTL `after_s` after the companion fell silent,
    home at `alt_m` (its RTL altitude: the vehicle's layer), circling at `radius_m`."""

    after_s: float
    alt_m: float
    radius_m: float = 80.0


@dataclass
class _Builder:
    """Horizontal samples of a path under construction."""

    t: list[float] = field(default_factory=list)
    ne: list[NE] = field(default_factory=list)
    radius: list[float] = field(default_factory=list)

    def add(self, t_s: float, ne: NE, radius_m: float = 0.0) -> None:
        self.t.append(t_s)
        self.ne.append(ne)
        self.radius.append(radius_m)

    def fly(self, to: NE, speed_mps: float, stop_s: float, *, short_m: float = 0.0) -> bool:
        """Straight to `to`, ending `short_m` before it; False when cut off at `stop_s`."""
        t0, p0 = self.t[-1], self.ne[-1]
        d = math.dist(p0, to)
        go = max(d - short_m, 0.0)
        if go <= 0.0:
            return True
        ux, uy = (to[0] - p0[0]) / d, (to[1] - p0[1]) / d
        arrive = t0 + go / speed_mps
        if arrive > stop_s:
            s = (stop_s - t0) * speed_mps
            self.add(stop_s, (p0[0] + ux * s, p0[1] + uy * s))
            return False
        self.add(arrive, (p0[0] + ux * go, p0[1] + uy * go))
        return True


def autopilot_path(last: PeerTrack, mission: LastMission, until_s: float, *, climb_mps: float,
                   speed_mps: float | None = None, failsafe: Failsafe | None = None,
                   uncertainty_m: float = 0.0, growth_mps: float = 0.0) -> TimedPath:
    """What the aircraft flies by itself from its last report on, up to at least `until_s`.

    Straight legs at `speed_mps` (default: its last ground speed) from the reported position
    to each remaining point; the final leg ends on the home circle, which it then holds
    forever (`hold_after`). With a `failsafe`, from `last.t_s + failsafe.after_s` on it flies
    straight home instead and holds on the RTL circle. Heights: towards the mission's height
    at `climb_mps`, then (failsafe) towards the RTL altitude. Turns are not modelled: give
    `uncertainty_m` of about a turn diameter."""
    speed = speed_mps if speed_mps is not None else max(last.speed_mps, 1.0)
    if speed <= 0.0 or not math.isfinite(speed):
        raise ValueError(f"autopilot_path: speed {speed!r} must be > 0")
    t0 = last.t_s
    rtl_s = math.inf if failsafe is None else t0 + max(failsafe.after_s, 0.0)
    b = _Builder()
    b.add(t0, last.ne_m)
    home = mission.home_ne_m
    points = mission.remaining()
    reached = True
    home_leg_s = math.inf  # when it turns for the final Home (and its height)
    for i, p in enumerate(points):
        final = i == len(points) - 1
        if final:
            home_leg_s = b.t[-1]
        if not b.fly(p, speed, rtl_s, short_m=mission.loiter_radius_m if final else 0.0):
            reached = False  # the failsafe fired on the way
            break
    if reached:
        b.add(b.t[-1], home, mission.loiter_radius_m)
        radius = mission.loiter_radius_m
        if failsafe is not None:
            # circling on the mission's loiter until the failsafe, then on the RTL circle
            if rtl_s > b.t[-1]:
                b.add(rtl_s, home, radius)
            radius = failsafe.radius_m
            b.add(b.t[-1], home, radius)
    else:
        assert failsafe is not None
        radius = failsafe.radius_m
        b.fly(home, speed, math.inf, short_m=radius)
        b.add(b.t[-1], home, radius)
    end = max(until_s, b.t[-1])
    b.add(end, home, radius)
    # heights: piecewise linear, breakpoints added to the horizontal samples
    commands = [(t0, mission.alt_m)]
    if home_leg_s < rtl_s:
        commands.append((home_leg_s, mission.final_alt_m))
    if failsafe is not None and math.isfinite(rtl_s):
        commands.append((rtl_s, failsafe.alt_m))
    prof_t, prof_a = _profile(last.alt_m, commands, climb_mps)
    t, ne, rad = _insert_times(b, [x for x in prof_t if t0 < x < end])
    alt = np.interp(t, prof_t, prof_a)
    return TimedPath(t, ne, alt, rad, hold_after=True, uncertainty_m=uncertainty_m,
                     uncertainty_growth_mps=growth_mps, label=last.vehicle)


def _profile(alt0: float, commands: Sequence[tuple[float, float]],
             climb_mps: float) -> tuple[list[float], list[float]]:
    """Heights (breakpoints) of an aircraft told, at each command's time, to go to its height:
    it climbs or descends there at `climb_mps` and levels off, until the next command."""
    ts = [commands[0][0]]
    alts = [alt0]
    for i, (start, target) in enumerate(commands):
        stop = commands[i + 1][0] if i + 1 < len(commands) else math.inf
        if start > ts[-1]:  # level until this command
            ts.append(start)
            alts.append(alts[-1])
        a = alts[-1]
        if climb_mps <= 0.0 or a == target:
            continue
        reach = start + abs(target - a) / climb_mps
        if reach <= stop:
            ts.append(reach)
            alts.append(target)
        else:
            ts.append(stop)
            alts.append(a + math.copysign(climb_mps * (stop - start), target - a))
    return ts, alts


def _insert_times(b: _Builder, extra: Sequence[float]) -> tuple[FloatArray, FloatArray,
                                                                   FloatArray]:
    """The builder's samples with samples added at `extra` times (interpolated on straight
    pieces, the centre on circling pieces)."""
    t = list(b.t)
    ne = list(b.ne)
    rad = list(b.radius)
    for x in sorted(extra):
        k = int(np.searchsorted(np.array(t), x, side="right")) - 1
        if k < 0 or k >= len(t) - 1 or t[k] == x:
            continue
        if rad[k] > 0.0:
            p = ne[k]
        else:
            w = (x - t[k]) / (t[k + 1] - t[k])
            p = (ne[k][0] + (ne[k + 1][0] - ne[k][0]) * w,
                 ne[k][1] + (ne[k + 1][1] - ne[k][1]) * w)
        t.insert(k + 1, x)
        ne.insert(k + 1, p)
        rad.insert(k + 1, rad[k])
    return np.array(t), np.array(ne, dtype=np.float64).reshape(-1, 2), np.array(rad)
