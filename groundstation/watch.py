"""`groundstation watch`: the status table, live, and a map picture refreshed while running.

The daemons put their state at 1 Hz (`state/<vehicle>`) and their plan on each re-commit
(`plan/<vehicle>`); watch subscribes to both, so it costs the team nothing extra. Samples
arrive on zenoh's threads and are only stored there (the latest bytes per vehicle); decoding,
the table and the picture happen in the main thread. A vehicle not heard for `STALE_S` wall
seconds shows as `stale`. The map keeps each vehicle's flown track (from its states) and its
latest plan and the targets the daemons report visited, drawn with `groundstation.plot`.

These puts are not signed (docs/reliability.md), so anyone may put anything there: every
payload is decoded typed and bounded (`companion.wire`), and only the team's vehicles are
shown — those of `--vehicles`, else of the mission (`--scenario`), else those that answered
`status` genuinely and the rosters of their missions. The rest is refused and counted (shown
under the table): ill-typed (`malformed`), too big (`oversized`), on another vehicle's key
(`wrong_sender`), from a name not in the team (`stranger`), more than the inbox keeps
(`overflow`).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live

from companion import wire
from companion.network import subscribe
from companion.security import Guard
from ecops.mission import Mission
from groundstation.status import groundstation_note, status_table
from groundstation.team import EXIT_OK, Team, rosters

STALE_S = 3.0
MAX_TRACK_POINTS = 20_000
MAX_KEYS = 256  # vehicles whose latest state is kept before the team is known
MAX_QUEUED = 10_000  # plans and events waiting for the main thread
LIMITS = {"state": wire.MAX_STATE_BYTES, "plan": wire.MAX_PLAN_BYTES,
          "event": wire.MAX_EVENT_BYTES}


class _Inbox:
    """The latest state per vehicle and the plans and events since the last `take`, written
    from zenoh threads; bounded (size per payload, `MAX_KEYS`, `MAX_QUEUED`), and once the
    team is known (`set_team`) only its vehicles'. What it drops it counts in `guard`."""

    def __init__(self, guard: Guard) -> None:
        self._guard = guard
        self._lock = threading.Lock()
        self._team: frozenset[str] | None = None
        self._latest: dict[str, tuple[float, bytes]] = {}
        self._queued: list[tuple[str, str, bytes]] = []

    def set_team(self, team: Iterable[str]) -> None:
        with self._lock:
            self._team = frozenset(team)
            self._latest = {v: x for v, x in self._latest.items() if v in self._team}

    def put(self, kind: str, vehicle: str, payload: bytes) -> None:
        refused = None
        with self._lock:
            if len(payload) > LIMITS[kind]:
                refused = wire.OVERSIZED
            elif self._team is not None and vehicle not in self._team:
                refused = "stranger"
            elif kind == "state":
                if vehicle not in self._latest and len(self._latest) >= MAX_KEYS:
                    refused = "overflow"
                else:
                    self._latest[vehicle] = (time.monotonic(), payload)
            elif len(self._queued) >= MAX_QUEUED:
                refused = "overflow"
            else:
                self._queued.append((kind, vehicle, payload))
        if refused is not None:
            self._guard.reject(kind, refused, f"{len(payload)} bytes", f"{kind}/{vehicle[:64]}")

    def take(self) -> tuple[dict[str, tuple[float, bytes]], list[tuple[str, str, bytes]]]:
        """The states put since the last take (the latest of each vehicle), and the queue."""
        with self._lock:
            latest, self._latest = self._latest, {}
            queued, self._queued = self._queued, []
            return latest, queued


