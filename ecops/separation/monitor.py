"""`SeparationMonitor`: the in-flight rule that resolves predicted conflicts, sans I/O.

One monitor runs in each vehicle's daemon, like the market node: inputs carry `now`
(`own_state`, `peer_state`, `peer_mission`, `peer_lost`, `handle_timer`), outputs are
actions (`AltitudeOffset`, `ResumeLayer`), events and `next_deadline()`.

**Prediction.** Every evaluation (2 Hz) predicts, over [now, now + lookahead]:
own path: constant velocity, height moving to the commanded height (layer + offset) at the
standard climb rate `climb_mps` and levelling there; a live peer (report younger than
`stale_after_s`): the same from its report and its published commanded height; a peer that
fell silent (or whose presence is gone) with a known last 4-item mission: what its autopilot
flies alone (`autopilot_path`: the active item, Next, Home, circling home; with the link-loss
failsafe configured also the RTL branch), with a position uncertainty that grows with time;
silent without a mission: its last track dead-reckoned, for `forget_after_s`.

**Rule** (both sides of a pair apply it the same way, so they agree without talking):

* Of a live pair in predicted conflict, the one with the higher (system id, vehicle id) moves,
  the other keeps its layer. A silent peer cannot move: then this vehicle moves, whatever
  the ids. The rule also lets the lower one move as a last resort when the conflict is still
  predicted `last_resort_s` before it starts (the mover has not resolved it: no room, or it
  is not running this rule).
* The move is a height offset from the layer: +step, -step, +2 step, -2 step (step = the
  vertical minimum; farther, to the altitude limits, when none of those is clear of every
  peer: thin layers put other aircraft one and two steps away), climbs first for a
  designated mover, descents first when it moves for a higher peer (silent or last resort:
  the higher one then climbs, so two movers part), within [floor, ceiling]. A candidate is
  checked against **every** peer's prediction, its own climb or descent included: the first
  one clear of all is taken; else the first clear of the peers it must give way to; else the
  one with the least time in conflict.
* The offset is held until returning to the layer (descent or climb included) is predicted
  clear of every peer, continuously for `clear_hold_s`: no oscillation. A move is not
  changed for another before it could have been flown (step / climb rate).

**Guarantees** (tests/unit/test_separation.py checks them in closed loop): a conflict between
team aircraft flying straight that is first predicted at least the lookahead ahead is resolved
before it starts, for pairs and triples, when the climb rate assumed is what the aircraft
climbs; both sides name the same mover; a move is never taken into a predicted conflict with
a third aircraft when a clear one exists.

**Limits**: aircraft outside the team are not seen. Predictions are constant velocity: a
turning peer is re-predicted at each evaluation, and a turn into conflict inside the lookahead
is detected late. A conflict detected later than the time to climb the step (step /
climb rate, 10 s at 30 m and 3 m/s) may still be lost; an aircraft that climbs slower than
`climb_mps` or an autopilot slow to start the climb leaves less margin. The step leaves
exactly the vertical minimum to a peer at its layer: height-keeping errors eat into it. A
silent peer's predicted path ignores its turns (covered by the uncertainty, not exactly).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from ecops.separation.encounter import Encounter, may_conflict, path_encounter
from ecops.separation.standard import SeparationStandard
from ecops.separation.tracks import Failsafe, LastMission, PeerTrack, TimedPath, autopilot_path


@dataclass(frozen=True)
class MonitorConfig:
    """Tuning of the in-flight rule (seconds in the daemon's clock, metres)."""

    period_s: float = 0.5  # evaluation period: peers' states arrive at >= 2 Hz
    climb_mps: float = 3.0  # standard vertical rate: at most what the slowest aircraft holds
    clear_hold_s: float = 10.0  # return to the layer once clear for this long
    stale_after_s: float = 2.0  # a report older than this: the peer is silent
    forget_after_s: float = 120.0  # a silent peer without a known mission is dropped then
    last_resort_s: float = 20.0
    max_steps: int = 2  # offsets tried first: +-1 .. +-max_steps steps (farther ones, to the
    #                     altitude limits, only when none of these is clear of every peer)
    step_m: float | None = None  # default: the standard's vertical minimum
    silent_uncertainty_m: float = 120.0  # turns the autopilot makes (about a turn diameter)
    silent_growth_mps: float = 1.0  # along-track drift of a silent peer's prediction
    failsafe_after_s: float | None = None  # the autopilots' link-loss failsafe (RTL) delay
    rtl_radius_m: float = 80.0

    def __post_init__(self) -> None:
        for name in ("period_s", "climb_mps", "stale_after_s", "forget_after_s"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x > 0.0):
                raise ValueError(f"MonitorConfig.{name} = {x!r} must be finite and > 0")
        for name in ("clear_hold_s", "last_resort_s", "silent_uncertainty_m",
                     "silent_growth_mps", "rtl_radius_m"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x >= 0.0):
                raise ValueError(f"MonitorConfig.{name} = {x!r} must be finite and >= 0")
        if self.max_steps < 1:
            raise ValueError(f"MonitorConfig.max_steps = {self.max_steps!r} must be >= 1")
        if self.step_m is not None and not (math.isfinite(self.step_m) and self.step_m > 0.0):
            raise ValueError(f"MonitorConfig.step_m = {self.step_m!r} must be > 0")


@dataclass(frozen=True)
class AltitudeOffset:
    """Fly at `alt_m` (= layer + `offset_m`, above home) until told otherwise."""

    offset_m: float
    alt_m: float
    reason: str  # "priority" | "silent_peer" | "last_resort"
    peers: tuple[str, ...]


@dataclass(frozen=True)
class ResumeLayer:
    """Back to the layer `alt_m` (above home)."""

    alt_m: float
    held_s: float


Action = AltitudeOffset | ResumeLayer


@dataclass(frozen=True)
class SeparationEvent:
    t_s: float
    kind: str  # conflict_predicted, resolution_started, resolution_cleared, peer_silent,
    #            peer_forgotten, separation_lost
    data: Mapping[str, object] = field(default_factory=dict, hash=False, compare=False)


@dataclass
class _Peer:
    track: PeerTrack
    lost: bool = False  # presence gone: its companion is dead
    silent_noted: bool = False
    forgotten: bool = False


@dataclass(frozen=True)
class _Assessment:
    offset_m: float
    encounters: Mapping[str, Encounter]  # peers predicted in conflict only
    obliged: tuple[str, ...]  # of those, the peers this vehicle must give way to

    @property
    def clear(self) -> bool:
        return not self.encounters

    def cost(self) -> tuple[int, float, float]:
        tier = 0 if self.clear else (1 if not self.obliged else 2)
        owed = sum(self.encounters[p].conflict_s for p in self.obliged)
        total = sum(e.conflict_s for e in self.encounters.values())
        return (tier, round(owed, 6), round(total, 6))


class SeparationMonitor:
    def __init__(self, own_id: str, own_system_id: int, standard: SeparationStandard,
                 lookahead_s: float = 60.0, *, layer_alt_m: float, floor_m: float,
                 ceiling_m: float, config: MonitorConfig | None = None,
                 peer_layers_m: Mapping[str, float] | None = None) -> None:
        if not (math.isfinite(lookahead_s) and lookahead_s > 0.0):
            raise ValueError(f"lookahead_s = {lookahead_s!r} must be finite and > 0")
        if not (math.isfinite(floor_m) and math.isfinite(ceiling_m) and floor_m <= ceiling_m):
            raise ValueError(f"altitude limits floor {floor_m!r}, ceiling {ceiling_m!r}")
        self.id = own_id
        self.system_id = own_system_id
        self.standard = standard
        self.lookahead_s = lookahead_s
        self.config = config or MonitorConfig()
        self.floor_m = floor_m
        self.ceiling_m = ceiling_m
        self.layer_alt_m = float(layer_alt_m)
        self.peer_layers_m = dict(peer_layers_m or {})
        self.step_m = self.config.step_m or standard.min_vertical_m
        self.offset_m = 0.0
        self._offset_since: float | None = None
        self._moved_at: float | None = None  # the last change of the offset
        self._clear_since: float | None = None
        self._own: PeerTrack | None = None
        self._peers: dict[str, _Peer] = {}
        self._missions: dict[str, LastMission] = {}
        self._predicted: set[str] = set()
        self._lost_sep: set[str] = set()
        self._last_eval: float | None = None
        self._actions: list[Action] = []
        self._events: list[SeparationEvent] = []

    # --- state the daemon reads ------------------------------------------------------------
    @property
    def commanded_alt_m(self) -> float:
        """The height to fly at (and to publish as `target_alt_m`)."""
        return self.layer_alt_m + self.offset_m

    def peers(self) -> tuple[str, ...]:
        return tuple(sorted(self._peers))

    def peer_track(self, vehicle: str) -> PeerTrack | None:
        """The last report held of `vehicle`."""
        p = self._peers.get(vehicle)
        return None if p is None else p.track

    # --- inputs ----------------------------------------------------------------------------
    def own_state(self, track: PeerTrack, now: float) -> None:
        del now
        self._own = track

    def peer_state(self, track: PeerTrack, now: float) -> None:
        """A peer's report (older reports than the one held are ignored)."""
        del now
        if track.vehicle == self.id:
            return
        p = self._peers.get(track.vehicle)
        if p is None:
            self._peers[track.vehicle] = _Peer(track)
        elif track.t_s >= p.track.t_s:
            p.track = track
            p.lost = False
            p.silent_noted = False
            p.forgotten = False

    def peer_mission(self, vehicle: str, mission: LastMission, now: float) -> None:
        """The last 4-item mission a peer uploaded to its autopilot, with its active item (send
        again when the item changes)."""
        del now
        if vehicle != self.id:
            self._missions[vehicle] = mission

    def peer_lost(self, vehicle: str, now: float) -> None:
        """The peer's presence is gone (its companion stopped): predict its autopilot alone."""
        del now
        p = self._peers.get(vehicle)
        if p is not None:
            p.lost = True

    def set_layer(self, alt_m: float) -> None:
        self.layer_alt_m = float(alt_m)

    def handle_timer(self, now: float) -> None:
        """Evaluate: predict, decide, emit."""
        if self._own is None:
            return
        self._last_eval = now
        preds = self._predictions(now)
        self._check_now(now)
        current = self._assess(self.offset_m, preds, now)
        for peer in sorted(current.encounters):
            if peer not in self._predicted:
                e = current.encounters[peer]
                self._event(now, "conflict_predicted", peer=peer, t_cpa_s=e.t_cpa_s,
                            dh_cpa_m=e.dh_cpa_m, dv_cpa_m=e.dv_cpa_m, start_s=e.start_s,
                            end_s=e.end_s, mover=self._mover(peer, now),
                            offset_m=self.offset_m)
        self._predicted = set(current.encounters)
        if current.obliged:
            self._clear_since = None
            self._resolve(current, preds, now)
        elif self.offset_m != 0.0:
            back = self._assess(0.0, preds, now)
            if back.clear:
                if self._clear_since is None:
                    self._clear_since = now
                if now - self._clear_since >= self.config.clear_hold_s:
                    self._set_offset(0.0, now, reason="clear", peers=())
            else:
                self._clear_since = None

    # --- outputs ---------------------------------------------------------------------------
    def actions(self) -> list[Action]:
        out, self._actions = self._actions, []
        return out

    def drain_events(self) -> list[SeparationEvent]:
        out, self._events = self._events, []
        return out

    def next_deadline(self) -> float | None:
        if self._own is None:
            return None
        if self._last_eval is None:
            return self._own.t_s
        return self._last_eval + self.config.period_s

    # --- internals -------------------------------------------------------------------------
    def _key(self, track: PeerTrack) -> tuple[int, str]:
        return (track.system_id, track.vehicle)

    def _outranks(self, peer: str) -> bool:
        """This vehicle is the designated mover of the pair (higher system id, then id)."""
        return (self.system_id, self.id) > self._key(self._peers[peer].track)

    def _live(self, peer: str, now: float) -> bool:
        p = self._peers[peer]
        return not p.lost and now - p.track.t_s <= self.config.stale_after_s

    def _mover(self, peer: str, now: float) -> str:
        if not self._live(peer, now) or self._outranks(peer):
            return self.id
        return peer

    def _predictions(self, now: float) -> dict[str, list[TimedPath]]:
        cfg = self.config
        until = now + self.lookahead_s
        out: dict[str, list[TimedPath]] = {}
        for name in sorted(self._peers):
            p = self._peers[name]
            mission = self._missions.get(name)
            age = now - p.track.t_s
            if self._live(name, now):
                out[name] = [p.track.predict(now, until, cfg.climb_mps)]
                continue
            if not p.silent_noted:
                p.silent_noted = True
                self._event(now, "peer_silent", peer=name, age_s=age, lost=p.lost,
                            mission=mission is not None)
            if mission is not None:
                paths = [autopilot_path(p.track, mission, until, climb_mps=cfg.climb_mps,
                                        uncertainty_m=cfg.silent_uncertainty_m,
                                        growth_mps=cfg.silent_growth_mps)]
                if cfg.failsafe_after_s is not None:
                    rtl_alt = self.peer_layers_m.get(name, mission.alt_m)
                    fs = Failsafe(cfg.failsafe_after_s, rtl_alt, cfg.rtl_radius_m)
                    paths.append(autopilot_path(
                        p.track, mission, until, climb_mps=cfg.climb_mps, failsafe=fs,
                        uncertainty_m=cfg.silent_uncertainty_m,
                        growth_mps=cfg.silent_growth_mps))
                out[name] = paths
            elif age <= cfg.forget_after_s:
                out[name] = [p.track.predict(now, until, cfg.climb_mps,
                                             uncertainty_m=cfg.silent_growth_mps * age,
                                             growth_mps=cfg.silent_growth_mps)]
            elif not p.forgotten:
                p.forgotten = True
                self._event(now, "peer_forgotten", peer=name, age_s=age)
        return out

    def _own_path(self, offset_m: float, now: float) -> TimedPath:
        assert self._own is not None
        track = replace(self._own, target_alt_m=self.layer_alt_m + offset_m)
        return track.predict(now, now + self.lookahead_s, self.config.climb_mps)

    def _assess(self, offset_m: float, preds: Mapping[str, list[TimedPath]],
                now: float) -> _Assessment:
        own = self._own_path(offset_m, now)
        found: dict[str, Encounter] = {}
        obliged: list[str] = []
        for name, paths in preds.items():
            worst: Encounter | None = None
            for path in paths:
                if not may_conflict(own, path, now, now + self.lookahead_s, self.standard):
                    continue
                e = path_encounter(own, path, now, now + self.lookahead_s, self.standard)
                if e.conflict and (worst is None or e.start_s < worst.start_s):
                    worst = e
            if worst is None:
                continue
            found[name] = worst
            if (not self._live(name, now) or self._outranks(name)
                    or worst.start_s - now <= self.config.last_resort_s):
                obliged.append(name)
        return _Assessment(offset_m, found, tuple(obliged))

    def _resolve(self, current: _Assessment, preds: Mapping[str, list[TimedPath]],
                 now: float) -> None:
        # climb first when giving way as the designated mover of a live pair
        mover = any(self._live(p, now) and self._outranks(p) for p in current.obliged)
        best: _Assessment | None = None
        # Offsets of 1 .. max_steps steps first; when none of those is clear of every peer,
        # farther ones, as far as the altitude limits allow. With thin layers (exactly the
        # vertical minimum apart) the heights one and two steps away are other aircraft's
        # layers: in a crowd crossing at one place every one of them met someone there, the
        # least time in conflict was to stay, and nobody moved (a unit test lost separation
        # that way); the free height three steps up was never looked at.
        k, far = 1, False
        while True:
            up, down = k * self.step_m, -k * self.step_m
            if not (self.floor_m <= self.layer_alt_m + down
                    or self.layer_alt_m + up <= self.ceiling_m):
                break  # both directions beyond the limits: no farther height exists
            if k > self.config.max_steps:
                if best is not None and best.clear:
                    break
                far = True
            for off in ([0.0] if k == 1 else []) + ([up, down] if mover else [down, up]):
                alt = self.layer_alt_m + off
                if not (self.floor_m <= alt <= self.ceiling_m):
                    continue
                a = current if off == self.offset_m else self._assess(off, preds, now)
                # beyond max_steps only a height clear of every peer is worth the climb
                if far and not a.clear:
                    continue
                if best is None or a.cost() < best.cost():
                    best = a
            k += 1
        if best is None or best.offset_m == self.offset_m or best.cost() >= current.cost():
            return
        # A move is held at least as long as flying it takes (step / climb rate) before it is
        # changed for another: an aircraft slow to follow (its re-upload seconds late under
        # load) is predicted from where it still is, so the move it has not begun looked
        # worse than the opposite one at every re-decision; flown, it flipped between +30 and
        # -30 m six times and lost separation. Two movers re-deciding on each other's
        # half-flown moves met at one offset the same way.
        if (self.offset_m != 0.0 and self._moved_at is not None
                and now - self._moved_at < self.step_m / self.config.climb_mps):
            return
        if mover:
            reason = "priority"
        elif any(not self._live(p, now) for p in current.obliged):
            reason = "silent_peer"
        else:
            reason = "last_resort"
        peers = tuple(sorted(current.obliged))
        first = min((current.encounters[p] for p in peers), key=lambda e: e.start_s)
        self._set_offset(best.offset_m, now, reason=reason, peers=peers, clear=best.clear,
                         t_cpa_s=first.t_cpa_s, start_s=first.start_s,
                         dh_cpa_m=first.dh_cpa_m)

    def _set_offset(self, offset_m: float, now: float, *, reason: str,
                    peers: tuple[str, ...], **data: object) -> None:
        was = self.offset_m
        self.offset_m = offset_m
        self._clear_since = None
        self._moved_at = now
        alt = self.commanded_alt_m
        if offset_m == 0.0:
            held = 0.0 if self._offset_since is None else now - self._offset_since
            self._offset_since = None
            self._actions.append(ResumeLayer(alt, held))
            self._event(now, "resolution_cleared", alt_m=alt, held_s=held, reason=reason,
                        from_offset_m=was, peers=list(peers))
            return
        if was == 0.0:
            self._offset_since = now
        self._actions.append(AltitudeOffset(offset_m, alt, reason, peers))
        self._event(now, "resolution_started", offset_m=offset_m, alt_m=alt, reason=reason,
                    peers=list(peers), from_offset_m=was, **data)

    def _check_now(self, now: float) -> None:
        """Separation lost right now with a live peer (its report extrapolated)?"""
        assert self._own is not None
        own_ne = self._own.ne_at(now)
        own_alt = self._own.alt_m + self._own.climb_mps * (now - self._own.t_s)
        lost = set()
        for name in sorted(self._peers):
            if not self._live(name, now):
                continue
            t = self._peers[name].track
            dh = float(math.dist(own_ne, t.ne_at(now)))
            dv = t.alt_m + t.climb_mps * (now - t.t_s) - own_alt
            if self.standard.in_conflict(dh, dv):
                lost.add(name)
                if name not in self._lost_sep:
                    self._event(now, "separation_lost", peer=name, dh_m=dh, dv_m=dv)
        self._lost_sep = lost

    def _event(self, now: float, kind: str, **data: object) -> None:
        self._events.append(SeparationEvent(now, kind, data))
