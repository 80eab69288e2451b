"""Fault timelines from a run record (issue 8, docs/reliability.md).

For every fault `ecops-sitl fly` played (`fault` events), when the team noticed it, when the
lost vehicle's tasks had new owners and when those were visited; who owned what when; which
target was reported visited by whom.

The daemons' events are read from their journals (`state/<vehicle>/events.jsonl`, exact
times; the logs, `logs/<vehicle>-companion.log`, in an older record): what a daemon publishes on
zenoh in the moment it comes back (SIGCONT, a restart) is lost while its sessions open again,
the journal has it. Every time is the orchestrator's mission
time: its own events' `t`; a daemon's `t` (which starts at its own receipt of `activate`, which
a loaded CPU delays by seconds) plus the offset its zenoh events show (`t_fly`, stamped on
receipt, minus `t`). A market event's `t_market` (when the market decided it, on the daemon's
clock) is moved by the same offset.

`python -m groundstation.faults RUN_DIR [--json]` prints the timeline of a run.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from companion.journal import JOURNAL_NAME, read_journal
from groundstation.record import read_jsonl

Event = dict[str, Any]
ROUNDING_S = 0.01  # a zenoh event's `t` is rounded to this


def when(e: Event) -> float:
    """The event's time on the orchestrator's clock (nan before activation)."""
    t = e.get("t_fly", e.get("t"))
    return math.nan if t is None else float(t)


def market_when(e: Event) -> float:
    """A market event's own time (when the market decided it), on the orchestrator's clock."""
    tm, t = e.get("t_market"), e.get("t")
    if tm is None or t is None:
        return when(e)
    return float(tm) + (when(e) - float(t))


def _value(text: str) -> Any:
    if text in ("True", "False"):
        return text == "True"
    if text == "None":
        return None
    try:
        return float(text)
    except ValueError:
        return text


def read_record(run_dir: Path) -> list[Event]:
    """The orchestrator's events and every daemon's (from its log where there is one)."""
    raw = read_jsonl(run_dir / "events.jsonl")
    fly = [e for e in raw if e.get("source") != "companion"]
    vehicles = sorted({str(e["vehicle"]) for e in raw if e.get("vehicle")})
    daemon: list[Event] = []
    for v in vehicles:
        logged = log_events(run_dir, v, raw)
        daemon += logged if logged else [e for e in raw if e.get("source") == "companion"
                                          and e.get("vehicle") == v]
    return fly + daemon


def companion(events: Iterable[Event], kind: str | None = None,
              vehicle: str | None = None) -> list[Event]:
    return [e for e in events if e.get("source") == "companion"
            and (kind is None or e.get("kind") == kind)
            and (vehicle is None or e.get("node", e.get("vehicle")) == vehicle)
            and not math.isnan(when(e))]


def tasks_of(e: Event) -> frozenset[str]:
    raw = str(e.get("tasks", "-"))
    return frozenset() if raw in ("", "-") else frozenset(raw.split(","))


@dataclass
class Life:
    """When a vehicle's daemon was running and able to act (not killed, not stopped)."""

    down: list[tuple[float, float]] = field(default_factory=list)  # [start, end)

    def up(self, t: float) -> bool:
        return not any(a <= t < b for a, b in self.down)


def lives(events: list[Event]) -> dict[str, Life]:
    out: dict[str, Life] = {}
    end = max((when(e) for e in events if not math.isnan(when(e))), default=0.0)
    for e in events:
        if e.get("source") != "fly" or e.get("kind") != "fault":
            continue
        v, t0 = str(e["vehicle"]), when(e)
        kind = e["fault"]
        if kind not in ("kill_companion", "stop_companion", "restart_companion"):
            continue
        back = [when(x) for x in events if x.get("source") == "fly"
                and x.get("kind") == "fault_end" and x.get("vehicle") == v
                and x.get("fault") in ("stop_companion", "restart_companion") and when(x) > t0]
        t1 = min(back, default=math.inf) if kind != "kill_companion" else math.inf
        if kind == "kill_companion":  # a restart_companion right after brings it back
            restarts = [when(x) for x in events if x.get("source") == "fly"
                        and x.get("kind") == "fault_end" and x.get("vehicle") == v
                        and x.get("fault") == "restart_companion" and when(x) > t0]
            t1 = min(restarts, default=math.inf)
        out.setdefault(v, Life()).down.append((t0, min(t1, end + 1.0)))
    return out


