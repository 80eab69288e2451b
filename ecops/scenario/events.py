"""`[[events]]`: the kinds a scenario may schedule (`EVENT_KINDS`) and their checks."""

from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final

from ecops.mission import Event
from ecops.scenario.reader import MISSING, Reader

_EVENT_BASE_KEYS: Final = ("at_s", "kind", "vehicle", "duration_s")


@dataclass(frozen=True)
class EventKind:
    """What an `[[events]]` entry of this kind needs.

    `vehicle` and `duration` are "required", "optional" or "forbidden". `params` maps each
    extra key the kind accepts to a checker `(value, key_path, reader) -> parsed value`; the
    parsed values land in `Event.params`.
    """

    description: str
    vehicle: str = "required"
    duration: str = "required"
    params: Mapping[str, Callable[[object, str, Reader], object]] | None = None
    required_params: tuple[str, ...] = ()


def _check_groups(value: object, key: str, reader: Reader) -> object:
    groups = reader.array(value, key, min_len=2)
    seen: dict[str, str] = {}
    out: list[tuple[str, ...]] = []
    for gi, group in enumerate(groups):
        gkey = f"{key}[{gi}]"
        members = reader.array(group, gkey, min_len=1)
        ids: list[str] = []
        for mi, member in enumerate(members):
            mkey = f"{gkey}[{mi}]"
            vid = reader.string(member, mkey)
            reader.known_vehicle(vid, mkey)
            if vid in seen:
                reader.fail(mkey, vid, f"vehicle is already in {seen[vid]}")
            seen[vid] = gkey
            ids.append(vid)
        out.append(tuple(ids))
    return tuple(out)


def _check_flag(value: object, key: str, reader: Reader) -> bool:
    if not isinstance(value, bool):
        reader.fail(key, value, "must be true or false")
    return value


# A fault on a vehicle may wait, past `at_s`, for that vehicle's first mission upload: a fault
# meant to hit a vehicle flying for its tasks must not hit one still planning its departure
# (which a loaded machine can delay by many seconds of simulation time).
_FAULT_PARAMS: Mapping[str, Callable[[object, str, Reader], object]] = {
    "after_first_upload": _check_flag}

EVENT_KINDS: dict[str, EventKind] = {
    "link_dropout": EventKind(
        "companion<->autopilot MAVLink link of `vehicle` down for `duration_s`",
        params=_FAULT_PARAMS,
    ),
    "kill_companion": EventKind("SIGKILL the daemon of `vehicle`", duration="forbidden",
                                params=_FAULT_PARAMS),
    "restart_companion": EventKind(
        "stop the daemon of `vehicle` cleanly and start it again after `duration_s` (default 0)",
        duration="optional", params=_FAULT_PARAMS,
    ),
    "stop_companion": EventKind(
        "SIGSTOP the daemon of `vehicle` (silent, not closed); SIGCONT after `duration_s` "
        "(absent: stopped for the rest of the run)",
        duration="optional", params=_FAULT_PARAMS,
    ),
    "partition": EventKind(
        "split the companions' network for `duration_s`: `vehicle` alone against the rest, "
        "or the explicit `groups` (list of lists of vehicle ids)",
        vehicle="optional",
        params={"groups": _check_groups},
    ),
    "target_turn": EventKind(
        "from `at_s` on, target `target` really moves with `velocity_mps` [north, east]; the "
        "team is not told (it learns it from sensor reports); the run is judged against it",
        vehicle="forbidden", duration="forbidden",
        params={"target": lambda v, k, r: r.ident(v, k),
                "velocity_mps": lambda v, k, r: r.velocity(v, k)},
        required_params=("target", "velocity_mps"),
    ),
}
"""Known `[[events]]` kinds. Parts that play new faults add entries here (or pass an extended
mapping as `parse_scenario(..., event_kinds=...)`)."""




def read_events(
    r: Reader, doc: Mapping[str, Any], kinds: Mapping[str, EventKind], time_limit_s: float
) -> tuple[Event, ...]:
    out: list[Event] = []
    for i, raw in enumerate(r.array(doc.get("events", []), "events")):
        path = f"events[{i}]"
        et = r.table(raw, path)
        kind = r.string(r.get(et, path, "kind"), f"{path}.kind")
        if kind not in kinds:
            known = sorted(kinds)
            close = difflib.get_close_matches(kind, known, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}?" if close else "known: " + ", ".join(known)
            r.fail(f"{path}.kind", kind, f"unknown event kind; {hint}")
        spec = kinds[kind]
        params_spec = dict(spec.params or {})
        allowed = list(_EVENT_BASE_KEYS) + list(params_spec)
        if spec.vehicle == "forbidden":
            allowed.remove("vehicle")
        if spec.duration == "forbidden":
            allowed.remove("duration_s")
        r.keys(et, path, allowed)
        # events.at_s's range is [0, time_limit_s], inside SCENARIO_RANGES["events.at_s"].
        at_s = r.number(r.get(et, path, "at_s"), f"{path}.at_s")
        if not 0.0 <= at_s <= time_limit_s:
            r.fail(f"{path}.at_s", et["at_s"],
                   f"must be within [0, time_limit_s = {time_limit_s:g}]")
        vehicle: str | None = None
        if "vehicle" in et:
            vehicle = r.string(et["vehicle"], f"{path}.vehicle")
            r.known_vehicle(vehicle, f"{path}.vehicle")
        elif spec.vehicle == "required":
            r.fail(f"{path}.vehicle", MISSING, f"a {kind!r} event needs a vehicle")
        duration: float | None = None
        if "duration_s" in et:
            duration = r.bounded(et["duration_s"], f"{path}.duration_s", "events.duration_s")
        elif spec.duration == "required":
            r.fail(f"{path}.duration_s", MISSING, f"a {kind!r} event needs a duration")
        params: dict[str, object] = {}
        for pk in spec.required_params:
            if pk not in et:
                r.fail(f"{path}.{pk}", MISSING, f"a {kind!r} event needs `{pk}`")
        for pk, check in params_spec.items():
            if pk in et:
                params[pk] = check(et[pk], f"{path}.{pk}", r)
        if kind == "partition" and vehicle is None and "groups" not in params:
            r.fail(f"{path}.vehicle", MISSING,
                   "a 'partition' event needs `vehicle` (isolated from the rest) or `groups`")
        if kind == "partition" and vehicle is not None and "groups" in params:
            r.fail(f"{path}.groups", et["groups"], "give `vehicle` or `groups`, not both")
        out.append(Event(at_s, kind, vehicle, duration, params))
    return tuple(out)

