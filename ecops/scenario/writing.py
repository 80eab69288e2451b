"""`Mission` -> scenario document -> TOML text, the way the shipped scenarios read."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from ecops.mission import (
    Mission,
)


def mission_to_document(mission: Mission) -> dict[str, Any]:
    """The scenario document that `mission_from_document` turns back into `mission`."""
    doc: dict[str, Any] = {"name": mission.name}
    if mission.description:
        doc["description"] = mission.description
    w = mission.objective
    doc |= {
        "time_limit_s": mission.time_limit_s,
        "visit_radius_m": mission.visit_radius_m,
        "no_fly_margin_m": mission.no_fly_margin_m,
        "home": {"lat": mission.home.lat, "lon": mission.home.lon, "alt_m": mission.home.alt_m},
        "field": {"polygon": [[p.lat, p.lon] for p in mission.field_polygon]},
        "objective": {
            "vehicle_value": w.vehicle_value,
            "fuel_value": w.fuel_value,
            "loss_scale": w.loss_scale,
            "out_of_window_fraction": w.out_of_window_fraction,
        },
        "vehicles": [
            {
                "id": v.id,
                "start": {"lat": v.start.lat, "lon": v.start.lon, "alt_m": v.start.alt_m},
                "cruise_speed_mps": v.cruise_speed_mps,
                "min_turn_radius_m": v.min_turn_radius_m,
                "endurance_s": v.endurance_s,
            }
            for v in mission.vehicles
        ],
        "targets": [],
        "obstacles": [],
        "safety": {
            "min_horizontal_separation_m": mission.safety.min_horizontal_m,
            "min_vertical_separation_m": mission.safety.min_vertical_m,
            "min_height_m": mission.min_height_m,
            "max_height_m": mission.max_height_m,
        },
    }
    for t in mission.targets:
        td: dict[str, Any] = {
            "id": t.id, "lat": t.position.lat, "lon": t.position.lon, "reward": t.reward,
        }
        if t.window_s is not None:
            td["window_s"] = list(t.window_s)
        if t.velocity_mps != (0.0, 0.0):
            td["velocity_mps"] = list(t.velocity_mps)
        if t.appears_at_s > 0.0:
            td["appears_at_s"] = t.appears_at_s
        doc["targets"].append(td)
    for z in mission.no_fly:
        doc["obstacles"].append({"id": z.id, "polygon": [[p.lat, p.lon] for p in z.polygon]})
    for h in mission.threats:
        doc["obstacles"].append({
            "id": h.id, "center": {"lat": h.center.lat, "lon": h.center.lon},
            "radius_m": h.radius_m, "sigma_m": h.sigma_m, "lethality": h.lethality,
        })
    if mission.events:
        doc["events"] = []
        for e in mission.events:
            ed: dict[str, Any] = {"at_s": e.at_s, "kind": e.kind}
            if e.vehicle is not None:
                ed["vehicle"] = e.vehicle
            if e.duration_s is not None:
                ed["duration_s"] = e.duration_s
            ed |= {k: _plain(v) for k, v in e.params.items()}
            doc["events"].append(ed)
    return doc



def dump_scenario(doc: Mapping[str, Any]) -> str:
    """Scenario document (plain dicts/lists/numbers/strings) -> TOML text.

    Scalars first, then `[tables]`, then `[[arrays of tables]]`; nested tables inside those
    are written inline (`start = { lat = ..., lon = ... }`) and arrays on one line, the way the
    shipped scenarios read. numpy scalars and arrays are accepted. `None` values are left out.
    `tomllib.loads(dump_scenario(doc))` gives `doc` back (tuples become lists).
    """
    doc = _plain(doc)
    scalars: list[str] = []
    tables: list[str] = []
    arrays: list[str] = []
    for key, value in doc.items():
        if isinstance(value, dict):
            tables.append(f"\n[{_toml_key(key)}]\n" + _toml_entries(value))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for item in value:
                arrays.append(f"\n[[{_toml_key(key)}]]\n" + _toml_entries(item))
        else:
            scalars.append(f"{_toml_key(key)} = {_toml_value(value)}\n")
    return "".join(scalars) + "".join(tables) + "".join(arrays)


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_INT64 = (-(2**63), 2**63 - 1)


def _toml_entries(table: Mapping[str, Any]) -> str:
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in table.items())


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_string(text: str) -> str:
    if any(0xD800 <= ord(c) <= 0xDFFF for c in text):
        raise ValueError(f"cannot write a lone surrogate to TOML: {text!r}")
    # A JSON string is a TOML basic string, except that TOML also wants DEL escaped.
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise ValueError(f"integer out of TOML's 64-bit range: {value}")
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        if not value:
            return "{}"
        inner = ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + inner + " }"
    raise TypeError(f"cannot write {type(value).__name__} to TOML: {value!r}")


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple | np.ndarray):
        return [_plain(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value
