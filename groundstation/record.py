"""Run records (SPEC 5.4): read the tlogs, judge the flight, write summary.json and pictures.

The judge looks only at what the aircraft did, as the SITL recorded it in its tlog
(GLOBAL_POSITION_INT from the autopilot, the missions the companion uploaded), never at what
the daemons claim: a target is visited when a UAV passed within `visit_radius_m` of where the
target really was at that moment (after it appeared; `target_turn` events count, see
`ecops.truth`), an incursion is a track point inside a no-fly polygon, separation is 3-D
between tracks resampled on a common 1 s grid.

Mission time: `t = 0` at activation. Each SITL counts its own simulation time from its start
(`time_boot_ms`), so the record keeps, per vehicle, the SITL time at activation
(`summary.json` `run.vehicles.<id>.activation_sim_s`); without it the first mission upload
after the start marks activation (the daemon uploads its first plan on the first tick).

Both `ecops-sitl fly` (at the end of a run) and `groundstation report RUN_DIR` use this module.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeGuard

os.environ.setdefault("MAVLINK20", "1")
import numpy as np
import numpy.typing as npt
import shapely
from pymavlink import mavutil
from shapely.geometry import Polygon

from ecops.mission import Mission
from ecops.separation import SeparationStandard, TimedPath, merged_pieces
from ecops.separation.encounter import relative_pieces
from ecops.truth import true_positions

ONBOARD_COMPONENTS = range(191, 195)
HOME_RADIUS_M = 200.0  # "ends within 200 m of home" (issue 7 quality bar)
SEPARATION_STEP_S = 1.0

FloatArray = npt.NDArray[np.float64]


@dataclass
class Upload:
    """One mission transfer from the companion, as the autopilot received it."""

    t_sim_s: float
    count: int
    items: dict[int, tuple[float, float, float, int]] = field(default_factory=dict)
    # seq -> (lat, lon, alt_m, command)
    accepted: bool = False  # the autopilot's MISSION_ACK (ACCEPTED) closed the transfer


@dataclass
class Track:
    """One vehicle's flight from its tlog (simulation time of its own SITL)."""

    vehicle: str
    t_sim_s: FloatArray  # (N,)
    lat: FloatArray
    lon: FloatArray
    alt_m: FloatArray  # relative to home
    uploads: list[Upload] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t_sim_s)


def read_tlog(path: str | os.PathLike[str], vehicle: str) -> Track:
    """Positions, uploads and status texts from one SITL tlog (SPEC 5.4 format).

    The tlog reader is built directly: `mavlink_connection` picks a reader by looking at the
    path (one containing "/bin/" is executed, a non-file opened as a serial port) and its
    indexing reader raised AttributeError on some garbage. Garbage is skipped here."""
    mavutil.set_dialect("common")
    conn = mavutil.mavlogfile(str(path), robust_parsing=True)
    ts: list[float] = []
    lat: list[float] = []
    lon: list[float] = []
    alt: list[float] = []
    uploads: list[Upload] = []
    texts: list[tuple[float, str]] = []
    # The SITL stamps tlog records with unix_base + simulation time, so one position report
    # (time_boot_ms = simulation time) gives the offset for every other record.
    base_s: float | None = None
    try:
        while True:
            msg = conn.recv_match(type=["GLOBAL_POSITION_INT", "MISSION_COUNT",
                                        "MISSION_ITEM_INT", "MISSION_ACK", "STATUSTEXT"])
            if msg is None:
                break
            kind = msg.get_type()
            stamp = float(getattr(msg, "_timestamp", 0.0) or 0.0)
            from_companion = msg.get_srcComponent() in ONBOARD_COMPONENTS
            if kind == "GLOBAL_POSITION_INT" and not from_companion:
                t_s = msg.time_boot_ms / 1000.0
                if base_s is None:
                    base_s = stamp - t_s
                ts.append(t_s)
                lat.append(msg.lat / 1e7)
                lon.append(msg.lon / 1e7)
                alt.append(msg.relative_alt / 1000.0)
            elif kind == "MISSION_COUNT" and from_companion and msg.mission_type == 0:
                uploads.append(Upload(stamp, int(msg.count)))
            elif kind == "MISSION_ITEM_INT" and from_companion and uploads:
                if msg.mission_type == 0:
                    uploads[-1].items[int(msg.seq)] = (msg.x / 1e7, msg.y / 1e7, float(msg.z),
                                                       int(msg.command))
            elif kind == "MISSION_ACK" and not from_companion and uploads:
                if msg.mission_type == 0 and msg.type == 0:  # MAV_MISSION_ACCEPTED
                    uploads[-1].accepted = True
            elif kind == "STATUSTEXT" and not from_companion:
                texts.append((stamp, str(msg.text)))
    finally:
        conn.close()
    offset = base_s or 0.0
    for u in uploads:
        u.t_sim_s = round(u.t_sim_s - offset, 3)
    texts = [(round(t - offset, 3), x) for t, x in texts]
    return Track(vehicle, np.asarray(ts, float), np.asarray(lat, float), np.asarray(lon, float),
                 np.asarray(alt, float), uploads, texts)


