"""`python -m bench.sitl`: speed-up accuracy, CPU cost and flight quality of `ecops-sitl run`.

Three measurements, each printed as a table (or `--json`):

- `pacing`: N real `ecops-sitl run` processes (N in `--instances`) at each speed-up S in
  `--speedups` for `--wall-s` wall seconds; per process the achieved real-time factor (sim
  seconds per wall second, from the process's own `--stats`), its error against S, the worst
  lateness of a step, and CPU use as a fraction of one core.
- `maxspeed`: one process with `--max-speed` for `--sim-s` simulation seconds: the highest
  real-time factor this machine gives (controller + JSBSim + MAVLink streams).
- `quality`: the vehicle core (no sockets) flying a square mission of 1.4 km legs at 14, 18
  and 22 m/s in calm air, and at 18 m/s in 6 and 8 m/s of steady wind: cross-track, altitude
  and airspeed error on straight legs after capture, the worst bank angle, and loiter
  radius/altitude error.

Each instance streams telemetry to a UDP socket that a thread of the benchmark reads like a
client, so packing and sending are part of the measured cost, and the real-time factor is also
measured from outside (`client_rtf`: ATTITUDE.time_boot_ms against arrival time). Run it
under `nice` on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

HOME = "37.7405,-92.1402,0,0"


@dataclass(frozen=True)
class PacingResult:
    instances: int
    speedup: float  # 0: max speed
    instance: int
    sim_s: float
    wall_s: float
    realtime_factor: float
    error_pct: float
    max_lag_s: float
    cpu_pct: float
    sim_per_cpu_s: float  # simulation seconds per CPU second: the speed one whole core gives
    rebased: int
    client_rtf: float  # the same factor seen by a client: ATTITUDE time_boot_ms vs arrival


class _Sinks:
    """UDP sockets the instances stream to; a thread reads them like a client would.

    For each socket it keeps the first and last (arrival wall time, time_boot_ms) of ATTITUDE,
    which gives the real-time factor as seen from outside the process.
    """

    def __init__(self, n: int) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.socks = []
        self.parsers = []
        for _ in range(n):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            self.socks.append(sock)
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            self.parsers.append(parser)
        self.first: list[tuple[float, float] | None] = [None] * n
        self.last: list[tuple[float, float] | None] = [None] * n
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def port(self, i: int) -> int:
        return int(self.socks[i].getsockname()[1])

    def _run(self) -> None:
        while not self._stop.is_set():
            ready = select.select(self.socks, [], [], 0.1)[0]
            now = time.monotonic()
            for sock in ready:
                i = self.socks.index(sock)
                while True:
                    try:
                        data = sock.recv(65536)
                    except BlockingIOError:
                        break
                    for msg in self.parsers[i].parse_buffer(data) or []:
                        if msg.get_type() == "ATTITUDE":
                            point = (now, msg.time_boot_ms / 1000.0)
                            if self.first[i] is None:
                                self.first[i] = point
                            self.last[i] = point

    def rtf(self, i: int) -> float:
        a, b = self.first[i], self.last[i]
        if a is None or b is None or b[0] <= a[0]:
            return math.nan
        return (b[1] - a[1]) / (b[0] - a[0])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for sock in self.socks:
            sock.close()


def run_instances(n: int, speedup: float, sim_s: float, workdir: Path) -> list[PacingResult]:
    """Start `n` SITL processes together, wait for them to stop at `sim_s`, read their stats."""
    sinks = _Sinks(n)
    procs = []
    try:
        for i in range(n):
            port = sinks.port(i)
            stats = workdir / f"stats-{n}-{speedup:g}-{i + 1}.json"
            args = [sys.executable, "-m", "sitl.cli", "run", "--home", HOME,
                    "--instance", str(i + 1), "--out", f"udpout:127.0.0.1:{port}",
                    "--duration", f"{sim_s:g}", "--stats", str(stats), "--log-level", "WARNING"]
            args += ["--max-speed"] if speedup <= 0 else ["--speedup", f"{speedup:g}"]
            procs.append((subprocess.Popen(args, stdout=subprocess.DEVNULL,
                                           stderr=subprocess.PIPE), stats))
        out = []
        for i, (proc, _) in enumerate(procs):
            _, err = proc.communicate()
            if proc.returncode != 0:
                raise RuntimeError(f"SITL {i + 1} exited {proc.returncode}: {err.decode()}")
        sinks.close()
        for i, (_, stats) in enumerate(procs):
            st: dict[str, Any] = json.loads(stats.read_text())
            rtf = float(st["realtime_factor"])
            out.append(PacingResult(
                instances=n, speedup=speedup, instance=i + 1, sim_s=st["sim_s"],
                wall_s=st["wall_s"], realtime_factor=rtf,
                error_pct=100.0 * (rtf / speedup - 1.0) if speedup > 0 else math.nan,
                max_lag_s=st["max_lag_s"], cpu_pct=100.0 * st["cpu_fraction"],
                sim_per_cpu_s=st["sim_s"] / max(st["cpu_s"], 1e-9),
                rebased=int(st["rebased"]), client_rtf=sinks.rtf(i)))
        return out
    finally:
        for proc, _ in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        sinks.close()


@dataclass(frozen=True)
class QualityResult:
    speed_mps: float
    wind: str  # SPEED_MPS/FROM_DEG
    capture_s: float  # worst time after a 90-degree turn until |xtrack| stays < 10 m
    xtrack_turn_max_m: float  # worst cross-track overshoot anywhere on a leg
    xtrack_max_m: float  # after capture (from `capture_s` on, the bar)
    xtrack_rms_m: float
    alt_err_turn_max_m: float  # anywhere on the mission, turns included
    alt_err_max_m: float  # level straight flight after capture (the bar)
    speed_err_max_mps: float
    bank_max_deg: float
    loiter_radius_err_max_m: float
    loiter_alt_err_max_m: float


def flight_quality(speed_mps: float, wind_mps: float = 0.0, wind_from_deg: float = 0.0,
                   capture_s: float = 40.0) -> QualityResult:
    """Fly a 1.4 km square at `speed_mps` in a steady wind and measure tracking."""
    from sitl import missions as mi
    from sitl.vehicle import Home, Vehicle, VehicleConfig

    v = Vehicle(VehicleConfig(home=Home(37.7405, -92.1402, 0.0, 0.0),
                              cruise_speed_mps=speed_mps, wind_speed_mps=wind_mps,
                              wind_from_deg=wind_from_deg))
    bank_max = 0.0
    loiter_r: list[float] = []
    loiter_h: list[float] = []
    for _ in range(round(150.0 / v.ctrl_dt_s)):  # the start loiter, 80 m radius at 100 m
        v.step()
        bank_max = max(bank_max, abs(v.state.roll_rad))
        if v.t_s > 60.0:
            loiter_r.append(abs(math.hypot(*v.pos_ne) - v.cfg.loiter_radius_m))
            loiter_h.append(abs(v.rel_alt_m - 100.0))
    corners = [(0.0, 0.0), (1400.0, 0.0), (1400.0, 1400.0), (0.0, 1400.0), (0.0, 0.0)]
    items = []
    for seq, (n, e) in enumerate(corners):
        lat, lon = v.frame.to_geo(n, e)
        items.append(mi.MissionItem(seq, mi.FRAME_GLOBAL_RELATIVE_ALT_INT, mi.NAV_WAYPOINT, 0,
                                    1, 0.0, 0.0, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7),
                                    100.0))
    v.replace_mission(tuple(items))
    v.start_mission()
    xt: list[float] = []
    alt: list[float] = []
    spd: list[float] = []
    leg_start: dict[int, float] = {}
    last_out: dict[int, float] = {}  # per leg: last time |xtrack| was >= 10 m
    turn_max = alt_turn_max = 0.0
    for _ in range(round((5600.0 / max(speed_mps - wind_mps, 5.0) + 60.0) / v.ctrl_dt_s)):
        v.step()
        v.drain_events()
        bank_max = max(bank_max, abs(v.state.roll_rad))
        leg_start.setdefault(v.current_seq, v.t_s)
        if v.current_seq >= 2:
            alt_turn_max = max(alt_turn_max, abs(v.rel_alt_m - 100.0))
        if v.nav.on_leg and v.current_seq >= 2:
            turn_max = max(turn_max, abs(v.nav.xtrack_m))
            if abs(v.nav.xtrack_m) >= 10.0:
                last_out[v.current_seq] = v.t_s - leg_start[v.current_seq]
        # The first leg starts inside the loiter circle: measure legs 2.. only.
        if v.nav.on_leg and v.current_seq >= 2 and v.t_s - leg_start[v.current_seq] > capture_s:
            xt.append(v.nav.xtrack_m)
            alt.append(abs(v.rel_alt_m - 100.0))
            spd.append(abs(v.state.airspeed_mps - speed_mps))
    if not xt:
        raise RuntimeError("the mission produced no captured straight-leg samples")
    return QualityResult(
        speed_mps=speed_mps, wind=f"{wind_mps:g}/{wind_from_deg:g}",
        capture_s=max(last_out.values(), default=0.0), xtrack_turn_max_m=turn_max,
        xtrack_max_m=max(abs(x) for x in xt),
        xtrack_rms_m=math.sqrt(sum(x * x for x in xt) / len(xt)),
        alt_err_turn_max_m=alt_turn_max,
        alt_err_max_m=max(alt), speed_err_max_mps=max(spd),
        bank_max_deg=math.degrees(bank_max),
        loiter_radius_err_max_m=max(loiter_r), loiter_alt_err_max_m=max(loiter_h))


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def _table(rows: Sequence[object]) -> str:
    dicts = [asdict(r) for r in rows]  # type: ignore[call-overload]
    if not dicts:
        return ""
    cols = list(dicts[0])

    def fmt(x: object) -> str:
        return f"{x:.3f}" if isinstance(x, float) else str(x)

    cells = [[fmt(d[c]) for c in cols] for d in dicts]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(r, widths, strict=True)) for r in cells]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.sitl", description=__doc__.split(
        "\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", nargs="*", metavar="pacing|maxspeed|quality",
                        help="which measurements (default: all three)")
    parser.add_argument("--speedups", type=_floats, default=[1.0, 10.0, 50.0])
    parser.add_argument("--instances", type=_ints, default=[1, 2, 3, 4])
    parser.add_argument("--wall-s", type=float, default=20.0,
                        help="wall seconds per pacing run (the issue's bar uses 60)")
    parser.add_argument("--sim-s", type=float, default=600.0,
                        help="simulation seconds of the max-speed run")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ns = parser.parse_args(argv)
    what = ns.what or ["pacing", "maxspeed", "quality"]
    unknown = set(what) - {"pacing", "maxspeed", "quality"}
    if unknown:
        parser.error(f"unknown measurement {sorted(unknown)[0]!r}")
    report: dict[str, list[dict[str, Any]]] = {}
    out = sys.stdout

    def emit(name: str, rows: Sequence[object]) -> None:
        report[name] = [asdict(r) for r in rows]  # type: ignore[call-overload]
        if not ns.json:
            out.write(f"\n== {name} ==\n{_table(rows)}\n")
            out.flush()

    if not ns.json:
        out.write(f"bench.sitl on {os.cpu_count()} CPUs, load average "
                  f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}\n")
    with tempfile.TemporaryDirectory(prefix="sitl-bench-") as tmp:
        work = Path(tmp)
        if "pacing" in what:
            rows: list[PacingResult] = []
            for s in ns.speedups:
                for n in ns.instances:
                    t0 = time.monotonic()
                    rows += run_instances(n, s, s * ns.wall_s, work)
                    if not ns.json:
                        out.write(f"  pacing S={s:g} N={n}: {time.monotonic() - t0:.1f} s\n")
                        out.flush()
            emit("pacing", rows)
        if "maxspeed" in what:
            emit("maxspeed", run_instances(1, 0.0, ns.sim_s, work))
        if "quality" in what:
            emit("quality", [flight_quality(v) for v in (14.0, 18.0, 22.0)]
                 + [flight_quality(18.0, 6.0, 270.0), flight_quality(18.0, 8.0, 45.0)])
    if ns.json:
        out.write(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
