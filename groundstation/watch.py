"""`groundstation watch`: the status table, live, and a map picture refreshed while running.

The daemons put their state at 1 Hz (`state/<vehicle>`) and their plan on each re-commit
(`plan/<vehicle>`); watch subscribes to both, so it costs the team nothing extra. Samples
arrive on zenoh's threads and are only stored there (the latest bytes per vehicle); decoding,
the table and the picture happen in the main thread. A vehicle not heard for `STALE_S` wall
seconds shows as `stale`. The map keeps each vehicle's flown track (from its states) and its
latest plan and the targets the daemons report visited, drawn with `groundstation.plot`.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live

from companion.network import subscribe
from ecops.mission import Mission
from groundstation.status import status_table
from groundstation.team import EXIT_OK, Team

STALE_S = 3.0
MAX_TRACK_POINTS = 20_000


class _Inbox:
    """Latest payload per (kind, vehicle), written from zenoh threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, str], tuple[float, bytes]] = {}
        self._queued: list[tuple[str, bytes]] = []

    def put(self, kind: str, vehicle: str, payload: bytes) -> None:
        with self._lock:
            self._latest[(kind, vehicle)] = (time.monotonic(), payload)
            if kind in ("plan", "event"):
                self._queued.append((kind, payload))

    def take(self) -> tuple[dict[tuple[str, str], tuple[float, bytes]], list[tuple[str, bytes]]]:
        with self._lock:
            queued, self._queued = self._queued, []
            return dict(self._latest), queued


def watch(team: Team, *, mission: Mission | None, map_path: Path | None, map_every_s: float,
          interval_s: float, duration_s: float | None, vehicles: Iterable[str] = ()) -> int:
    inbox = _Inbox()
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
    want = set(vehicles)
    try:
        first, _ = team.states(want)
        now = time.monotonic()
        for vid, st in first.items():
            states[vid] = st
            seen_at[vid] = now
        end = None if duration_s is None else time.monotonic() + duration_s
        next_map = time.monotonic()
        console = Console(width=None if sys.stdout.isatty() else 200)
        with Live(console=console, auto_refresh=False, transient=False) as live:
            while end is None or time.monotonic() < end:
                latest, queued = inbox.take()
                for (kind, vid), (at, payload) in latest.items():
                    if kind != "state":
                        continue
                    try:
                        st = json.loads(payload)
                    except ValueError:
                        continue
                    if isinstance(st, dict):
                        states[vid] = st
                        seen_at[vid] = max(seen_at.get(vid, 0.0), at)
                        _track(tracks, vid, st)
                for what, payload in queued:
                    try:
                        p = json.loads(payload)
                        if what == "plan":
                            plans[str(p["vehicle"])] = p["waypoints"]
                        elif p.get("kind") == "visited":
                            visited.setdefault(str(p["target"]), str(p["vehicle"]))
                    except (ValueError, KeyError, TypeError, AttributeError):
                        continue
                now = time.monotonic()
                shown = {vid: ({**st, "link": "stale"} if now - seen_at[vid] > STALE_S else st)
                         for vid, st in states.items()}
                missing = sorted(want - set(shown))
                live.update(status_table(team.team, shown, missing,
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