def activation_from_uploads(track: Track) -> float | None:
    return track.uploads[0].t_sim_s if track.uploads else None


def daemon_clock_offset_s(events: Sequence[Mapping[str, Any]], vehicle: str) -> float | None:
    """How far `vehicle`'s daemon clock runs behind the orchestrator's (SPEC 5.4 mission time,
    the tlogs' `activation_sim_s`): add it to a daemon `t` to look that moment up in a tlog.

    A daemon's mission time starts when `activate` reaches it, the orchestrator's when it sent
    it, so the two differ by that latency times the speed-up (seconds on a loaded CPU). Each
    daemon event carries both: its `t` and `t_fly`, the orchestrator's time when it arrived,
    later than the true offset by that event's own delivery; the least difference is the
    tightest bound. None: no event of that daemon has both times."""
    gaps = [float(e["t_fly"]) - float(e["t"]) for e in events
            if e.get("source") == "companion" and e.get("vehicle") == vehicle
            and finite_number(e.get("t")) and finite_number(e.get("t_fly"))]
    return round(min(gaps), 2) if gaps else None  # (both are rounded to 0.01 s)


def four_item_ok(upload: Upload, home_lat: float, home_lon: float) -> bool:
    """Home, Current, Next, Home: 4 items, first and last at home."""
    if upload.count != 4 or set(upload.items) != {0, 1, 2, 3}:
        return False
    for seq in (0, 3):
        la, lo, _, _ = upload.items[seq]
        if round(la * 1e7) != round(home_lat * 1e7) or round(lo * 1e7) != round(home_lon * 1e7):
            return False
    return True


@dataclass
class Flight:
    """A track in mission time and in the mission's local frame."""

    vehicle: str
    t_s: FloatArray  # mission time (0 = activation)
    ne: FloatArray  # (N, 2) north, east metres from home
    alt_m: FloatArray
    lat: FloatArray
    lon: FloatArray


def to_flight(mission: Mission, track: Track, activation_sim_s: float) -> Flight:
    ne = (mission.frame.to_local(track.lat, track.lon) if len(track)
          else np.empty((0, 2)))
    return Flight(track.vehicle, track.t_sim_s - activation_sim_s, ne.reshape(-1, 2),
                  track.alt_m, track.lat, track.lon)


def _after(f: Flight, t0: float = 0.0, end_s: float | None = None) -> npt.NDArray[np.bool_]:
    m = f.t_s >= t0
    if end_s is not None:
        m &= f.t_s <= end_s
    return np.asarray(m)


def _polyline_length(ne: FloatArray) -> float:
    if len(ne) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(ne, axis=0), axis=1).sum())


