"""Network partitions for real processes: one Linux network namespace per vehicle.

Topology of one `Topology` (a "run"; names carry a random 6-hex run id so parallel test runs
never collide, and every interface name stays within Linux's 15 characters):

    host netns                                  vehicle netns  ecops-<run>-<i>
    ┌────────────────────────────┐             ┌──────────────────────────────┐
    │ bridge ebr<run>            │   veth pair │ eth0  10.A.B.<i+1>/24        │
    │   (10.A.B.254/24 if        ├─ evh<run><i> ═══ eth0                    │
    │    host_address=True)      │             │ lo    127.0.0.1 (up)         │
    └────────────────────────────┘             └──────────────────────────────┘

Member `i` (0-based, in the order given) gets address 10.A.B.<i+1>; the host, if attached,
10.A.B.254. IPv6 is off inside the namespaces, so zenoh cannot slip past a partition over a
link-local address. Every namespace has its own loopback and port space: a companion's UDP
MAVLink link to its SITL on 127.0.0.1 stays inside its vehicle's namespace (no partition
touches it), and the same port numbers can be used in every namespace.

Observer links (`observer=True`): each member also gets a point-to-point veth of its own to
the host (`eob<run><i>` = 10.C.D.<4i+1>/30 on the host, `obs0` = 10.C.D.<4i+2>/30 inside),
which no fault touches: the ground station's own radio to each vehicle, not part of the
team's network. Members have no route between these /30s, so they cannot talk to each other
over them; a zenoh peer does not forward other peers' traffic (checked: with gossip off, a
peer connected only through a common third peer hears nothing from the other), so a host
session connected to every member over its observer link sees both sides of a partition
without joining them.

Two faults, both leaving the carrier up (radio loss, not an unplugged cable: no interface
event, no socket error inside the namespace):

- `partition(groups)`: each group gets its own bridge (`ebr<run>g<k>`) and its members' host
  ends are moved onto it, so groups share no L2 segment. Members named in no group stay on
  the main bridge (with the host address), unless `host_group` picks the group the host
  stays with.
- `blackout(names)`: `tc qdisc replace ... root pfifo limit 0` on *both* ends of each named
  member's veth: the host end drops everything towards the member, the namespace end
  everything the member sends, so the member is cut off in both directions from everyone.

`heal()` undoes both. `close()` always removes the namespaces, veths and bridges (also on an
exception, and on SIGTERM while the topology is open as a context manager); it kills
processes still left in the run's namespaces. Each run writes a record to `RECORD_DIR`
naming its owner pid; `sweep_stale()` removes the leftovers of runs whose owner is gone.

CLI: `python -m testbed.netpart sweep` (remove stale runs), `python -m testbed.netpart check`
(can namespaces be used here); zenoh recovery after a blackout is
`python -m testbed.zenoh_probe measure`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import types
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

NS_PREFIX = "ecops-"
BRIDGE_PREFIX = "ebr"
VETH_PREFIX = "evh"
OBS_PREFIX = "eob"
OBS_IFNAME = "obs0"
MAX_OBSERVED = 63  # /30s in one /24
NS_IFNAME = "eth0"
MAX_MEMBERS = 200
RECORD_DIR = Path("/run/ecops-netpart")


class NetpartError(RuntimeError):
    """A topology could not be built or changed (the failing command and its stderr)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return _run(["ip", *args], check=check)