def ownership(events: list[Event]) -> dict[str, list[tuple[float, frozenset[str]]]]:
    """vehicle -> [(t, tasks it flies for from t on)], from its `allocation` events (those
    before activation count from the start)."""
    out: dict[str, list[tuple[float, frozenset[str]]]] = {}
    for e in events:
        if e.get("source") != "companion" or e.get("kind") != "allocation":
            continue
        t = when(e)
        out.setdefault(str(e["vehicle"]), []).append((-math.inf if math.isnan(t) else t,
                                                      tasks_of(e)))
    for v, lf in lives(events).items():  # a killed daemon flies for nothing; restarted, it
        for a, _b in lf.down:          # starts from nothing
            if any(e.get("kind") == "fault" and e.get("fault") == "kill_companion"
                   and e.get("vehicle") == v and when(e) == a for e in events):
                out.setdefault(v, []).append((a, frozenset()))
    for v in out:
        out[v].sort(key=lambda x: x[0])
    return out


def owned_at(own: dict[str, list[tuple[float, frozenset[str]]]], v: str,
             t: float) -> frozenset[str]:
    cur: frozenset[str] = frozenset()
    for ti, tasks in own.get(v, []):
        if ti > t:
            break
        cur = tasks
    return cur


def visits(events: list[Event]) -> dict[str, list[tuple[str, float]]]:
    """target -> [(vehicle, t)] of the daemons' `visited` reports."""
    out: dict[str, list[tuple[str, float]]] = {}
    for e in companion(events, "visited"):
        out.setdefault(str(e["target"]), []).append((str(e["vehicle"]), when(e)))
    return out


_LOG_LINE = re.compile(r" INFO companion: ([a-z_]+) ?(.*?)(?: \(t=(-?[0-9.]+)\))?\Z")
_UP_LINE = re.compile(r" INFO companion: ecops-companion \S+ \(team .*\) up;")


def log_events(run_dir: Path, vehicle: str, events: list[Event]) -> list[Event]:
    """The daemon's own events, `t_fly` from the daemon's `t` by the offset its zenoh events in
    `events` show (median of `t_fly - t`), for each process apart: a restarted daemon's
    restored clock sits another 0.6 s or so off the orchestrator's, and one median over both
    put its re-election at the end of a run (after the orchestrator began to stop the daemons)
    before the stop. Read from the daemon's journal (`state/<vehicle>/events.jsonl`: exact
    times, one life per incarnation), or from its log in a record made before there was one."""
    runs = _journal_runs(run_dir, vehicle)
    if runs is None:
        runs = _log_runs(run_dir, vehicle)
    return _on_fly_clock(runs, vehicle, events)


def _journal_runs(run_dir: Path, vehicle: str) -> list[list[Event]] | None:
    path = run_dir / "state" / vehicle / JOURNAL_NAME
    if not path.is_file():
        return None
    runs: dict[object, list[Event]] = {}  # one list per process, in order of appearance
    for rec in read_journal(path):
        if rec.get("vehicle") != vehicle or rec.get("kind") == "up":
            continue
        t = rec.get("t")
        ev: Event = {**rec, "source": "companion", "from_log": True,
                     "t": None if t is None else float(t)}
        runs.setdefault(rec.get("daemon_incarnation"), []).append(ev)
    return list(runs.values())


def _log_runs(run_dir: Path, vehicle: str) -> list[list[Event]]:
    path = run_dir / "logs" / f"{vehicle}-companion.log"
    if not path.exists():
        return []
    runs: list[list[Event]] = []  # one list per process (each begins with an "up" line)
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if _UP_LINE.search(line) is not None or not runs:
            runs.append([])
        m = _LOG_LINE.search(line)
        if m is None:
            continue
        t = None if m.group(3) is None else float(m.group(3))
        ev: Event = {"kind": m.group(1), "vehicle": vehicle, "source": "companion",
                     "from_log": True, "t": t}
        for part in m.group(2).split(" "):
            k, eq, val = part.partition("=")
            if k == "vehicle":  # a market event about another vehicle (lost, joined, ...)
                k = "subject"
            if eq and k not in ev:
                ev[k] = _value(val)
        runs[-1].append(ev)
    return runs