def judge(mission: Mission, flights: Mapping[str, Flight], tracks: Mapping[str, Track],
          end_s: float | None = None) -> dict[str, Any]:
    """Targets visited, per-vehicle figures and team figures, from the tracks alone."""
    r = mission.visit_radius_m
    targets: dict[str, Any] = {}
    for tgt in mission.targets:
        best: tuple[float, str] | None = None
        for vid, f in flights.items():
            m = _after(f, max(0.0, tgt.appears_at_s), end_s)
            if not m.any():
                continue
            t = f.t_s[m]
            # Against the truth (`target_turn` events included), not the team's prediction.
            pn, pe = true_positions(mission, tgt, t).T
            d = np.hypot(f.ne[m, 0] - pn, f.ne[m, 1] - pe)
            hit = np.nonzero(d <= r)[0]
            if len(hit) and (best is None or t[hit[0]] < best[0]):
                best = (float(t[hit[0]]), vid)
        targets[tgt.id] = {"visited": best is not None, "by": best[1] if best else None,
                           "t": round(best[0], 1) if best else None,
                           "popup": tgt.is_popup, "appears_at_s": tgt.appears_at_s}

    field_poly = Polygon([(e, n) for n, e in mission.field_ne])
    zones = {z.id: Polygon([(e, n) for n, e in z.polygon_ne]) for z in mission.no_fly}
    vehicles: dict[str, Any] = {}
    for vid, f in flights.items():
        m = _after(f, 0.0, end_s)
        ne = f.ne[m]
        x, y = ne[:, 1], ne[:, 0]
        min_d: dict[str, float | None] = {}
        inside: dict[str, int] = {}
        for zid, poly in zones.items():
            if len(ne):
                pts = shapely.points(x, y)
                d = shapely.distance(poly, pts)
                min_d[zid] = round(float(d.min()), 1)
                inside[zid] = int(shapely.contains_xy(poly, x, y).sum())
            else:
                min_d[zid] = None
                inside[zid] = 0
        outside = int((~shapely.contains_xy(field_poly, x, y)).sum()) if len(ne) else 0
        # A transfer cut short (by a dropout, or by the end of the run) never became a mission.
        transfers = tracks[vid].uploads if vid in tracks else []
        uploads = [u for u in transfers if u.accepted]
        final = float(np.hypot(*ne[-1])) if len(ne) else None
        vehicles[vid] = {
            "distance_flown_m": round(_polyline_length(ne), 1),
            "min_distance_to_no_fly_m": min_d,
            "points_inside_no_fly": inside,
            "left_field": outside > 0,
            "points_outside_field": outside,
            "final_distance_to_home_m": round(final, 1) if final is not None else None,
            "ended_home": final is not None and final <= HOME_RADIUS_M,
            "flight_time_s": round(float(f.t_s[m][-1]), 1) if len(ne) else 0.0,
            "uploads": len(uploads),
            "transfers_unfinished": len(transfers) - len(uploads),
            "uploads_four_item": sum(four_item_ok(u, mission.home.lat, mission.home.lon)
                                     for u in uploads),
            "max_alt_m": round(float(f.alt_m[m].max()), 1) if len(ne) else None,
            "min_alt_m": round(float(f.alt_m[m].min()), 1) if len(ne) else None,
        }

    closest = closest_approach(flights, end_s)
    sep = None if closest is None else closest.distance_m
    visited = sum(1 for t in targets.values() if t["visited"])
    incursions = sum(sum(v["points_inside_no_fly"].values()) for v in vehicles.values())
    team: dict[str, Any] = {
        "targets_visited": visited,
        "targets_total": len(targets),
        "incursions": incursions,
        "left_field": any(v["left_field"] for v in vehicles.values()),
        "all_home": bool(vehicles) and all(v["ended_home"] for v in vehicles.values()),
        "min_separation_m": None if sep is None else round(sep, 1),
        "min_separation_at_s": None if closest is None else round(closest.t_s, 1),
        "min_separation_pair": None if closest is None else list(closest.pair),
        "distance_flown_m": round(sum(v["distance_flown_m"] for v in vehicles.values()), 1),
        "mission_time_s": round(max((v["flight_time_s"] for v in vehicles.values()),
                                    default=0.0), 1),
        # No upload is no evidence, not a pass: 0 == 0 made an empty tlog "all four-item".
        "all_uploads_four_item": bool(vehicles) and all(
            v["uploads"] > 0 and v["uploads"] == v["uploads_four_item"]
            for v in vehicles.values()),
    }
    team |= separation_verdict(mission, flights, end_s)
    team["problems"] = verdict_problems(mission, targets, vehicles)
    if team["separation_lost"]:
        team["problems"].append("separation lost (" + " and ".join(
            team["separation_conflict_pair"]) + f" at t = {team['separation_conflict_at_s']} s)")
    team["verdict"] = "ok" if not team["problems"] else "fail: " + "; ".join(team["problems"])
    return {"scenario": mission.name, "targets": targets, "vehicles": vehicles, "team": team}


