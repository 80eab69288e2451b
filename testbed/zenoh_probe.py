"""Zenoh probe peers inside `testbed.netpart` namespaces: what a partition does to zenoh.

`python -m testbed.zenoh_probe peer ...` is one probe process: a zenoh peer with the companion's
own transport settings (`companion.network.zenoh_config`: peer mode, explicit endpoints,
multicast scouting off, the tuned lease), a liveliness token, and a 20 Hz publisher of
sequence-numbered messages. It writes one JSON line per event on stdout (`ready`, `rx`,
`alive`, `gone`), stamped with CLOCK_MONOTONIC, which is one clock for every namespace.

`measure_recovery()` (`python -m testbed.zenoh_probe measure`) runs N probes in N
namespaces, cuts member p0 off (blackout or partition), heals, and reads from the lines when
the others saw it gone, when traffic stopped, and how long after the heal liveliness and fresh
messages came back.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.netpart import Topology, unavailable_reason

log = logging.getLogger(__name__)

PORT = 7447  # every namespace has its own port space: the same port in each is fine
PERIOD_S = 0.05


# --- the probe process -------------------------------------------------------------------------


def companion_keys(pairs: Sequence[str]) -> dict[str, Any]:
    """`KEY=VALUE` items of the companion's `[zenoh]` table (TOML values), e.g. gossip=false."""
    import tomllib

    return tomllib.loads("\n".join(pairs)) if pairs else {}


def run_peer(name: str, prefix: str, listen: Sequence[str], connect: Sequence[str],
             lease_s: float, period_s: float = PERIOD_S,
             overrides: Sequence[tuple[str, str]] = (),
             companion: Mapping[str, Any] | None = None) -> int:
    import zenoh

    zenoh.try_init_log_from_env()  # type: ignore[no-untyped-call]  # RUST_LOG=zenoh=debug to see why a transport closes

    from companion.config import ZenohConfig
    from companion.network import zenoh_config

    out_lock = threading.Lock()

    def emit(**fields: Any) -> None:
        line = json.dumps({"t": time.monotonic(), **fields})
        with out_lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    def on_msg(sample: Any) -> None:
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        if sender == name:
            return
        body = json.loads(bytes(sample.payload.to_bytes()))
        emit(ev="rx", peer=sender, seq=body["seq"], sent=body["sent"])

    def on_presence(sample: Any) -> None:
        peer = str(sample.key_expr).rsplit("/", 1)[-1]
        if peer != name:
            alive = sample.kind == zenoh.SampleKind.PUT
            emit(ev="alive" if alive else "gone", peer=peer)

    conf = zenoh_config(ZenohConfig(listen=tuple(listen), connect=tuple(connect),
                                    lease_s=lease_s, **dict(companion or {})))
    for key, value in overrides:  # experiments on top of the companion's settings
        conf.insert_json5(key, value)
    with zenoh.open(conf) as session:
        declared: list[Any] = [
            session.liveliness().declare_token(f"{prefix}/presence/{name}"),
            session.liveliness().declare_subscriber(f"{prefix}/presence/*", on_presence,
                                                    history=True),
            session.declare_subscriber(f"{prefix}/msg/*", on_msg),
        ]
        pub: Any = session.declare_publisher(f"{prefix}/msg/{name}")
        emit(ev="ready", zid=str(session.info.zid()))
        seq = 0
        transports: list[str] = []
        while not stop.wait(period_s):
            pub.put(json.dumps({"seq": seq, "sent": time.monotonic()}).encode())
            seq += 1
            now_peers = sorted(str(z) for z in session.info.peers_zid())
            if now_peers != transports:  # when zenoh opens/closes a transport to a peer
                transports = now_peers
                emit(ev="transports", zids=transports)
        pub.undeclare()
        for obj in reversed(declared):
            obj.undeclare()
    emit(ev="closed")
    return 0


# --- the driver --------------------------------------------------------------------------------


class Probe:
    """A running probe process and the events it printed."""

    def __init__(self, proc: subprocess.Popen[bytes], name: str) -> None:
        self.proc = proc
        self.name = name
        self.events: list[dict[str, Any]] = []
        self.other: list[str] = []  # non-JSON output, e.g. zenoh's own log with RUST_LOG
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in iter(self.proc.stdout.readline, b""):
            try:
                ev = json.loads(raw)
            except ValueError:
                self.other.append(raw.decode(errors="replace").rstrip())
                continue
            with self._lock:
                self.events.append(ev)

    def snapshot(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.events)

    def stop(self) -> int | None:
        self.proc.terminate()
        try:
            rc = self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            rc = None
        self._thread.join(timeout=5)
        return rc