def _on_fly_clock(runs: list[list[Event]], vehicle: str, events: list[Event]) -> list[Event]:
    mine = [e for e in events if e.get("source") == "companion" and e.get("vehicle") == vehicle
            and e.get("t") is not None and e.get("t_fly") is not None]
    overall = [when(e) - float(e["t"]) for e in mine]
    out: list[Event] = []
    for i, run in enumerate(runs):
        # this process's zenoh events: those in its span of daemon time, up to the next's start
        # (less the zenoh events' rounding of `t` to 0.01 s)
        times = [float(e["t"]) - ROUNDING_S for e in run if e["t"] is not None]
        nxt = [float(e["t"]) - ROUNDING_S for later in runs[i + 1:] for e in later
               if e["t"] is not None]
        lo = -math.inf if i == 0 else (min(times) if times else math.inf)
        hi = min(nxt) if nxt else math.inf
        offsets = [when(e) - float(e["t"]) for e in mine if lo <= float(e["t"]) < hi]
        offset = statistics.median(offsets or overall or [0.0])
        for ev in run:
            t = ev["t"]
            ev["t_fly"] = None if t is None else round(float(t) + offset, 2)
            out.append(ev)
    return out


@dataclass(frozen=True)
class Overlap:
    task: str
    vehicles: tuple[str, str]
    start: float
    end: float

    @property
    def duration(self) -> float:
        return self.end - self.start


def overlaps(events: list[Event], end_t: float) -> list[Overlap]:
    """Every span in which two running daemons both flew for one task."""
    own = ownership(events)
    life = lives(events)
    times = sorted({t for v in own.values() for t, _ in v}
                   | {t for lf in life.values() for a, b in lf.down for t in (a, b)})
    times = [t for t in times if t <= end_t] + [end_t]
    out: list[Overlap] = []
    open_: dict[tuple[str, str, str], float] = {}
    for i, t in enumerate(times[:-1]):
        held: dict[str, list[str]] = {}
        for v in own:
            if v in life and not life[v].up(t):
                continue
            for task in owned_at(own, v, t):
                held.setdefault(task, []).append(v)
        now = set()
        for task, vs in held.items():
            for a in vs:
                for b in vs:
                    if a < b:
                        now.add((task, a, b))
                        open_.setdefault((task, a, b), t)
        for key in [k for k in open_ if k not in now]:
            out.append(Overlap(key[0], (key[1], key[2]), open_.pop(key), t))
        if i == len(times) - 2:
            for key, t0 in open_.items():
                out.append(Overlap(key[0], (key[1], key[2]), t0, times[-1]))
    return out


@dataclass
class Timeline:
    """One fault, on the orchestrator's clock (mission s)."""

    fault: str
    vehicle: str
    at: float
    ended: float | None = None
    was_coordinator: bool = False
    tasks: list[str] = field(default_factory=list)  # the vehicle flew for these at the fault
    visited_before: list[str] = field(default_factory=list)
    peers_saw_gone: float | None = None  # first other daemon's zenoh liveliness loss
    market_noticed: float | None = None  # market_vehicle_lost / a new coordinator elected
    new_coordinator: str | None = None
    elected: float | None = None
    reowned: dict[str, float] = field(default_factory=dict)  # task -> first other owner at
    reowned_by: dict[str, str] = field(default_factory=dict)
    visited: dict[str, float] = field(default_factory=dict)  # task -> first visit after it
    resumed: float | None = None  # stop: the daemon measured its stop (`resumed` event)
    resigned: float | None = None
    restored: float | None = None  # restart: the daemon carried on from its state directory
    restored_visited: list[str] = field(default_factory=list)
    restored_claims: list[str] = field(default_factory=list)

    def rows(self) -> list[tuple[str, float | None]]:
        def rel(t: float | None) -> float | None:
            return None if t is None else round(t - self.at, 2)

        out = [("peers saw it gone", rel(self.peers_saw_gone)),
               ("market noticed", rel(self.market_noticed))]
        if self.elected is not None:
            out.append((f"new coordinator {self.new_coordinator}", rel(self.elected)))
        if self.reowned:
            out.append(("all its tasks re-owned", rel(max(self.reowned.values()))))
        if self.visited:
            out.append(("all its tasks visited", rel(max(self.visited.values()))))
        if self.resumed is not None:
            out.append(("resumed (measured its stop)", rel(self.resumed)))
        if self.restored is not None:
            out.append(("restored from its state directory", rel(self.restored)))
        return out