def verdict_problems(mission: Mission, targets: Mapping[str, Any],
                     vehicles: Mapping[str, Any]) -> list[str]:
    """Why a judged run is not a pass, one phrase each (docs/run-record.md, "Verdict").

    A pass needs evidence: every vehicle of the scenario has a track after activation and at
    least one accepted upload, so an empty or unreadable tlog fails, never passes vacuously."""
    def ids(pred: Any) -> list[str]:
        return [vid for vid in vehicles if pred(vehicles[vid])]

    problems: list[str] = []
    for what, missing in (
        ("no tlog", [v.id for v in mission.vehicles if v.id not in vehicles]),
        ("no track after activation", ids(lambda v: v["max_alt_m"] is None)),
        ("no uploads", ids(lambda v: v["uploads"] == 0)),
        ("uploads not Home, Current, Next, Home",
         ids(lambda v: v["uploads_four_item"] != v["uploads"])),
        ("targets missed", [tid for tid, t in targets.items() if not t["visited"]]),
        ("no-fly area entered", ids(lambda v: any(v["points_inside_no_fly"].values()))),
        ("left the field", ids(lambda v: v["left_field"])),
        ("not home", ids(lambda v: v["max_alt_m"] is not None and not v["ended_home"])),
    ):
        if missing:
            problems.append(f"{what} ({', '.join(missing)})")
    return problems


# --- loss of separation ----------------------------------------------------------------------

MAX_CONFLICTS_LISTED = 20
HEIGHT_KEEPING_TOLERANCE_M = 3.0
"""Aircraft at layers the vertical minimum V apart keep their heights only to a metre or so
(the SITL: +-0.5 m). Like air traffic control, which counts an aircraft at its assigned level
while its reported altitude is within a tolerance of it, the judge takes a pair as vertically
separated down to V minus this (at most a tenth of V): at V = 30 m, 27 m."""


def height_keeping_tolerance_m(standard: SeparationStandard) -> float:
    return min(HEIGHT_KEEPING_TOLERANCE_M, 0.1 * standard.min_vertical_m)


@dataclass(frozen=True)
class Conflict:
    """One interval in which a pair was in conflict (both minima violated at once)."""

    pair: tuple[str, str]
    start_s: float  # mission time
    end_s: float
    min_h_m: float  # least horizontal distance in the interval
    min_v_m: float  # least vertical distance in the interval
    min_3d_m: float

    def as_json(self) -> dict[str, Any]:
        return {"pair": list(self.pair), "start_s": round(self.start_s, 1),
                "end_s": round(self.end_s, 1), "min_h_m": round(self.min_h_m, 1),
                "min_v_m": round(self.min_v_m, 1), "min_3d_m": round(self.min_3d_m, 1)}


def _track_path(f: Flight) -> TimedPath | None:
    """The flown track as straight pieces between its position reports (time-ordered, one
    position per instant)."""
    if len(f.t_s) < 2:
        return None
    t, idx = np.unique(f.t_s, return_index=True)
    if len(t) < 2:
        return None
    return TimedPath.straight(t, f.ne[idx], f.alt_m[idx], label=f.vehicle)


