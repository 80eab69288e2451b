"""Real time and real processes: planning-cycle CPU, daemon memory, SITL speed.

* `planning_cycles`: CPU ms of one 1 Hz planning cycle per vehicle vs team size and task count.
  A cycle is what the daemon's planner does each second: reroot at the commit point, 10
  generations, `best()`; plus the market's share of a trading round for that vehicle (one
  `value_without` per owned task for its sell bid and one `value_with` per market item, one
  item per other vehicle). Tasks are split among the vehicles by the greedy auction.
* `companion_memory`: RSS of a real `ecops-companion` (with a real `ecops-sitl run` to fly and
  its zenoh session) after it has settled, read from /proc.
* `sitl_speed`: 1-4 concurrent `ecops-sitl run --speedup S --duration D`: achieved real-time
  factor (simulated seconds / wall seconds, start-up included) and CPU % per instance.
"""

from __future__ import annotations

import math
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.auctions import greedy_auction
from bench.ours import mission_of, start_state
from bench.routing import random_instance
from ecops.planner import VehiclePlanner

ROOT = Path(__file__).resolve().parents[1]


def _cycle_ms(p: VehiclePlanner, market_items: list[str], cycles: int) -> tuple[float, float]:
    """(planning ms, market ms) per cycle, CPU."""
    plan_s = market_s = 0.0
    for _ in range(cycles):
        c0 = time.process_time()
        plan = p.best()
        p.reroot(plan.state_at(plan.start.t_s + 1.0))
        p.step(10)
        p.best()
        c1 = time.process_time()
        for t in p.tasks:
            p.value_without(t)
        for t in market_items:
            p.value_with(t)
        c2 = time.process_time()
        plan_s += c1 - c0
        market_s += c2 - c1
    return 1000 * plan_s / cycles, 1000 * market_s / cycles


def cycle_sample(nv: int, nt: int, seed: int, cycles: int = 1) -> tuple[float, float]:
    """(planning ms, market ms) per cycle of one vehicle of a team of `nv` sharing `nt`
    targets (instance `500 + seed`, vehicle `seed % nv`; all vehicles run the same code)."""
    inst = random_instance(500 + seed, nv, nt)
    mission = mission_of(inst)
    alloc = greedy_auction(inst).routes
    k = seed % nv
    p = VehiclePlanner(mission, f"uav{k + 1}", np.random.default_rng(seed),
                       start=start_state(inst, k))
    p.set_tasks([f"t{i}" for i in alloc.get(k, [])])
    p.step(10)
    others = [f"t{i}" for v, r in alloc.items() if v != k for i in r[:1]]
    return _cycle_ms(p, others[: nv - 1], cycles)


def cycle_rows(samples: dict[tuple[int, int], list[tuple[float, float]]]
               ) -> list[dict[str, float]]:
    """Median and worst per (team size, targets) over the seeds' samples."""
    rows = []
    for (nv, nt), got in sorted(samples.items()):
        plan_ms = [a for a, _ in got]
        market_ms = [b for _, b in got]
        tot = np.add(plan_ms, market_ms)
        rows.append({"vehicles": nv, "tasks": nt, "plan_ms": float(np.median(plan_ms)),
                     "market_ms": float(np.median(market_ms)),
                     "total_ms": float(np.median(tot)), "worst_ms": float(tot.max()),
                     "samples": len(got)})
    return rows


def planning_cycles(teams: tuple[int, ...], tasks: tuple[int, ...], seeds: int,
                    cycles: int = 5) -> list[dict[str, float]]:
    return cycle_rows({(nv, nt): [cycle_sample(nv, nt, seed, cycles) for seed in range(seeds)]
                       for nv in teams for nt in tasks})