def timelines(run_dir: Path, events: list[Event] | None = None) -> list[Timeline]:
    events = read_record(run_dir) if events is None else events
    own = ownership(events)
    seen = visits(events)
    out: list[Timeline] = []
    for f in events:
        if f.get("source") != "fly" or f.get("kind") != "fault":
            continue
        v, t0 = str(f["vehicle"]), when(f)
        tl = Timeline(str(f["fault"]), v, t0)
        if tl.fault == "restart_companion":
            continue  # part of the kill_companion before it (a crash and systemd's restart)
        ends = [when(x) for x in events if x.get("source") == "fly"
                and x.get("kind") == "fault_end" and x.get("vehicle") == v and when(x) > t0]
        tl.ended = min(ends) if ends else None
        # (before activation too: the first term is usually elected then)
        coord = [e for e in events if e.get("source") == "companion"
                 and e.get("kind") == "coordinator" and e.get("vehicle") == v
                 and (e.get("t") is None or when(e) <= t0)]
        tl.was_coordinator = bool(coord and coord[-1].get("me"))
        held = owned_at(own, v, t0 - 1e-6)  # (a killed one holds nothing from t0 on)
        tl.visited_before = sorted(t for t, vs in seen.items()
                                   if any(u == v and ti <= t0 for u, ti in vs))
        tl.tasks = sorted(held)
        gone = [when(e) for e in companion(events, "peer") if e.get("peer") == v
                and e.get("alive") is False and when(e) >= t0 - 1.0]
        tl.peers_saw_gone = min(gone) if gone else None
        lost = [market_when(e) for e in companion(events, "market_vehicle_lost")
                if e.get("subject", e.get("vehicle")) == v and market_when(e) >= t0 - 1.0]
        elected = [e for e in companion(events, "market_coordinator_elected")
                   if e.get("coordinator") != v and market_when(e) >= t0 - 1.0]
        if tl.was_coordinator and elected:
            first = min(elected, key=market_when)
            tl.elected, tl.new_coordinator = market_when(first), str(first["coordinator"])
            lost.append(tl.elected)
        tl.market_noticed = min(lost) if lost else None
        for task in sorted(held - set(tl.visited_before)):
            for u, series in own.items():
                if u == v:
                    continue
                got = [t for t, ts in series if t >= t0 - 1.0 and task in ts]
                if got and (task not in tl.reowned or min(got) < tl.reowned[task]):
                    tl.reowned[task], tl.reowned_by[task] = min(got), u
            # (by anyone: the vehicle itself may get it back once it is running again)
            later = [ti for _, ti in seen.get(task, []) if ti >= t0 - 1.0]
            if later:
                tl.visited[task] = min(later)
        res = [when(e) for e in companion(events, "resumed", v) if when(e) >= t0]
        tl.resumed = min(res) if res else None
        rsg = [market_when(e) for e in companion(events, "market_coordinator_resigned", v)
               if when(e) >= t0]
        tl.resigned = min(rsg) if rsg else None
        rst = [e for e in companion(events, "restored", v) if when(e) >= t0]
        if rst:
            tl.restored = when(rst[0])
            tl.restored_visited = sorted(tasks_of({"tasks": rst[0].get("visited", "-")}))
            tl.restored_claims = sorted(tasks_of({"tasks": rst[0].get("claims", "-")}))
        out.append(tl)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundstation.faults",
                                 description="fault timelines of an ecops-sitl fly run record")
    ap.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args(argv)
    if not (ns.run_dir / "events.jsonl").is_file():
        sys.stderr.write(f"groundstation.faults: {ns.run_dir}: no events.jsonl\n")
        return 2
    tls = timelines(ns.run_dir)
    if ns.json:
        sys.stdout.write(json.dumps([asdict(t) for t in tls], indent=1) + "\n")
        return 0
    for tl in tls:
        role = " (coordinator)" if tl.was_coordinator else ""
        sys.stdout.write(f"{tl.fault} {tl.vehicle}{role} at t={tl.at:.1f} s; tasks "
                         f"{','.join(tl.tasks) or '-'}; visited before "
                         f"{','.join(tl.visited_before) or '-'}\n")
        for name, dt in tl.rows():
            sys.stdout.write(f"  {name:36s} {'-' if dt is None else f'+{dt:.1f} s'}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