def watch(team: Team, *, mission: Mission | None, map_path: Path | None, map_every_s: float,
          interval_s: float, duration_s: float | None, vehicles: Iterable[str] = ()) -> int:
    inbox = _Inbox(team.guard)
    subs = [
        subscribe(team.session, team.team, "state", lambda v, b: inbox.put("state", v, b)),
        subscribe(team.session, team.team, "plan", lambda v, b: inbox.put("plan", v, b)),
        subscribe(team.session, team.team, "events", lambda v, b: inbox.put("event", v, b)),
    ]
    states: dict[str, dict[str, Any]] = {}
    seen_at: dict[str, float] = {}
    tracks: dict[str, list[tuple[float, float]]] = {}
    plans: dict[str, list[list[float]]] = {}
    visited: dict[str, str] = {}
    targets = {t.id for t in mission.targets} if mission is not None else set()
    want = set(vehicles) or ({v.id for v in mission.vehicles} if mission is not None else set())
    try:
        first, _ = team.states(want)
        if not want:
            want = set(first) | rosters(first)
        inbox.set_team(want)
        now = time.monotonic()
        for vid, st in first.items():
            if vid in want:
                states[vid] = st
                seen_at[vid] = now
        end = None if duration_s is None else time.monotonic() + duration_s
        next_map = time.monotonic()
        console = Console(width=None if sys.stdout.isatty() else 200)
        with Live(console=console, auto_refresh=False, transient=False) as live:
            while end is None or time.monotonic() < end:
                latest, queued = inbox.take()
                for vid, (at, payload) in latest.items():
                    fresh = _decoded(team.guard, "state", vid, payload)
                    if fresh is not None:
                        states[vid] = fresh
                        seen_at[vid] = max(seen_at.get(vid, 0.0), at)
                        _track(tracks, vid, fresh)
                for what, vid, payload in queued:
                    got = _decoded(team.guard, what, vid, payload)
                    if got is None:
                        continue
                    if what == "plan":
                        plans[vid] = got["waypoints"]
                    elif got["kind"] == "visited":
                        try:
                            seen = wire.visit(payload)
                        except wire.WireError as exc:
                            team.guard.reject("event", exc.reason, str(exc), f"events/{vid}")
                            continue
                        if seen.target in targets:  # (only the map shows them)
                            visited.setdefault(seen.target, vid)
                now = time.monotonic()
                shown = {vid: ({**st, "link": "stale"} if now - seen_at[vid] > STALE_S else st)
                         for vid, st in states.items()}
                missing = sorted(want - set(shown))
                note = groundstation_note({"authenticated": team.guard.authenticated,
                                           "rejected": team.rejected()})
                live.update(status_table(team.team, shown, missing, note=note,
                                         title=f"team {team.team} (live; Ctrl-C to stop)"),
                            refresh=True)
                if map_path is not None and mission is not None and now >= next_map:
                    draw_map(mission, map_path, tracks, plans, states, visited)
                    next_map = time.monotonic() + map_every_s
                time.sleep(interval_s)
        if map_path is not None and mission is not None:
            draw_map(mission, map_path, tracks, plans, states, visited)
    except KeyboardInterrupt:
        if map_path is not None and mission is not None:
            draw_map(mission, map_path, tracks, plans, states, visited)
    finally:
        for s in subs:
            s.undeclare()
    return EXIT_OK


_DECODERS: dict[str, Callable[[bytes], wire.State | wire.Plan | wire.Event]] = {
    "state": wire.state, "plan": wire.plan, "event": wire.event}


def _decoded(guard: Guard, kind: str, vehicle: str, payload: bytes) -> dict[str, Any] | None:
    """A put as the JSON object its schema allows, or None (refused and counted): it must
    decode and name the vehicle whose key it came on."""
    try:
        msg = _DECODERS[kind](payload)
    except wire.WireError as exc:
        guard.reject(kind, exc.reason, str(exc), f"{kind}/{vehicle[:64]}")
        return None
    if msg.vehicle != vehicle:
        guard.reject(kind, "wrong_sender", f"names {msg.vehicle[:64]!r}", f"{kind}/{vehicle}")
        return None
    return wire.plain(msg)


def _track(tracks: dict[str, list[tuple[float, float]]], vid: str, st: dict[str, Any]) -> None:
    lat, lon = st.get("lat"), st.get("lon")
    if not isinstance(lat, int | float) or not isinstance(lon, int | float):
        return
    tr = tracks.setdefault(vid, [])
    if not tr or tr[-1] != (lat, lon):
        tr.append((float(lat), float(lon)))
        if len(tr) > MAX_TRACK_POINTS:
            del tr[: len(tr) // 2 : 2]  # thin the oldest half, keep the shape


def draw_map(mission: Mission, path: Path, tracks: dict[str, list[tuple[float, float]]],
             plans: dict[str, list[list[float]]], states: dict[str, dict[str, Any]],
             visited: dict[str, str] | None = None) -> None:
    from groundstation.plot import plot_mission

    t_values = [st["t"] for st in states.values() if isinstance(st.get("t"), int | float)]
    t_s = max(t_values) if t_values else None
    plot_mission(mission, path, routes={v: p for v, p in plans.items() if p},
                 tracks={v: tr for v, tr in tracks.items() if tr}, t_s=t_s,
                 visited=visited,
                 title=f"{mission.name}: live" + (f" t = {t_s:.0f} s" if t_s is not None
                                                  else ""))
