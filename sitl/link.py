"""MAVLink endpoints for the SITL: pymavlink connections, fault injection and the tlog.

Each `--out` endpoint is one pymavlink connection (`udpout:`, `udpin:`, `tcpin:` ...).
`LinkFaults` decides, per packet and direction, whether a scheduled dropout or random loss
eats it; `TlogWriter` records what actually crossed the link (SPEC 5.4: 8-byte big-endian
microsecond timestamp + raw packet).
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

os.environ.setdefault("MAVLINK20", "1")
import numpy as np
from pymavlink import mavutil

log = logging.getLogger("sitl.link")


class EndpointError(Exception):
    """An endpoint string that is malformed or cannot be opened/bound."""


@dataclass(frozen=True)
class Dropout:
    start_s: float  # simulation seconds
    duration_s: float
    link: int | None = None  # endpoint index; None: every endpoint

    def active(self, t_s: float, link: int) -> bool:
        return (self.link is None or self.link == link) and (
            self.start_s <= t_s < self.start_s + self.duration_s
        )


def parse_dropout(text: str) -> Dropout:
    """`START_S:DURATION_S` or `START_S:DURATION_S:ENDPOINT_INDEX` (0-based --out order)."""
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"expected START_S:DURATION_S[:OUT_INDEX], got {text!r}")
    try:
        start, dur = float(parts[0]), float(parts[1])
        link = int(parts[2]) if len(parts) == 3 else None
    except ValueError:
        raise ValueError(f"expected numbers in START_S:DURATION_S[:OUT_INDEX], got {text!r}") from None
    if start < 0 or dur <= 0 or (link is not None and link < 0):
        raise ValueError(f"dropout needs START_S >= 0 and DURATION_S > 0, got {text!r}")
    return Dropout(start, dur, link)


class LinkFaults:
    def __init__(self, dropouts: tuple[Dropout, ...], loss_pct: float, seed: int) -> None:
        self.dropouts = dropouts
        self.loss = loss_pct / 100.0
        self.rng = np.random.default_rng(seed)
        self.dropped = 0

    def drop(self, t_s: float, link: int) -> bool:
        if any(d.active(t_s, link) for d in self.dropouts) or (
            self.loss > 0 and self.rng.random() < self.loss
        ):
            self.dropped += 1
            return True
        return False


class TlogWriter:
    def __init__(self, path: Path) -> None:
        self._f: IO[bytes] = path.open("wb")

    def write(self, t_us: int, packet: bytes) -> None:
        self._f.write(struct.pack(">Q", t_us) + packet)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


VALID_PREFIXES = ("udpout:", "udpin:", "udp:", "tcpin:", "tcp:", "udpbcast:")


def open_endpoint(spec: str, system_id: int, component_id: int) -> Any:
    if not spec.startswith(VALID_PREFIXES) or spec.count(":") != 2:
        raise EndpointError(
            f"bad endpoint {spec!r}: expected udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT"
        )
    host, _, port = spec.split(":", 1)[1].rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536 or not host:
        raise EndpointError(f"bad endpoint {spec!r}: need HOST:PORT with a port 1-65535")
    try:
        conn = mavutil.mavlink_connection(
            spec, source_system=system_id, source_component=component_id, autoreconnect=True
        )
    except OSError as exc:
        raise EndpointError(f"cannot open endpoint {spec}: {exc.strerror or exc}") from None
    except Exception as exc:  # pymavlink raises bare Exceptions for some bad strings
        raise EndpointError(f"cannot open endpoint {spec}: {exc}") from None
    conn.robust_parsing = True
    return conn