def paper_cycle(seeds: int = 10, cycles: int = 10) -> dict[str, float]:
    """The paper's case (scenarios/paper-fig11.toml): one vehicle owning its 3 targets."""
    from ecops.planner import VehicleState
    from ecops.scenario import parse_scenario

    path = ROOT / "scenarios" / "paper-fig11.toml"
    m = parse_scenario(path.read_text(), str(path))
    v = m.vehicles[0]
    out: dict[str, float] = {}
    samples = []
    plan = []
    market = []
    gen_ms = []
    for seed in range(seeds):
        p = VehiclePlanner(m, v.id, np.random.default_rng(seed),
                           start=VehicleState(v.start_ne[0], v.start_ne[1], 1.0))
        p.set_tasks([t.id for t in m.known_targets(0.0)][:3])
        p.step(10)
        a, b = _cycle_ms(p, [], cycles)
        samples.append(a + b)
        plan.append(a)
        market.append(b)
        c0 = time.process_time()
        p.step(20)
        gen_ms.append(1000 * (time.process_time() - c0) / 20)
    # the bar is on the planning part; the market part is the sell-bid pricing of a
    # trading round (one value_without per owned task), reported beside it
    out["plan_median_ms"] = float(np.median(plan))
    out["plan_worst_ms"] = float(np.max(plan))
    out["market_median_ms"] = float(np.median(market))
    out["median_ms"] = float(np.median(samples))
    out["ms_per_generation"] = float(np.median(gen_ms))
    out["worst_ms"] = float(np.max(samples))
    return out


def _free_port(kind: int) -> int:
    while True:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in (14540, 14550):
            return port


def _exe(name: str) -> str | None:
    return shutil.which(name, path=str(Path(sys.executable).parent)) or shutil.which(name)


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def companion_memory(settle_s: float = 15.0, measure_s: float = 60.0) -> dict[str, object]:
    """Run one real daemon against one real SITL, holding at speed-up 1 before activation:
    RSS after `settle_s`, and its CPU share over the `measure_s` after that."""
    comp, sitl = _exe("ecops-companion"), _exe("ecops-sitl")
    if comp is None or sitl is None:
        return {"ok": False, "why": "ecops-companion / ecops-sitl not installed"}
    with tempfile.TemporaryDirectory() as tmp:
        mav = _free_port(socket.SOCK_DGRAM)
        zport = _free_port(socket.SOCK_STREAM)
        cfg = Path(tmp) / "companion.toml"
        cfg.write_text("\n".join([
            "[vehicle]", 'id = "uav1"', 'team = "bench"',
            f'scenario = "{ROOT / "scenarios" / "paper-fig13.toml"}"',
            "[mavlink]", f'url = "udpin://127.0.0.1:{mav}"', "system_id = 1",
            "connect_timeout_s = 5",
            "[zenoh]", f'listen = ["tcp/127.0.0.1:{zport}"]', "connect = []", "lease_s = 1.0",
            "[security]", "authenticate = false",
            "[runtime]", "speedup = 1", f'state_dir = "{tmp}"', ""]))
        s = subprocess.Popen([sitl, "run", "--out", f"udpout:127.0.0.1:{mav}",
                              "--seed", "1"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        c = subprocess.Popen([comp, "--config", str(cfg)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE)
        try:
            time.sleep(settle_s)
            if c.poll() is not None:
                err = (c.stderr.read() if c.stderr else b"").decode(errors="replace")
                return {"ok": False, "why": f"ecops-companion exited {c.returncode}: "
                        + (err.strip().splitlines() or [""])[-1][:200]}
            cpu0, t0 = _cpu_s(c.pid), time.perf_counter()
            time.sleep(measure_s)
            cpu = (_cpu_s(c.pid) - cpu0) / (time.perf_counter() - t0)
            return {"ok": True, "rss_mb": _rss_mb(c.pid), "sitl_rss_mb": _rss_mb(s.pid),
                    "cpu_pct": 100 * cpu, "measured_s": measure_s,
                    "state": "holding, waiting for activate"}
        finally:
            _stop(c)
            _stop(s)


def plan_preview(n_vehicles: int, n_targets: int, budget_s: float,
                 mem_cap_bytes: int = 6_000_000_000) -> dict[str, object]:
    """`groundstation plan --budget-s` on a random obstacle-free scenario of `n_vehicles` x
    `n_targets` on a 9 x 9 km field (issue 14's case), as a real process under an address
    space cap: wall seconds, peak RSS (from its rusage), planning time, how far the market got."""
    import json

    from bench.scenario_gen import random_scenario
    from ecops.scenario import dump_scenario

    doc = random_scenario(np.random.default_rng(14), n_vehicles, n_targets, 0, 0,
                          field_size_m=(9000.0, 9000.0), name=f"preview-{n_vehicles}x{n_targets}")

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (mem_cap_bytes, mem_cap_bytes))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(dump_scenario(doc))
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, "-m", "groundstation.plan", str(path), "--json",
                              "--budget-s", str(budget_s)], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, preexec_fn=cap)
        out = p.stdout.read() if p.stdout else b""
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
    row: dict[str, object] = {"vehicles": n_vehicles, "targets": n_targets,
                              "budget_s": budget_s, "wall_s": wall,
                              "peak_rss_mb": usage.ru_maxrss / 1024.0, "exit": p.returncode}
    if p.returncode == 0:
        obj = json.loads(out)
        row.update(planning_s=obj["planning_time_s"], converged=obj["market"]["converged"],
                   rounds=obj["market"]["rounds"], unassigned=len(obj["unassigned"]))
    return row