def separation_conflicts(standard: SeparationStandard, flights: Mapping[str, Flight],
                         end_s: float | None = None, start_s: float | None = None
                         ) -> list[Conflict]:
    """Every interval in which two flown tracks were in conflict by `standard`, exact for the
    tracks as straight lines between position reports. Judged wherever both tracks exist
    (from `start_s` if given: by default the holding before activation counts too) up to
    `end_s`; in time order."""
    paths = [p for p in (_track_path(f) for f in flights.values()) if p is not None]
    out: list[Conflict] = []
    for i, a in enumerate(paths):
        for b in paths[i + 1:]:
            t0 = max(a.start_s, b.start_s, -math.inf if start_s is None else start_s)
            t1 = min(a.end_s, b.end_s, math.inf if end_s is None else end_s)
            if not t1 > t0:
                continue
            out += _pair_conflicts(standard, a, b, t0, t1)
    out.sort(key=lambda c: (c.start_s, c.pair))
    return out


def _pair_conflicts(standard: SeparationStandard, a: TimedPath, b: TimedPath, t0: float,
                    t1: float) -> list[Conflict]:
    t_lo, t_hi = merged_pieces((a, b), t0, t1)
    keep = t_hi > t_lo  # the instants merged_pieces appends are inside the intervals too
    t_lo, t_hi = t_lo[keep], t_hi[keep]
    pa, pb = a.pieces(t_lo, t_hi), b.pieces(t_lo, t_hi)
    r = relative_pieces(t_lo, t_hi, pa, pb, standard)
    hit = np.flatnonzero(r.in_conflict)
    if hit.size == 0:
        return []
    # Relative motion on each piece (linear): horizontal and vertical ends.
    p0, p1 = pb.ne_lo - pa.ne_lo, pb.ne_hi - pa.ne_hi
    z0, z1 = pb.alt_lo - pa.alt_lo, pb.alt_hi - pa.alt_hi
    groups: list[list[int]] = []
    for k in hit.tolist():
        # Adjacent pieces whose conflict intervals touch are one conflict.
        if groups and k == groups[-1][-1] + 1 and np.isclose(
                r.hi_s[groups[-1][-1]][r.found[groups[-1][-1]]].max(),
                r.lo_s[k][r.found[k]].min()):
            groups[-1].append(k)
        else:
            groups.append([k])
    out = []
    for g in groups:
        ks = np.asarray(g)
        lo = float(np.min(np.where(r.found[ks], r.lo_s[ks], np.inf)))
        hi = float(np.max(np.where(r.found[ks], r.hi_s[ks], -np.inf)))
        min_h = float(r.dh_cpa_m[ks].min())
        crosses = np.sign(z0[ks]) != np.sign(z1[ks])
        min_v = 0.0 if bool(crosses.any()) else float(np.minimum(np.abs(z0[ks]),
                                                                 np.abs(z1[ks])).min())
        min_3d = min(_min_distance_3d(p0[k], p1[k], float(z0[k]), float(z1[k])) for k in g)
        out.append(Conflict((a.label, b.label), lo, hi, min_h, min_v, min_3d))
    return out


def _min_distance_3d(p0: FloatArray, p1: FloatArray, z0: float, z1: float) -> float:
    """Least |x0 + s (x1 - x0)| over s in [0, 1] for 3-vectors x = (north, east, up)."""
    x0 = np.array([p0[0], p0[1], z0])
    d = np.array([p1[0], p1[1], z1]) - x0
    dd = float(d @ d)
    s = 0.0 if dd == 0.0 else min(1.0, max(0.0, -float(x0 @ d) / dd))
    return float(np.linalg.norm(x0 + s * d))


def separation_verdict(mission: Mission, flights: Mapping[str, Flight],
                       end_s: float | None = None) -> dict[str, Any]:
    """The team's separation figures for summary.json: lost or not by the mission's standard
    (vertically less the height-keeping tolerance; holding before activation included), the
    worst conflict and the first conflicts."""
    std = mission.safety
    tol = height_keeping_tolerance_m(std)
    judged = SeparationStandard(std.min_horizontal_m, std.min_vertical_m - tol)
    conflicts = separation_conflicts(judged, flights, end_s)
    worst = min(conflicts, key=lambda c: (c.min_3d_m, c.start_s), default=None)
    return {
        "separation_lost": bool(conflicts),
        "separation_standard": {"min_horizontal_separation_m": std.min_horizontal_m,
                                "min_vertical_separation_m": std.min_vertical_m,
                                "height_keeping_tolerance_m": tol},
        "min_horizontal_separation_m": None if worst is None else round(worst.min_h_m, 1),
        "min_vertical_separation_m": None if worst is None else round(worst.min_v_m, 1),
        "separation_conflict_pair": None if worst is None else list(worst.pair),
        "separation_conflict_at_s": None if worst is None else round(worst.start_s, 1),
        "separation_conflicts_total": len(conflicts),
        "separation_conflicts": [c.as_json() for c in conflicts[:MAX_CONFLICTS_LISTED]],
    }


