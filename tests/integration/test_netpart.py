"""`testbed.netpart` with real processes in real network namespaces: raw UDP and zenoh stop in
both directions while cut and flow again after the heal; a SITL's MAVLink loopback link
inside a vehicle's namespace is untouched by it; nothing is left behind, whatever happens."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from testbed import netpart
from testbed.netpart import Topology
from testbed.zenoh_probe import Probe, measure_recovery, meshed, rx_from, wait_until

REASON = netpart.unavailable_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"netpart: {REASON}")

@pytest.fixture(scope="module", autouse=True)
def _sweep_leftovers_of_crashed_runs() -> None:
    netpart.sweep_stale()  # a killed earlier run must not make this one fail


UDP_PORT = 5600  # the same port in every namespace: each has its own port space

# Sends to every peer at 50 Hz, prints what it hears (the Probe event format) and any error.
CHATTER = textwrap.dedent("""
    import json, select, socket, sys, time
    me, port, peers = sys.argv[1], int(sys.argv[2]), [p.split("=") for p in sys.argv[3:]]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", port))
    seq, next_t = 0, 0.0
    while True:
        now = time.monotonic()
        if now >= next_t:
            for _, ip in peers:
                try:
                    s.sendto(json.dumps({"from": me, "sent": now, "seq": seq}).encode(), (ip, port))
                except OSError as exc:
                    print(json.dumps({"t": now, "ev": "err", "error": str(exc)}), flush=True)
            seq, next_t = seq + 1, now + 0.02
        if select.select([s], [], [], 0.005)[0]:
            body = json.loads(s.recv(4096))
            print(json.dumps({"t": time.monotonic(), "ev": "rx", "peer": body["from"],
                              "seq": body["seq"], "sent": body["sent"]}), flush=True)