def start_probes(topo: Topology, tmp: Path, lease_s: float,
                 overrides: Mapping[str, str] | None = None,
                 connect: str = "all", companion: Sequence[str] = ()) -> dict[str, Probe]:
    """One probe per member, listening on its bridge address and connecting to every other
    member (`connect="all"`) or only to those listed before it (`"lower"`: one TCP link per
    pair instead of two)."""
    prefix = f"ecops/probe/{topo.run_id}"
    probes = {}
    names = list(topo.members)
    for name in names:
        argv = [sys.executable, "-m", "testbed.zenoh_probe", "peer", "--name", name,
                "--prefix", prefix, "--lease-s", str(lease_s)]
        listen, connect_to = topo.zenoh_endpoints(name, PORT)
        if connect == "all":
            connect_to = [f"tcp/{topo.address(o)}:{PORT}" for o in names if o != name]
        argv += [a for e in listen for a in ("--listen", e)]
        argv += [a for e in connect_to for a in ("--connect", e)]
        for key, value in (overrides or {}).items():
            argv += ["--zenoh", f"{key}={value}"]
        for item in companion:
            argv += ["--companion", item]
        err = (tmp / f"probe-{topo.run_id}-{name}.err").open("wb")
        proc = topo.popen(name, argv, stdout=subprocess.PIPE, stderr=err)
        err.close()
        probes[name] = Probe(proc, name)
    return probes


def rx_from(events: Sequence[dict[str, Any]], peer: str) -> list[dict[str, Any]]:
    return [e for e in events if e["ev"] == "rx" and e["peer"] == peer]


def wait_until(cond: Any, timeout_s: float, what: str) -> float:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return time.monotonic()
        time.sleep(0.02)
    raise TimeoutError(f"{what} not within {timeout_s:g} s")


def meshed(probes: dict[str, Probe], since: float = 0.0) -> bool:
    """Every probe has heard fresh (sent after `since`) messages from every other one."""
    for name, p in probes.items():
        evs = p.snapshot()
        for other in probes:
            if other != name and not any(e["sent"] >= since for e in rx_from(evs, other)):
                return False
    return True


@dataclass
class Direction:
    """What receiver `dst` saw of sender `src` around the cut."""

    src: str
    dst: str
    rx_during: int  # messages received while cut (after an in-flight grace)
    backlog_after_heal: int  # messages sent while cut but delivered after the heal
    gone_after_s: float | None  # liveliness `gone` after the cut
    alive_after_heal_s: float | None  # liveliness `alive` again after the heal
    fresh_after_heal_s: float | None  # first message sent after the heal, received


@dataclass
class Recovery:
    mode: str
    blackout_s: float
    lease_s: float
    run_id: str
    peers: int = 2
    connect: str = "all"
    overrides: dict[str, str] = field(default_factory=dict)
    directions: list[Direction] = field(default_factory=list)
    same_side_rx_during: int = 0  # messages between members on the same side while cut

    def summary(self) -> dict[str, Any]:
        def worst(attr: str) -> float | None:
            vals: list[float | None] = [getattr(d, attr) for d in self.directions]
            found = [v for v in vals if v is not None]
            if not found or len(found) < len(vals):
                return None
            return round(max(found), 3)

        gone = [d.gone_after_s for d in self.directions if d.gone_after_s is not None]
        fresh = [d.fresh_after_heal_s for d in self.directions if d.fresh_after_heal_s is not None]
        return {
            "mode": self.mode, "blackout_s": self.blackout_s, "lease_s": self.lease_s,
            "peers": self.peers, "connect": self.connect, "overrides": self.overrides,
            "rx_during_cut": sum(d.rx_during for d in self.directions),
            "backlog_after_heal": sum(d.backlog_after_heal for d in self.directions),
            "same_side_rx_during_cut": self.same_side_rx_during,
            "gone_after_cut_s_max": worst("gone_after_s"),
            "gone_after_cut_s_min": min(gone) if gone else None,
            "alive_after_heal_s_max": worst("alive_after_heal_s"),
            "fresh_msg_after_heal_s_max": worst("fresh_after_heal_s"),
            "fresh_msg_after_heal_s_min": min(fresh) if fresh else None,
        }


GRACE_S = 0.1  # in-flight messages may land just after the cut


def analyse(probes: dict[str, Probe], cut: set[str], t_cut: float, t_heal: float,
            result: Recovery) -> None:
    for dst, p in probes.items():
        evs = p.snapshot()
        for src in probes:
            if src == dst:
                continue
            rx = rx_from(evs, src)
            during = [e for e in rx if t_cut + GRACE_S < e["t"] < t_heal]
            if (src in cut) == (dst in cut):
                result.same_side_rx_during += len(during)
                continue
            gone = [e["t"] for e in evs if e["ev"] == "gone" and e["peer"] == src
                    and t_cut <= e["t"]]
            alive = [e["t"] for e in evs if e["ev"] == "alive" and e["peer"] == src
                     and e["t"] >= t_heal]
            fresh = [e["t"] for e in rx if e["sent"] >= t_heal]
            result.directions.append(Direction(
                src=src, dst=dst, rx_during=len(during),
                backlog_after_heal=sum(1 for e in rx if t_cut + GRACE_S < e["sent"] < t_heal
                                       and e["t"] >= t_heal),
                gone_after_s=round(gone[0] - t_cut, 3) if gone else None,
                alive_after_heal_s=round(alive[0] - t_heal, 3) if alive else None,
                fresh_after_heal_s=round(fresh[0] - t_heal, 3) if fresh else None,
            ))