def separation_text(team: Mapping[str, Any]) -> str | None:
    """One line about a lost separation (None when it was kept, or never judged)."""
    if not team.get("separation_lost"):
        return None
    n = int(team.get("separation_conflicts_total") or 0)
    pair = " and ".join(team.get("separation_conflict_pair") or ["?", "?"])
    return (f"SEPARATION LOST: {pair} at t = {team.get('separation_conflict_at_s')} s, "
            f"{team.get('min_horizontal_separation_m')} m apart horizontally and "
            f"{team.get('min_vertical_separation_m')} m vertically "
            f"({n} conflict{'s' if n != 1 else ''} in all)")


@dataclass(frozen=True)
class Separation:
    distance_m: float
    t_s: float
    pair: tuple[str, str]


def closest_approach(flights: Mapping[str, Flight], end_s: float | None = None
                     ) -> Separation | None:
    """Smallest 3-D distance between any two UAVs after activation (1 s common grid)."""
    fl = [f for f in flights.values() if len(f.t_s[_after(f)]) >= 2]
    if len(fl) < 2:
        return None
    t_end = min(float(f.t_s[-1]) for f in fl)
    if end_s is not None:
        t_end = min(t_end, end_s)
    if t_end <= 0:
        return None
    grid = np.arange(0.0, t_end, SEPARATION_STEP_S)
    pos = []
    for f in fl:
        pos.append(np.stack([np.interp(grid, f.t_s, f.ne[:, 0]), np.interp(grid, f.t_s,
                             f.ne[:, 1]), np.interp(grid, f.t_s, f.alt_m)], axis=1))
    best: Separation | None = None
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            d = np.linalg.norm(pos[i] - pos[j], axis=1)
            k = int(np.argmin(d))
            if best is None or float(d[k]) < best.distance_m:
                best = Separation(float(d[k]), float(grid[k]), (fl[i].vehicle, fl[j].vehicle))
    return best


def min_separation(flights: Mapping[str, Flight]) -> float | None:
    sep = closest_approach(flights)
    return None if sep is None else sep.distance_m


# --- the run directory -----------------------------------------------------------------------

SCENARIO_FILE = "scenario.toml"
SUMMARY_FILE = "summary.json"
EVENTS_FILE = "events.jsonl"
PLANS_FILE = "plans.jsonl"


MAX_JSON_BYTES = 64 << 20  # summary.json: a few kB per vehicle
MAX_JSONL_BYTES = 512 << 20  # events.jsonl, plans.jsonl: long runs log a lot
MAX_JSON_NESTING = 64  # the record's own files nest 4 deep


class RecordError(Exception):
    """A run directory that cannot be read; one line naming the file."""


def _read(path: Path, limit: int) -> bytes:
    from shared.files import InputFileError, read_input_file

    try:
        return read_input_file(path, limit=limit)
    except InputFileError as exc:
        raise RecordError(f"{path}: cannot read: {exc.strerror}") from None


