"""Sensor reports of targets (`ecops/<team>/sensor/<target>`): wire format and typed decode.

A report says where a target was seen at mission time `t` and how it moves; the daemon turns
it into an information update of its planner (SPEC 2.2: "update target information from
sensor/ground data"; SPEC 2.4: reports update what is predicted). Producers: `ecops-sitl fly`
(the simulated truth of moving targets, 1 Hz), or a real sensor feed.

    {"t": 12.0, "target": "t3", "lat": 37.74, "lon": -92.14, "velocity_mps": [0.0, 4.0]}

Extra keys are allowed (a producer may add `reward`, `id`, ...) and ignored. Anything else —
not JSON, wrong types, missing keys, non-finite or out-of-range numbers, a body naming
another target than its key — raises `SensorError` with a one-line reason; the daemon counts
and logs those and changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec

MAX_REPORT_BYTES = 4096
MAX_SPEED_MPS = 1.0e3  # as the market's TaskSpec bound: nothing downstream may overflow
MAX_T_S = 1.0e7


class SensorError(ValueError):
    """A sensor report that cannot be used (malformed or inconsistent)."""


class _Wire(msgspec.Struct, forbid_unknown_fields=False):
    t: float
    target: str
    lat: float
    lon: float
    velocity_mps: tuple[float, float] = (0.0, 0.0)


_decoder = msgspec.json.Decoder(_Wire)


@dataclass(frozen=True)
class SensorReport:
    t_s: float  # mission time of the observation
    target: str
    lat: float
    lon: float
    velocity_mps: tuple[float, float]


def decode_report(payload: bytes, key_target: str | None = None) -> SensorReport:
    """Decode and check one report; `key_target` is the last part of the key it came on."""
    if len(payload) > MAX_REPORT_BYTES:
        raise SensorError(f"report of {len(payload)} bytes (at most {MAX_REPORT_BYTES})")
    try:
        w = _decoder.decode(payload)
    except msgspec.DecodeError as exc:
        raise SensorError(f"malformed report: {exc}") from None
    except RecursionError:  # msgspec's depth bound (an unknown key's value is skipped)
        raise SensorError("malformed report: nested too deep") from None
    vn, ve = w.velocity_mps
    if not all(math.isfinite(x) for x in (w.t, w.lat, w.lon, vn, ve)):
        raise SensorError("non-finite number in report")
    if not (-90.0 <= w.lat <= 90.0 and -180.0 <= w.lon <= 180.0):
        raise SensorError(f"lat/lon out of range: {w.lat}, {w.lon}")
    if not 0.0 <= w.t <= MAX_T_S:
        raise SensorError(f"report time {w.t} outside [0, {MAX_T_S:g}] s")
    if math.hypot(vn, ve) > MAX_SPEED_MPS:
        raise SensorError(f"target speed over {MAX_SPEED_MPS:g} m/s")
    if not w.target or len(w.target) > 64:
        raise SensorError("bad target id")
    if key_target is not None and key_target != w.target:
        raise SensorError(f"report on key {key_target!r} names target {w.target!r}")
    return SensorReport(float(w.t), w.target, float(w.lat), float(w.lon), (float(vn), float(ve)))
