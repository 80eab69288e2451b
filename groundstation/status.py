"""The team's status as one table (rich) or one JSON object, from the vehicles' states.

A state is what a daemon answers to `status` (docs/companion.md), decoded typed
(`companion.wire.State`) before it gets here. The coordinator column shows which vehicle the
team names as its active coordinator (the most common answer; a vehicle that disagrees is
flagged, as happens for a moment during an election). Under the table: what this ground station
itself refused (answers that were not genuine, states it could not decode).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

from rich.table import Table

COLUMNS = ("vehicle", "link", "mode", "lat", "lon", "alt_m", "speed_mps", "fuel_%", "tasks",
           "waypoint", "coordinator", "rejected")


def team_coordinator(states: Mapping[str, Mapping[str, Any]]) -> str | None:
    votes = Counter(str(s["coordinator"]) for s in states.values() if s.get("coordinator"))
    if not votes:
        return None
    return sorted(votes.items(), key=lambda kv: (-kv[1], kv[0]))[0][0]


def status_document(team: str, states: Mapping[str, Mapping[str, Any]],
                    missing: Sequence[str], *,
                    groundstation: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What `groundstation status --json` prints; `groundstation`: this ground station's
    sender id, whether it checks signatures, and what it refused (`rejected`)."""
    doc = {
        "team": team,
        "coordinator": team_coordinator(states),
        "vehicles": {vid: dict(states[vid]) for vid in sorted(states)},
        "missing": sorted(missing),
        "rejected": {vid: (states[vid].get("rejected") or {}).get("total")
                     for vid in sorted(states)},
    }
    if groundstation is not None:
        doc["groundstation"] = dict(groundstation)
    return doc


def groundstation_note(here: Mapping[str, Any]) -> str | None:
    """`ground station refused 9 (unsigned 3, bad_signature 3, ...)`, and whether it could
    check the answers at all; None when there is nothing to say."""
    parts = []
    rejected = here.get("rejected")
    if isinstance(rejected, Mapping) and rejected.get("total"):
        reasons = rejected.get("by_reason") or {}
        parts.append(f"ground station refused {rejected['total']} ("
                     + ", ".join(f"{r} {n}" for r, n in sorted(
                         reasons.items(), key=lambda kv: (-int(kv[1]), str(kv[0]))))
                     + ")")
    if not here.get("authenticated"):
        parts.append("answers not verified (no team key)")
    return "; ".join(parts) or None


def _num(x: Any, fmt: str) -> str:
    return format(float(x), fmt) if isinstance(x, int | float) else "-"


def row(state: Mapping[str, Any], coordinator: str | None) -> list[str]:
    vid = str(state.get("vehicle", "?"))
    cur = state.get("current_waypoint")
    wp = "-" if cur is None else f"{cur} -> {int(cur) + 1}"
    own = state.get("coordinator")
    coord = "yes" if vid == coordinator else ""
    if own and own != coordinator:
        coord = f"(sees {own})"
    mode = str(state.get("mode") or "-")
    if not state.get("active"):
        mode += " (holding)" if state.get("mission") else " (no mission)"
    tasks = state.get("tasks") or []
    return [
        vid, str(state.get("link") or "-"), mode,
        _num(state.get("lat"), ".6f"), _num(state.get("lon"), ".6f"),
        _num(state.get("alt_m"), ".0f"), _num(state.get("ground_speed_mps"), ".1f"),
        _num(state.get("battery_percent"), ".0f"), ",".join(map(str, tasks)) or "-", wp, coord,
        rejected_cell(state.get("rejected")),
    ]


def rejected_cell(rejected: Any) -> str:
    """Messages the vehicle refused: the total and the commonest reasons, e.g.
    `12 (bad_signature 9, replay 3)`; `-` from a daemon that does not count them."""
    if not isinstance(rejected, Mapping) or not isinstance(rejected.get("total"), int):
        return "-"
    total = int(rejected["total"])
    reasons = rejected.get("by_reason")
    if not total or not isinstance(reasons, Mapping):
        return str(total)
    top = sorted(reasons.items(), key=lambda kv: (-int(kv[1]), str(kv[0])))[:2]
    return f"{total} (" + ", ".join(f"{r} {n}" for r, n in top) + ")"


def status_table(team: str, states: Mapping[str, Mapping[str, Any]],
                 missing: Sequence[str], *, title: str | None = None,
                 note: str | None = None) -> Table:
    coordinator = team_coordinator(states)
    # What a vehicle's state directory could not be trusted with at its start (it said so
    # loudly in its own log; the operator sees it here too).
    lines = [f"{vid}: {err}" for vid in sorted(states)
             for err in (states[vid].get("state_errors") or ())]
    caption = "\n".join([*([note] if note else []), *lines]) or None
    table = Table(title=title or f"team {team}", title_justify="left", caption=caption,
                  caption_justify="left")
    for name in COLUMNS:
        table.add_column(name, justify="right" if name in ("lat", "lon", "alt_m", "speed_mps",
                                                            "fuel_%") else "left")
    for vid in sorted(states):
        r = row(states[vid], coordinator)
        style = "red" if states[vid].get("link") != "up" else None
        table.add_row(*r, style=style)
    for vid in sorted(missing):
        table.add_row(vid, "no answer", *["-"] * (len(COLUMNS) - 2), style="bold red")
    return table