def sitl_speed(speedups: tuple[float, ...], counts: tuple[int, ...],
               wall_s: float = 8.0) -> list[dict[str, float]]:
    sitl = _exe("ecops-sitl")
    rows: list[dict[str, float]] = []
    if sitl is None:
        return rows
    for sp in speedups:
        for n in counts:
            duration = sp * wall_s
            ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            procs = []
            for i in range(n):
                port = _free_port(socket.SOCK_DGRAM)
                procs.append(subprocess.Popen(
                    [sitl, "run", "--speedup", str(sp), "--duration", str(duration),
                     "--instance", str(i + 1), "--out", f"udpout:127.0.0.1:{port}",
                     "--seed", str(i)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            walls = []
            for p in procs:
                p.wait(timeout=20 * wall_s + 60)
                walls.append(time.perf_counter() - t0)
            ru = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime
            rows.append({"speedup": sp, "instances": n, "sim_s": duration,
                         "wall_s": max(walls), "rtf": duration / max(walls),
                         "rc": float(max(abs(p.returncode) for p in procs)),
                         "cpu_pct_each": 100 * cpu / max(walls) / n})
    return rows


def sitl_startup_s() -> float:
    """Wall time of a run that simulates almost nothing: the start-up cost of one instance."""
    sitl = _exe("ecops-sitl")
    if sitl is None:
        return math.nan
    port = _free_port(socket.SOCK_DGRAM)
    t0 = time.perf_counter()
    subprocess.run([sitl, "run", "--max-speed", "--duration", "0.1", "--out",
                    f"udpout:127.0.0.1:{port}"], stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=120, check=False)
    return time.perf_counter() - t0


def sitl_speed_all(quick: bool) -> dict[str, object]:
    """The SITL rows (`python -m bench.sitl` is the SITL's own, longer benchmark: pacing
    error, client-side real-time factor, flight quality)."""
    speedups = (10.0, 50.0) if quick else (1.0, 10.0, 50.0)
    counts = (1,) if quick else (1, 2, 3, 4)
    wall = 3.0 if quick else 5.0
    startup = min(sitl_startup_s() for _ in range(1 if quick else 3))
    rows = sitl_speed(speedups, counts, wall)
    rows += sitl_max_speed(counts, 200.0 if quick else 1000.0)
    for r in rows:
        # only meaningful when the run is much longer than the start-up
        steady = r["wall_s"] - startup
        r["rtf_steady"] = r["sim_s"] / steady if steady > startup else math.nan
    return {"startup_s": startup, "rows": rows, "wall_target_s": wall}


def sitl_max_speed(counts: tuple[int, ...], sim_s: float) -> list[dict[str, float]]:
    """`--max-speed` (no pacing): the real-time factor ceiling on this machine."""
    sitl = _exe("ecops-sitl")
    rows: list[dict[str, float]] = []
    if sitl is None:
        return rows
    for n in counts:
        ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sitl, "run", "--max-speed", "--duration", str(sim_s),
                                   "--instance", str(i + 1), "--out",
                                   f"udpout:127.0.0.1:{_free_port(socket.SOCK_DGRAM)}",
                                   "--seed", str(i)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                 for i in range(n)]
        for p in procs:
            p.wait(timeout=1200)
        wall = time.perf_counter() - t0
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime
        rows.append({"speedup": math.inf, "instances": n, "sim_s": sim_s, "wall_s": wall,
                     "rtf": sim_s / wall, "rc": float(max(abs(p.returncode) for p in procs)),
                     "cpu_pct_each": 100 * cpu / wall / n})
    return rows