def _json(text: str, where: str) -> Any:
    """`json.loads` whose every failure is a RecordError naming `where`; nesting bounded."""
    try:
        obj = json.loads(text)
    except RecursionError:
        raise RecordError(f"{where}: JSON nested more than {MAX_JSON_NESTING} deep") from None
    except ValueError as exc:  # JSONDecodeError, or an integer of more than 4300 digits
        raise RecordError(f"{where}: not JSON: {exc}") from None
    stack: list[tuple[Any, int]] = [(obj, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict | list):
            if depth >= MAX_JSON_NESTING:
                raise RecordError(f"{where}: JSON nested more than {MAX_JSON_NESTING} deep")
            stack.extend((v, depth + 1) for v in (node.values() if isinstance(node, dict)
                                                  else node))
    return obj


def read_json(path: Path) -> Any:
    """One JSON document (summary.json); RecordError for anything but a small regular file
    of UTF-8 JSON."""
    try:
        text = _read(path, MAX_JSON_BYTES).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RecordError(f"{path}: not UTF-8 (byte {exc.start})") from None
    return _json(text, str(path))


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The objects of a JSON-lines file (absent: none); lines that are not objects are left
    out, a line that is not UTF-8 JSON is a RecordError naming the file and line."""
    if not os.path.lexists(path):
        return []
    out = []
    for n, raw in enumerate(_read(path, MAX_JSONL_BYTES).splitlines(), 1):
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise RecordError(f"{path}:{n}: not UTF-8 (byte {exc.start})") from None
        if not line.strip():
            continue
        obj = _json(line, f"{path}:{n}")
        if isinstance(obj, dict):
            out.append(obj)
    return out


def finite_number(x: object, limit: float = 1e15) -> TypeGuard[int | float]:
    """A JSON number fit for float(): finite, not a boolean, not beyond +-`limit` (json takes
    `NaN` and integers float() overflows on)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    return -limit <= x <= limit if isinstance(x, int) else math.isfinite(x) and abs(x) <= limit


def plan_problem(plan: Mapping[str, Any]) -> str | None:
    """Why a plans.jsonl entry is not `{"vehicle", "t", "waypoints": [[lat, lon], ...]}`."""
    if not isinstance(plan.get("vehicle"), str):
        return "vehicle: expected a vehicle id"
    if not finite_number(plan.get("t")):
        return "t: expected a number"
    wps = plan.get("waypoints")
    if not isinstance(wps, list):
        return "waypoints: expected a list of [lat, lon]"
    for i, wp in enumerate(wps):
        ok = (isinstance(wp, list) and len(wp) == 2
              and all(isinstance(x, int | float) and not isinstance(x, bool) for x in wp)
              and -90.0 <= wp[0] <= 90.0 and -180.0 <= wp[1] <= 180.0)
        if not ok:
            return f"waypoints[{i}] = {json.dumps(wp)[:40]}: expected [lat, lon] in degrees"
    return None


def read_plans(path: Path) -> list[dict[str, Any]]:
    """plans.jsonl, every entry checked (`plan_problem`); RecordError names the line."""
    plans = read_jsonl(path)
    for n, plan in enumerate(plans, 1):
        problem = plan_problem(plan)
        if problem:
            raise RecordError(f"{path}: plan {n} ({plan.get('vehicle')!r:.30}): {problem}")
    return plans


def load_tracks(run_dir: Path, mission: Mission) -> dict[str, Track]:
    """The tlog of each scenario vehicle that has one; a tlog that is not a regular file (a
    directory, a FIFO that would block the reader) is a RecordError."""
    from shared.files import regular_file_problem

    tracks = {}
    for v in mission.vehicles:
        p = run_dir / f"{v.id}.tlog"
        if not os.path.lexists(p):
            continue
        problem = regular_file_problem(p)
        if problem:
            raise RecordError(f"{p}: cannot read: {problem}")
        try:
            tracks[v.id] = read_tlog(p, v.id)
        except OSError as exc:
            raise RecordError(f"{p}: cannot read: {exc.strerror or exc}") from None
    return tracks


def flights_for(mission: Mission, tracks: Mapping[str, Track],
                activation: Mapping[str, float | None]) -> dict[str, Flight]:
    out = {}
    for vid, tr in tracks.items():
        act = activation.get(vid)
        if act is None:
            act = activation_from_uploads(tr)
        if act is None:
            act = float(tr.t_sim_s[0]) if len(tr) else 0.0
        out[vid] = to_flight(mission, tr, act)
    return out


def snapshot_times(mission: Mission, events: Sequence[Mapping[str, Any]], end_s: float
                   ) -> list[tuple[str, float]]:
    """Four frames like the paper's (a)-(d): early, two moments that matter, the end."""
    moments: list[float] = []
    for tgt in mission.targets:
        if tgt.is_popup and tgt.appears_at_s < end_s:
            moments += [tgt.appears_at_s, tgt.appears_at_s + 60.0]
    for ev in mission.events:
        if ev.at_s < end_s:
            moments += [ev.at_s + (ev.duration_s or 0.0) / 2, ev.at_s + (ev.duration_s or 0.0)
                        + 40.0]
    moments = sorted({round(min(m, end_s), 1) for m in moments if 0.0 < m < end_s})[:2]
    if len(moments) < 2:
        moments = [round(end_s / 3, 1), round(2 * end_s / 3, 1)]
    first = round(min(30.0, end_s / 6), 1)
    return list(zip("abcd", [first, *moments, round(end_s, 1)], strict=True))


def _latest_plans(plans: Sequence[Mapping[str, Any]], t: float) -> dict[str, FloatArray]:
    out: dict[str, FloatArray] = {}
    for p in plans:
        if plan_problem(p) is None and p["t"] <= t and p["waypoints"]:
            out[str(p["vehicle"])] = np.asarray(p["waypoints"], float).reshape(-1, 2)
    return out


def _visited_by(summary: Mapping[str, Any], t: float) -> dict[str, str]:
    return {tid: str(v["by"]) for tid, v in summary["targets"].items()
            if v["visited"] and v["t"] is not None and v["t"] <= t}


def write_pictures(run_dir: Path, mission: Mission, flights: Mapping[str, Flight],
                   summary: Mapping[str, Any], plans: Sequence[Mapping[str, Any]],
                   events: Sequence[Mapping[str, Any]], out_dir: Path | None = None
                   ) -> list[Path]:
    """`snapshots.png` (frames (a)-(d)) and `final.png` (whole flight) like Figs. 11-13."""
    from groundstation.plot import Snapshot, plot_mission, plot_snapshots

    out_dir = out_dir or run_dir
    end_s = float(summary["team"]["mission_time_s"] or 0.0)
    if end_s <= 0.0:
        end_s = max([float(f.t_s[-1]) for f in flights.values() if len(f.t_s)] or [0.0])
    end_s = max(end_s, 1.0)
    snaps = []
    for label, t in snapshot_times(mission, events, end_s):
        tracks = {vid: np.stack([f.lat[(f.t_s >= 0) & (f.t_s <= t)],
                                 f.lon[(f.t_s >= 0) & (f.t_s <= t)]], axis=1)
                  for vid, f in flights.items()}
        snaps.append(Snapshot(label=f"({label})", routes=_latest_plans(plans, t),
                              tracks=tracks, visited=_visited_by(summary, t), t_s=t))
    paths = [out_dir / "snapshots.png", out_dir / "final.png"]
    plot_snapshots(mission, paths[0], snaps)
    tracks_all = {vid: np.stack([f.lat[(f.t_s >= 0) & (f.t_s <= end_s)],
                                 f.lon[(f.t_s >= 0) & (f.t_s <= end_s)]], axis=1)
                  for vid, f in flights.items()}
    team = summary["team"]
    plot_mission(mission, paths[1], tracks=tracks_all, visited=_visited_by(summary, end_s),
                 routes=_latest_plans(plans, 0.0) or None, t_s=end_s,
                 title=f"{mission.name}: flown, {team['targets_visited']}/"
                       f"{team['targets_total']} targets, {team['incursions']} incursions, "
                       f"{team['mission_time_s']:.0f} s"
                       + (", SEPARATION LOST" if team.get("separation_lost") else ""))
    return paths


def analyse(run_dir: Path, mission: Mission, activation: Mapping[str, float | None],
            end_s: float | None = None) -> tuple[dict[str, Any], dict[str, Flight]]:
    """Judge a run directory; `end_s` (mission time the run ended) cuts off what the SITLs
    recorded while the orchestrator was shutting them down."""
    tracks = load_tracks(run_dir, mission)
    flights = flights_for(mission, tracks, activation)
    return judge(mission, flights, tracks, end_s), flights


def write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