def measure_recovery(tmp: Path, *, blackout_s: float, lease_s: float = 3.0,
                     mode: str = "blackout", peers: int = 2,
                     recover_timeout_s: float | None = None,
                     overrides: Mapping[str, str] | None = None,
                     connect: str = "all", companion: Sequence[str] = ()) -> Recovery:
    """Cut p0 off from the other probes for `blackout_s`, heal, and measure (see module doc).
    `companion`: companion `[zenoh]` keys (KEY=TOML) the probes are built with."""
    names = [f"p{i}" for i in range(peers)]
    with Topology(names, host_address=False) as topo:
        result = Recovery(mode=mode, blackout_s=blackout_s, lease_s=lease_s, run_id=topo.run_id,
                          peers=peers, overrides=dict(overrides or {}), connect=connect)
        probes = start_probes(topo, tmp, lease_s, overrides, connect, companion)
        try:
            wait_until(lambda: meshed(probes), 30.0, "first messages between all probes")
            time.sleep(1.0)
            if mode == "blackout":
                topo.blackout(["p0"])
            else:
                topo.partition([["p0"], names[1:]])
            # From here the cut is complete (the `ip`/`tc` calls take tens of ms); the heal is
            # timed from before its calls, so recovery figures err on the long side.
            t_cut = time.monotonic()
            time.sleep(blackout_s)
            t_heal = time.monotonic()
            topo.heal()
            timeout = recover_timeout_s or max(30.0, 4 * lease_s + 20.0)
            try:
                wait_until(lambda: meshed(probes, since=t_heal), timeout,
                           "fresh messages in every direction after the heal")
                time.sleep(0.5)  # let liveliness lines that trail the messages land
            except TimeoutError as exc:
                log.warning("%s", exc)
            analyse(probes, {"p0"}, t_cut, t_heal, result)
        finally:
            for p in probes.values():
                p.stop()
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m testbed.zenoh_probe")
    sub = parser.add_subparsers(dest="cmd", required=True)
    peer = sub.add_parser("peer", help="one probe peer (run inside a namespace)")
    peer.add_argument("--name", required=True)
    peer.add_argument("--prefix", required=True)
    peer.add_argument("--listen", action="append", default=[])
    peer.add_argument("--connect", action="append", default=[])
    peer.add_argument("--lease-s", type=float, default=3.0)
    peer.add_argument("--period-s", type=float, default=PERIOD_S)
    peer.add_argument("--zenoh", action="append", default=[], metavar="KEY=JSON5",
                      help="zenoh config override on top of the companion's settings")
    peer.add_argument("--companion", action="append", default=[], metavar="KEY=TOML",
                      help="a companion [zenoh] key, e.g. gossip=false, open_timeout_ms=1000")
    measure = sub.add_parser("measure", help="zenoh detection/recovery around a blackout")
    measure.add_argument("--blackout-s", type=float, default=30.0)
    measure.add_argument("--lease-s", type=float, default=3.0,
                         help="zenoh transport lease of every peer (companion default 3)")
    measure.add_argument("--mode", choices=("blackout", "partition"), default="blackout")
    measure.add_argument("--peers", type=int, default=2)
    measure.add_argument("--repeat", type=int, default=1)
    measure.add_argument("--connect", choices=("all", "lower"), default="all",
                         help="each peer connects to all others, or only to those before it")
    measure.add_argument("--detail", action="store_true", help="also print every direction")
    measure.add_argument("--zenoh", action="append", default=[], metavar="KEY=JSON5",
                         help="zenoh config override on top of the companion's settings, "
                              "e.g. transport/link/tx/queue/congestion_control/block/"
                              "wait_before_close=1000000")
    measure.add_argument("--companion", action="append", default=[], metavar="KEY=TOML",
                         help="a companion [zenoh] key the probes are built with, e.g. "
                              "gossip=false, open_timeout_ms=1000, connect_retry_ms=250")
    ns = parser.parse_args(argv)
    if ns.cmd == "measure":
        logging.basicConfig(level="INFO", stream=sys.stderr, format="%(levelname)s %(message)s")
        return _measure(ns)
    logging.basicConfig(level="WARNING", stream=sys.stderr)
    overrides = [(k, v) for k, _, v in (o.partition("=") for o in ns.zenoh)]
    return run_peer(ns.name, ns.prefix, ns.listen, ns.connect, ns.lease_s, ns.period_s,
                    overrides, companion_keys(ns.companion))


def _measure(ns: argparse.Namespace) -> int:
    reason = unavailable_reason()
    if reason:
        sys.stderr.write(f"zenoh_probe: {reason}\n")
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(ns.repeat):
            result = measure_recovery(Path(tmp), blackout_s=ns.blackout_s, lease_s=ns.lease_s,
                                      mode=ns.mode, peers=ns.peers,
                                      overrides=dict(o.split("=", 1) for o in ns.zenoh),
                                      connect=ns.connect, companion=ns.companion)
            out = result.summary()
            if ns.companion:
                out["companion"] = list(ns.companion)
            if ns.detail:
                out["directions"] = [dataclasses.asdict(d) for d in result.directions]
            sys.stdout.write(json.dumps(out) + "\n")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