def _run(argv: Sequence[str], *, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(list(argv), capture_output=True, text=True, timeout=30)
    if check and proc.returncode != 0:
        raise NetpartError(f"{' '.join(argv)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def unavailable_reason() -> str | None:
    """Why namespaces cannot be used here (None: they can). Tests skip with this reason."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    for tool, package in (("ip", "iproute2"), ("tc", "iproute2"), ("sysctl", "procps")):
        if shutil.which(tool) is None:
            return f"`{tool}` ({package}) is not installed"
    probe = f"{NS_PREFIX}probe-{secrets.token_hex(3)}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"ip netns add is not permitted: {made.stderr.strip()}"
    try:
        inside = _ip("netns", "exec", probe, "ip", "link", "set", "lo", "up", check=False)
        if inside.returncode != 0:
            return f"ip netns exec is not permitted: {inside.stderr.strip()}"
        bridge = f"{BRIDGE_PREFIX}p{secrets.token_hex(3)}"  # not hex after the prefix: no run id
        link = _ip("link", "add", bridge, "type", "bridge", check=False)
        if link.returncode != 0:
            return f"cannot create a bridge: {link.stderr.strip()}"
        _ip("link", "del", bridge, check=False)
    finally:
        _ip("netns", "del", probe, check=False)
    return None


@dataclass(frozen=True)
class Member:
    """One vehicle's (or ground station's) place in the topology."""

    name: str
    index: int
    netns: str
    address: str  # on NS_IFNAME inside `netns`
    host_if: str  # host end of the veth, a port of a bridge


def _proc_start_time(pid: int) -> str | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]  # field 22, starttime: pid reuse cannot fool us


class Topology:
    """Namespaces + veths + bridge for `names`; use as a context manager."""

    def __init__(self, names: Sequence[str], *, host_address: bool = True,
                 observer: bool = False, run_id: str | None = None,
                 record_dir: Path = RECORD_DIR) -> None:
        if not names or len(set(names)) != len(names) or len(names) > MAX_MEMBERS:
            raise ValueError(f"need 1-{MAX_MEMBERS} distinct member names, got {list(names)}")
        if observer and len(names) > MAX_OBSERVED:
            raise ValueError(f"observer links for at most {MAX_OBSERVED} members")
        self.run_id = run_id or secrets.token_hex(3)
        self.host_address_enabled = host_address
        self.bridge = f"{BRIDGE_PREFIX}{self.run_id}"
        self.record = record_dir / f"{self.run_id}.json"
        self.subnet = _pick_subnet(self.run_id)
        self.members: dict[str, Member] = {
            name: Member(name=name, index=i, netns=f"{NS_PREFIX}{self.run_id}-{i}",
                         address=f"{self.subnet}.{i + 1}", host_if=f"{VETH_PREFIX}{self.run_id}{i}")
            for i, name in enumerate(names)
        }
        self.host_address = f"{self.subnet}.254" if host_address else None
        self.observer = observer
        self.obs_subnet = _pick_subnet(self.run_id, skip=(self.subnet,)) if observer else None
        self._group_bridges: list[str] = []
        self._blacked: set[str] = set()
        self._lock = threading.Lock()
        self._old_sigterm: Any = None
        self._closing = False
        self._term_pending = False
        self._open = False

    # --- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> Topology:
        self._install_sigterm()
        try:
            self.open()
        except BaseException:
            self.close()
            self._restore_sigterm()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.close()
        finally:
            self._restore_sigterm()
        if self._term_pending:  # SIGTERM came while tearing down: honour it now
            raise SystemExit(128 + signal.SIGTERM)

    def open(self) -> None:
        self._write_record()
        self._open = True
        _ip("link", "add", self.bridge, "type", "bridge")
        if self.host_address:
            _ip("addr", "add", f"{self.host_address}/24", "dev", self.bridge)
        _ip("link", "set", self.bridge, "up")
        for m in self.members.values():
            _ip("netns", "add", m.netns)
            for key in ("all", "default"):
                _ip("netns", "exec", m.netns, "sysctl", "-q", "-w",
                    f"net.ipv6.conf.{key}.disable_ipv6=1")
            peer = f"evn{self.run_id}{m.index}"
            _ip("link", "add", m.host_if, "type", "veth", "peer", "name", peer)
            _ip("link", "set", peer, "netns", m.netns)
            _ip("-n", m.netns, "link", "set", peer, "name", NS_IFNAME)
            _ip("-n", m.netns, "addr", "add", f"{m.address}/24", "dev", NS_IFNAME)
            _ip("-n", m.netns, "link", "set", NS_IFNAME, "up")
            _ip("-n", m.netns, "link", "set", "lo", "up")
            _ip("link", "set", m.host_if, "master", self.bridge, "up")
            if self.observer:
                self._add_observer_link(m)
        log.info("netpart %s: %s on %s.0/24", self.run_id,
                 ", ".join(f"{m.name}={m.address}" for m in self.members.values()), self.subnet)

    def _add_observer_link(self, m: Member) -> None:
        host_end, ns_end = f"{OBS_PREFIX}{self.run_id}{m.index}", f"eon{self.run_id}{m.index}"
        _ip("link", "add", host_end, "type", "veth", "peer", "name", ns_end)
        _ip("link", "set", ns_end, "netns", m.netns)
        _ip("-n", m.netns, "link", "set", ns_end, "name", OBS_IFNAME)
        _ip("-n", m.netns, "addr", "add", f"{self.observer_address(m.name)}/30", "dev",
            OBS_IFNAME)
        _ip("-n", m.netns, "link", "set", OBS_IFNAME, "up")
        _ip("addr", "add", f"{self._obs(m.index, 1)}/30", "dev", host_end)
        _ip("link", "set", host_end, "up")

    def _obs(self, index: int, k: int) -> str:
        assert self.obs_subnet is not None
        return f"{self.obs_subnet}.{4 * index + k}"

    def observer_address(self, name: str) -> str:
        """Member `name`'s end of its observer link (reachable from the host only)."""
        if not self.observer:
            raise ValueError("this topology has no observer links")
        return self._obs(self.members[name].index, 2)

    def close(self) -> None:
        """Remove everything this run made; safe to call twice and after a failed open."""
        with self._lock:
            if not self._open:
                return
            self._closing = True  # a SIGTERM now must not cut the teardown short
            try:
                _teardown(self.run_id, [m.netns for m in self.members.values()])
                self.record.unlink(missing_ok=True)
                self._open = False
            finally:
                self._closing = False
            log.info("netpart %s: removed", self.run_id)

    def _write_record(self) -> None:
        self.record.parent.mkdir(parents=True, exist_ok=True)
        body = {"pid": os.getpid(), "start": _proc_start_time(os.getpid()),
                "netns": [m.netns for m in self.members.values()]}
        tmp = self.record.with_suffix(".tmp")
        tmp.write_text(json.dumps(body))
        tmp.replace(self.record)

    def _install_sigterm(self) -> None:
        # SIGTERM's default action skips `finally`; turn it into SystemExit while we are open.
        if threading.current_thread() is not threading.main_thread():
            return
        if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            return

        def on_term(signum: int, frame: types.FrameType | None) -> None:
            if self._closing:
                self._term_pending = True
                return
            raise SystemExit(128 + signum)

        self._old_sigterm = signal.signal(signal.SIGTERM, on_term)

    def _restore_sigterm(self) -> None:
        if self._old_sigterm is not None:
            signal.signal(signal.SIGTERM, self._old_sigterm)
            self._old_sigterm = None

    # --- running processes inside ----------------------------------------------------------

    def address(self, name: str) -> str:
        return self.members[name].address

    def netns(self, name: str) -> str:
        return self.members[name].netns

    def command(self, name: str, argv: Sequence[str]) -> list[str]:
        """`argv` wrapped to run inside member `name`'s namespace."""
        return ["ip", "netns", "exec", self.members[name].netns, *argv]

    def popen(self, name: str, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen[Any]:
        return subprocess.Popen(self.command(name, argv), **kwargs)

    def zenoh_endpoints(self, name: str, port: int = 7447) -> tuple[list[str], list[str]]:
        """(listen, connect) for member `name`: listen on its bridge address, connect only to
        the members listed before it. One TCP link per pair: with both sides dialling (and
        gossip on), a cut-off peer sees the others gone only when TCP gives up, 8-13 s later
        instead of one lease (docs/reliability.md). Pair with scouting/gossip/enabled=false."""
        me = self.members[name]
        earlier = [m for m in self.members.values() if m.index < me.index]
        return ([f"tcp/{me.address}:{port}"], [f"tcp/{m.address}:{port}" for m in earlier])

    def inside(self, name: str) -> contextlib.AbstractContextManager[None]:
        """Sockets made by this thread inside the block live in member `name`'s namespace."""
        return in_netns(self.members[name].netns)

    def pids(self, name: str) -> list[int]:
        out = _ip("netns", "pids", self.members[name].netns, check=False).stdout
        return [int(p) for p in out.split()]

    # --- faults ----------------------------------------------------------------------------

    def partition(self, groups: Sequence[Iterable[str]], *, host_group: int | None = None) -> None:
        """Split the members into `groups` that share no L2 segment (see module docstring).
        Replaces any earlier partition or blackout."""
        sets = [list(g) for g in groups]
        seen: set[str] = set()
        for g in sets:
            for name in g:
                if name not in self.members:
                    raise ValueError(f"unknown member {name!r}")
                if name in seen:
                    raise ValueError(f"member {name!r} is in two groups")
                seen.add(name)
        if host_group is not None and not 0 <= host_group < len(sets):
            raise ValueError(f"host_group {host_group} is not a group index")
        self.heal()
        for k, g in enumerate(sets):
            if k == host_group:
                continue
            br = f"{self.bridge}g{k}"
            _ip("link", "add", br, "type", "bridge")
            self._group_bridges.append(br)
            _ip("link", "set", br, "up")
            for name in g:
                _ip("link", "set", self.members[name].host_if, "master", br)
        log.info("netpart %s: partition %s", self.run_id, sets)

    def blackout(self, names: Iterable[str]) -> None:
        """Drop everything to and from each named member (pfifo limit 0 on both veth ends)."""
        for name in names:
            m = self.members[name]
            _run(["tc", "qdisc", "replace", "dev", m.host_if, "root", "pfifo", "limit", "0"])
            _run(["ip", "netns", "exec", m.netns,
                  "tc", "qdisc", "replace", "dev", NS_IFNAME, "root", "pfifo", "limit", "0"])
            self._blacked.add(name)
        log.info("netpart %s: blackout %s", self.run_id, sorted(self._blacked))

    def heal(self) -> None:
        """Every member back on the main bridge, no qdisc dropping anything."""
        for m in self.members.values():
            _ip("link", "set", m.host_if, "master", self.bridge)
        for br in self._group_bridges:
            _ip("link", "del", br, check=False)
        self._group_bridges.clear()
        for name in sorted(self._blacked):
            m = self.members[name]
            _run(["tc", "qdisc", "del", "dev", m.host_if, "root"], check=False)
            _run(["ip", "netns", "exec", m.netns, "tc", "qdisc", "del", "dev", NS_IFNAME, "root"],
                 check=False)
        self._blacked.clear()
        log.info("netpart %s: healed", self.run_id)


CLONE_NEWNET = 0x40000000


@contextlib.contextmanager
def in_netns(netns: str) -> Iterator[None]:
    """Move the calling thread into network namespace `netns` for the block, then back.

    A socket belongs to the namespace it was created in for its whole life, whichever thread
    uses it later: so an in-process helper (the fly's MAVLink relay) can live in a vehicle's
    namespace while the rest of the process stays on the host. Only this thread moves; do not
    start processes or threads inside the block. (`os.setns` is Python 3.12+; libc's here.)"""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        target = os.open(f"/run/netns/{netns}", os.O_RDONLY)
        try:
            if libc.setns(target, CLONE_NEWNET) != 0:
                err = ctypes.get_errno()
                raise NetpartError(f"setns {netns}: {os.strerror(err)}")
        finally:
            os.close(target)
        try:
            yield
        finally:
            if libc.setns(home, CLONE_NEWNET) != 0:  # a thread stuck elsewhere is a bug
                raise NetpartError(f"setns back from {netns}: "
                                   f"{os.strerror(ctypes.get_errno())}")
    finally:
        os.close(home)


def _pick_subnet(run_id: str, skip: Iterable[str] = ()) -> str:
    """10.A.B, from the run id; skips a /24 the host already routes (only matters with a host
    address, but an unused one is picked either way) and those in `skip`."""
    routes = _run(["ip", "-4", "route", "show", "table", "all"], check=False).stdout
    seed = int(run_id, 16) if all(c in "0123456789abcdef" for c in run_id) else hash(run_id)
    taken = set(skip)
    for k in range(512):
        v = (seed + k * 7919) % (56 * 256)
        a, b = 200 + v // 256, v % 256
        if f"10.{a}.{b}." not in routes and f"10.{a}.{b}" not in taken:
            return f"10.{a}.{b}"
    raise NetpartError("no free 10.200-255.x.0/24 subnet")


def _teardown(run_id: str, netns: Iterable[str]) -> None:
    for ns in netns:
        for pid in _ip("netns", "pids", ns, check=False).stdout.split():
            # Only processes started inside this run's namespaces are here.
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
        _ip("netns", "del", ns, check=False)
    # A namespace held open by a process that outlives it keeps its veth end: delete the host
    # ends (which takes the pair) and the bridges explicitly.
    for name in _links():
        if name.startswith((f"{VETH_PREFIX}{run_id}", f"{BRIDGE_PREFIX}{run_id}",
                            f"{OBS_PREFIX}{run_id}")):
            _ip("link", "del", name, check=False)


def _links() -> list[str]:
    out = _ip("-o", "link", "show", check=False).stdout
    names = []
    for line in out.splitlines():
        parts = line.split(":", 2)
        if len(parts) >= 2:
            names.append(parts[1].strip().split("@")[0])
    return names


def _run_id_of(name: str) -> str | None:
    for prefix in (VETH_PREFIX, BRIDGE_PREFIX, OBS_PREFIX):
        rest = name.removeprefix(prefix)
        if rest != name and len(rest) >= 6 and all(c in "0123456789abcdef" for c in rest[:6]):
            return rest[:6]
    if name.startswith(NS_PREFIX):
        rest = name.removeprefix(NS_PREFIX).split("-")[0]
        if len(rest) == 6 and all(c in "0123456789abcdef" for c in rest):
            return rest
    return None


def _owner_alive(record: Mapping[str, Any]) -> bool:
    pid = record.get("pid")
    if not isinstance(pid, int):
        return False
    start = record.get("start")
    return start is not None and _proc_start_time(pid) == start


def sweep_stale(record_dir: Path = RECORD_DIR) -> list[str]:
    """Remove namespaces, veths and bridges of runs whose owner process is gone; returns the
    run ids removed. Runs with a live owner (a parallel test run) are left alone."""
    live: set[str] = set()
    if record_dir.is_dir():
        for rec in record_dir.glob("*.json"):
            try:
                body = json.loads(rec.read_text())
            except (OSError, ValueError):
                body = {}
            if isinstance(body, dict) and _owner_alive(body):
                live.add(rec.stem)
    netns = _ip("netns", "list", check=False).stdout.split("\n")
    ns_names = [line.split()[0] for line in netns if line.strip()]
    found: dict[str, list[str]] = {}
    for name in [*ns_names, *_links()]:
        rid = _run_id_of(name)
        if rid is not None and not name.startswith(f"{NS_PREFIX}probe"):
            found.setdefault(rid, [])
            if name.startswith(NS_PREFIX):
                found[rid].append(name)
    if record_dir.is_dir():
        for rec in record_dir.glob("*.json"):
            if rec.stem not in live:
                found.setdefault(rec.stem, [])
    removed = []
    for rid, spaces in sorted(found.items()):
        if rid in live:
            continue
        _teardown(rid, spaces)
        (record_dir / f"{rid}.json").unlink(missing_ok=True)
        removed.append(rid)
    if removed:
        log.warning("netpart: removed stale runs %s", ", ".join(removed))
    return removed


# --- CLI ---------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m testbed.netpart", description=__doc__.split(
        "\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("sweep", help="remove namespaces/links of runs whose owner is gone")
    sub.add_parser("check", help="say whether namespaces can be used here")
    ns = parser.parse_args(argv)
    logging.basicConfig(level="INFO", stream=sys.stderr, format="%(levelname)s %(message)s")
    if ns.cmd == "check":
        reason = unavailable_reason()
        sys.stdout.write(f"{reason or 'network namespaces usable'}\n")
        return 1 if reason else 0
    removed = sweep_stale()
    sys.stdout.write(f"removed {len(removed)} stale run(s) {' '.join(removed)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
