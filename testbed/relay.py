"""A UDP relay between one SITL and its companion: the command link `ecops-sitl fly` controls.

The SITL sends to the relay (`--out udpout:127.0.0.1:RELAY`), the relay forwards to the
companion's `udpin` port and sends the companion's answers back to wherever the SITL sent from.
Two jobs for the orchestrator:

- **faults in mission time**: `blackout(wall_s)` drops every packet both ways for that long (a
  scenario's `link_dropout`), starting now; the SITL's own `--dropout` is scheduled in its own
  simulation clock, which does not know when the mission was activated;
- **ground truth for the orchestrator**: the latest GLOBAL_POSITION_INT the autopilot sent
  (read before a blackout drops it), so the progress line and the "everyone is home" check
  rest on what the aircraft does, not on what a daemon says.

One thread per relay, `select` with a short timeout; headers are read by hand (no decoding of
the other packets), so it costs next to nothing.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass

log = logging.getLogger("testbed.relay")

MSG_GLOBAL_POSITION_INT = 33
_GPI = struct.Struct("<IiiiihhhH")  # time_boot_ms lat lon alt relative_alt vx vy vz hdg


@dataclass(frozen=True)
class Fix:
    """The autopilot's latest position report (GLOBAL_POSITION_INT)."""

    wall_s: float  # time.monotonic() when it passed the relay
    boot_s: float  # the SITL's simulation time (time_boot_ms)
    lat: float
    lon: float
    rel_alt_m: float
    vn_mps: float
    ve_mps: float


def parse_fix(data: bytes, wall_s: float) -> Fix | None:
    """The last GLOBAL_POSITION_INT in one datagram (MAVLink 1 or 2 framing), if any."""
    fix = None
    i = 0
    n = len(data)
    while i + 8 <= n:
        magic = data[i]
        if magic == 0xFD:  # MAVLink 2: magic len incompat compat seq sys comp msgid[3]
            if i + 10 > n:
                break
            plen = data[i + 1]
            sig = 13 if data[i + 2] & 0x01 else 0
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            start, total = i + 10, 12 + plen + sig
        elif magic == 0xFE:  # MAVLink 1: magic len seq sys comp msgid
            plen = data[i + 1]
            msgid = data[i + 5]
            start, total = i + 6, 8 + plen
        else:
            i += 1
            continue
        if msgid == MSG_GLOBAL_POSITION_INT and start + plen <= n:
            payload = data[start:start + plen].ljust(_GPI.size, b"\0")  # v2 trims zeros
            t, lat, lon, _alt, rel, vx, vy, _vz, _hdg = _GPI.unpack_from(payload)
            fix = Fix(wall_s, t / 1000.0, lat / 1e7, lon / 1e7, rel / 1000.0, vx / 100.0,
                      vy / 100.0)
        i += total
    return fix


class Relay:
    """Forward UDP between a SITL and a companion on loopback; see the module docstring."""

    def __init__(self, listen_port: int, companion_port: int, name: str = "") -> None:
        self.name = name
        self.companion = ("127.0.0.1", companion_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", listen_port))
        self.sock.setblocking(False)
        self._sitl: tuple[str, int] | None = None
        self._blackout_until = 0.0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.fix: Fix | None = None
        self.forwarded = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name=f"relay-{name}", daemon=True)

    def start(self) -> Relay:
        self._thread.start()
        return self

    def blackout(self, wall_s: float) -> None:
        with self._lock:
            self._blackout_until = max(self._blackout_until, time.monotonic() + wall_s)

    @property
    def blacked_out(self) -> bool:
        return time.monotonic() < self._blackout_until

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.sock.close()

    def _run(self) -> None:
        sock = self.sock
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([sock], [], [], 0.2)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            for _ in range(256):
                try:
                    data, addr = sock.recvfrom(65535)
                except BlockingIOError:
                    break
                except OSError:
                    return
                now = time.monotonic()
                from_companion = addr == self.companion
                if not from_companion:
                    self._sitl = addr
                    fix = parse_fix(data, now)
                    if fix is not None:
                        self.fix = fix
                if now < self._blackout_until:
                    self.dropped += 1
                    continue
                dest = self._sitl if from_companion else self.companion
                if dest is None:
                    continue
                try:
                    sock.sendto(data, dest)
                    self.forwarded += 1
                except OSError:
                    pass  # nobody listening yet (the companion starts after the SITL)