""")


def our_leftovers(run_id: str) -> list[str]:
    spaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    return [w for w in (spaces + links).replace(":", " ").replace("@", " ").split()
            if run_id in w]


def chatters(topo: Topology, tmp_path: Path) -> dict[str, Probe]:
    script = tmp_path / "chatter.py"
    script.write_text(CHATTER)
    out = {}
    for name in topo.members:
        peers = [f"{o}={topo.address(o)}" for o in topo.members if o != name]
        proc = topo.popen(name, [sys.executable, str(script), name, str(UDP_PORT), *peers],
                          stdout=subprocess.PIPE)
        out[name] = Probe(proc, name)
    return out


def count_between(probes: dict[str, Probe], src: str, dst: str, t0: float, t1: float) -> int:
    return sum(1 for e in rx_from(probes[dst].snapshot(), src) if t0 < e["t"] < t1)


def errors(probes: dict[str, Probe]) -> list[dict[str, object]]:
    return [e for p in probes.values() for e in p.snapshot() if e["ev"] == "err"]


@pytest.fixture
def topo3() -> Iterator[Topology]:
    with Topology(["a", "b", "c"]) as topo:
        yield topo
    assert our_leftovers(topo.run_id) == []


def test_wiring_addresses_loopback_and_no_ipv6(topo3: Topology) -> None:
    assert len({topo3.address(n) for n in topo3.members}) == 3
    assert topo3.host_address is not None and topo3.host_address.endswith(".254")
    for name in topo3.members:
        out = subprocess.run(topo3.command(name, ["ip", "-o", "addr"]), capture_output=True,
                             text=True, check=True).stdout
        assert f"inet {topo3.address(name)}/24" in out and "inet 127.0.0.1/8" in out
        assert "inet6" not in out  # nothing can route around a partition over IPv6
    assert len(our_leftovers(topo3.run_id)) >= 3 + 3 + 1  # namespaces, veths, bridge
    a, b, c = (topo3.address(n) for n in "abc")
    assert topo3.zenoh_endpoints("a") == ([f"tcp/{a}:7447"], [])
    assert topo3.zenoh_endpoints("c", 9000) == ([f"tcp/{c}:9000"],
                                                [f"tcp/{a}:9000", f"tcp/{b}:9000"])


def test_blackout_cuts_udp_both_ways_and_heal_restores_it(topo3: Topology,
                                                          tmp_path: Path) -> None:
    probes = chatters(topo3, tmp_path)
    try:
        wait_until(lambda: meshed(probes), 15, "UDP between all three")
        topo3.blackout(["a"])
        t_cut = time.monotonic()
        time.sleep(1.0)
        t_heal = time.monotonic()
        topo3.heal()
        wait_until(lambda: meshed(probes, since=t_heal), 15, "UDP after the heal")
        for other in ("b", "c"):
            assert count_between(probes, "a", other, t_cut + 0.1, t_heal) == 0  # a's egress
            assert count_between(probes, other, "a", t_cut + 0.1, t_heal) == 0  # a's ingress
        assert count_between(probes, "b", "c", t_cut + 0.1, t_heal) > 10  # the rest talk on
        assert count_between(probes, "c", "b", t_cut + 0.1, t_heal) > 10
        assert errors(probes) == []  # radio loss, not an unplugged cable: no socket error
    finally:
        for p in probes.values():
            p.stop()


def test_partition_groups_and_the_host_side(topo3: Topology, tmp_path: Path) -> None:
    probes = chatters(topo3, tmp_path)
    try:
        wait_until(lambda: meshed(probes), 15, "UDP between all three")
        topo3.partition([["a", "b"], ["c"]], host_group=1)
        t_cut = time.monotonic()
        host_reach = {n: host_can_reach(topo3, n) for n in topo3.members}
        time.sleep(1.0)
        t_heal = time.monotonic()
        topo3.heal()
        wait_until(lambda: meshed(probes, since=t_heal), 15, "UDP after the heal")
        t0 = t_cut + 0.1
        assert count_between(probes, "a", "b", t0, t_heal) > 10
        assert count_between(probes, "b", "a", t0, t_heal) > 10
        for x in ("a", "b"):
            assert count_between(probes, x, "c", t0, t_heal) == 0
            assert count_between(probes, "c", x, t0, t_heal) == 0
        assert host_reach == {"a": False, "b": False, "c": True}
        # The host's path comes back a moment after the members' own (its neighbour entries
        # for the cut members failed during the partition and are re-resolved on demand).
        wait_until(lambda: all(host_can_reach(topo3, n) for n in topo3.members), 10,
                   "the host reaching every member after the heal")
        with pytest.raises(ValueError, match="two groups"):
            topo3.partition([["a"], ["a", "b"]])
        with pytest.raises(ValueError, match="unknown member"):
            topo3.partition([["a"], ["z"]])
    finally:
        for p in probes.values():
            p.stop()


def host_can_reach(topo: Topology, name: str) -> bool:
    """A UDP datagram from the host's bridge address reaches the member's chatter, which
    answers the host too (it sends to every peer, and the host is not one: use a TCP probe)."""
    import socket

    # Every chatter listens on UDP only; a TCP connect to a closed port is refused (RST) when
    # the path is up and times out when it is cut, which is exactly the question.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        try:
            s.connect((topo.address(name), 9))
        except ConnectionRefusedError:
            return True
        except OSError:
            return False
    return True


def test_close_on_exception_and_on_sigterm(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"), Topology(["a", "b"]) as topo:
        proc = topo.popen("a", ["sleep", "60"])  # still inside when the topology goes
        # Once it is inside: before `ip netns exec` has entered, no teardown can see it (on a
        # loaded machine that moment can be late, and the test then raced the teardown).
        wait_until(lambda: proc.pid in topo.pids("a"), 15, "sleep inside namespace a")
        raise RuntimeError("boom")
    assert our_leftovers(topo.run_id) == []
    assert proc.wait(timeout=5) == -signal.SIGKILL

    script = tmp_path / "owner.py"
    script.write_text(textwrap.dedent("""
        import sys, time
        from testbed.netpart import Topology
        with Topology(["a", "b"]) as topo:
            print(topo.run_id, flush=True)
            time.sleep(60)
    """))
    owner = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                             cwd=Path(netpart.__file__).parents[1])
    assert owner.stdout is not None
    run_id = owner.stdout.readline().strip()
    assert len(our_leftovers(run_id)) >= 5
    owner.send_signal(signal.SIGTERM)
    assert owner.wait(timeout=30) == 128 + signal.SIGTERM
    assert our_leftovers(run_id) == []


def test_sweep_removes_a_dead_run_and_spares_a_live_one(tmp_path: Path) -> None:
    script = tmp_path / "crash.py"
    script.write_text(textwrap.dedent("""
        import os, time
        from testbed.netpart import Topology
        topo = Topology(["a", "b"])
        topo.open()
        print(topo.run_id, flush=True)
        time.sleep(60)
    """))
    with Topology(["x"]) as live:
        victim = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                                  text=True, cwd=Path(netpart.__file__).parents[1])
        assert victim.stdout is not None
        dead_id = victim.stdout.readline().strip()
        victim.kill()  # no chance to clean up
        victim.wait()
        assert len(our_leftovers(dead_id)) >= 5
        removed = netpart.sweep_stale()
        assert dead_id in removed and live.run_id not in removed
        assert our_leftovers(dead_id) == []
        assert len(our_leftovers(live.run_id)) >= 3
        assert not (netpart.RECORD_DIR / f"{dead_id}.json").exists()


@pytest.mark.slow
def test_zenoh_blackout_stops_both_ways_and_recovers(tmp_path: Path) -> None:
    """Real zenoh peers (the companion's transport settings, lease 1 s) in two namespaces:
    a 5 s blackout (longer than the lease) stops messages both ways, liveliness says gone;
    after the heal liveliness and fresh messages come back in both directions."""
    result = measure_recovery(tmp_path, blackout_s=5.0, lease_s=1.0, mode="blackout")
    summary = result.summary()
    assert len(result.directions) == 2, summary
    assert summary["rx_during_cut"] == 0, summary
    assert all(d.gone_after_s is not None for d in result.directions), summary
    assert all(d.alive_after_heal_s is not None for d in result.directions), summary
    assert all(d.fresh_after_heal_s is not None for d in result.directions), summary


@pytest.mark.slow
def test_zenoh_partition_keeps_each_side_talking(tmp_path: Path) -> None:
    """Three peers wired one link per pair (connect only to earlier peers, gossip off: the
    wiring docs/reliability.md recommends): p0 alone against p1+p2. The two keep talking, no
    message crosses, *both* sides see liveliness go during the cut, all recover after."""
    result = measure_recovery(tmp_path, blackout_s=5.0, lease_s=1.0, mode="partition", peers=3,
                              connect="lower",
                              overrides={"scouting/gossip/enabled": "false"})
    summary = result.summary()
    assert len(result.directions) == 4, summary  # p0 <-> p1, p0 <-> p2
    assert summary["rx_during_cut"] == 0, summary
    assert summary["same_side_rx_during_cut"] > 20, summary  # p1 <-> p2 across their bridge
    assert all(d.gone_after_s is not None for d in result.directions), summary
    assert all(d.fresh_after_heal_s is not None for d in result.directions), summary


# The companion's side of the link: MAVSDK on the namespace's loopback; it prints a line per
# position report and per mission upload (Home, Current, Next, Home), one upload a second.
MAV_CLIENT = textwrap.dedent("""
    import asyncio, json, sys, time
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.mission_raw import MissionItem

    def out(**kw):
        print(json.dumps({"t": time.monotonic(), **kw}), flush=True)

    async def main(port, sysid):
        async with Mavsdk(Configuration.create_manual(sysid, 191, True)) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
            system = await asyncio.wait_for(mavsdk.first_autopilot(timeout_s=30.0), 35.0)
            mission, telemetry = MissionRawAsync(system), TelemetryAsync(system)
            lat, lon = 377405000, -921402000
            items = [MissionItem(s, 6, 16, int(s == 1), 1, 0.0, 25.0, 0.0, float("nan"),
                                 lat + 3000 * s * (s < 3), lon, 100.0, 0) for s in range(4)]
            while True:
                pos = await telemetry.position()
                out(ev="hb", lat=pos.latitude_deg)
                await asyncio.wait_for(mission.upload_mission(items), 10.0)
                out(ev="upload")
                await asyncio.sleep(1.0)

    asyncio.run(main(int(sys.argv[1]), int(sys.argv[2])))
""")


@pytest.mark.slow
def test_mavlink_loopback_lives_inside_the_namespace_through_a_blackout(
        tmp_path: Path) -> None:
    """Each vehicle's SITL and its MAVSDK client talk over 127.0.0.1 inside the vehicle's
    namespace (the same UDP port in both namespaces), while team traffic crosses the bridge.
    Blacking vehicle a out stops the bridge traffic, not its telemetry or mission uploads."""
    client = tmp_path / "mav_client.py"
    client.write_text(MAV_CLIENT)
    mav_port = 5760
    procs: list[subprocess.Popen[bytes]] = []
    hb: dict[str, Probe] = {}
    with Topology(["a", "b"], host_address=False) as topo:
        chat = chatters(topo, tmp_path)
        try:
            for i, name in enumerate(topo.members, start=1):
                log = (tmp_path / f"sitl-{name}.log").open("wb")
                procs.append(topo.popen(name, [
                    sys.executable, "-m", "sitl.cli", "run", "--instance", str(i),
                    "--out", f"udpout:127.0.0.1:{mav_port}", "--speedup", "1"],
                    stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "MAVLINK20": "1"}))
                log.close()
                hb[name] = Probe(topo.popen(name, [sys.executable, str(client), str(mav_port),
                                                   str(i)], stdout=subprocess.PIPE), name)
            wait_until(lambda: all(sum(e["ev"] == "upload" for e in p.snapshot()) >= 1
                                   for p in hb.values()), 60,
                       "MAVSDK uploads inside both namespaces")
            wait_until(lambda: meshed(chat), 15, "UDP across the bridge")
            topo.blackout(["a"])
            t_cut = time.monotonic()
            time.sleep(3.0)
            t_heal = time.monotonic()
            topo.heal()
            wait_until(lambda: meshed(chat, since=t_heal), 15, "bridge traffic after the heal")
            in_cut = [e["ev"] for e in hb["a"].snapshot() if t_cut < e["t"] < t_heal]
            assert in_cut.count("upload") >= 2 and in_cut.count("hb") >= 2, in_cut
            assert count_between(chat, "a", "b", t_cut + 0.1, t_heal) == 0
            assert count_between(chat, "b", "a", t_cut + 0.1, t_heal) == 0
        finally:
            for p in [*chat.values(), *hb.values()]:
                p.stop()
            for proc in procs:
                proc.terminate()
                proc.wait(timeout=15)
        for name in topo.members:
            text = (tmp_path / f"sitl-{name}.log").read_text()
            assert "Traceback" not in text, text

