"""Authentication with real processes (issue 8): two `ecops-companion` daemons sharing a team
key, real zenoh; strangers — `groundstation` without the key or with a wrong one, and a raw zenoh
peer publishing forged market messages — cannot load a mission, activate, inject a target, bid
or become coordinator. Each refusal is logged by the vehicle and counted in its state
(`groundstation status`), and nothing about the team changes. A member's garbage (the codec
fuzz corpus, signed) passes the signature, is refused by the codec and counted by reason,
and changes nothing either; a forged claim signed with the team key *does* change the term (so
the checks can fail). No autopilot: about 40 s.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from companion.config import ZenohConfig
from companion.network import key, open_client, query
from companion.security import Guard
from ecops.market.auth import TeamKey
from ecops.market.codec import encode
from ecops.market.messages import (
    OPERATOR,
    PROTOCOL_VERSION,
    Activate,
    AddTarget,
    AuctionBid,
    CoordinatorClaim,
    LoadMission,
    Member,
    Message,
    TaskSpec,
)
from tests.integration.test_companion_daemon import (
    SCENARIOS,
    Proc,
    companion_exe,
    procs,
    write_config,
)
from tests.unit.test_fuzz_codec import NEVER_VALID, corpus

pytestmark = pytest.mark.slow

__all__ = ["procs"]

TEAM = "sec"
FIG11 = SCENARIOS / "paper-fig11.toml"
SECRET = "5eb1e7a1d0c0ffee" * 4  # never to appear in any log


def key_file(path: Path, text: str) -> Path:
    path.write_text(text + "\n")
    path.chmod(0o600)
    return path


def gs(port: int, *args: str, key_path: Path | None = None) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "groundstation.cli", *args, "--team", TEAM,
           "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "3", "--lease-s", "1"]
    if key_path is not None:
        cmd += ["--key-file", str(key_path)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin"})


def states(port: int, key_path: Path | None = None) -> dict[str, Any]:
    p = gs(port, "status", "--json", key_path=key_path)
    assert p.returncode == 0, p.stderr
    doc: dict[str, Any] = json.loads(p.stdout)
    return doc


def settled(doc: dict[str, Any]) -> dict[str, tuple[Any, ...]]:
    """What a stranger must not move: mission, activation, coordinator, term, and the tasks
    being the mission's (which vehicle holds which may change: the market trades)."""
    return {v: (s["mission"], s["active"], s["coordinator"], s["epoch"],
                set(s["tasks"]) <= {"t1", "t2", "t3"}) for v, s in doc["vehicles"].items()}


def forged(mission_name: str) -> list[Message]:
    h = {"version": PROTOCOL_VERSION, "round": 0}
    evil = TaskSpec(id="evil", lat=37.74, lon=-92.14, north_m=100.0, east_m=100.0,
                    reward=1e6)
    op = {**h, "sender": OPERATOR, "epoch": 0, "phase": "operator"}
    return [
        LoadMission(**op, name="hijack", tasks=(evil,), request=1),  # type: ignore[arg-type]
        Activate(**op, request=2),  # type: ignore[arg-type]
        AddTarget(**op, task=evil, request=3),  # type: ignore[arg-type]
        AuctionBid(**h, sender="uav2", epoch=1, phase="alloc",  # type: ignore[arg-type]
                   task_id="t1", price=1e6),
        # uav2 claims a term far above the current one (1001 belongs to roster index 1)
        CoordinatorClaim(**h, sender="uav2", epoch=1001, phase="sync",  # type: ignore[arg-type]
                         members=(Member(id="uav1", incarnation=99),
                                  Member(id="uav2", incarnation=99)),
                         incarnation=99, deadline_s=1e9),
    ]


def test_strangers_are_refused_logged_and_counted(tmp_path: Path, free_port: Callable[[], int],
                                                  procs: Callable[..., Proc]) -> None:
    team_key = key_file(tmp_path / "team.key", SECRET)
    wrong_key = key_file(tmp_path / "wrong.key", "0" * 64)

    # A daemon without its key does not start (exit 78, naming the key setting).
    z1, z2 = free_port(), free_port()
    for vid in ("uav1", "uav2"):
        (tmp_path / vid).mkdir()  # a state directory each
    c1 = write_config(tmp_path / "uav1" / "uav1.toml", vehicle="uav1", team=TEAM,
                      mav_port=free_port(), listen=z1)
    text = c1.read_text()
    c1.write_text(text.replace("authenticate = false", 'key_file = "gone.key"'))
    p = subprocess.run([companion_exe(), "--config", str(c1)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 78 and "security.key_file" in p.stderr and "gone.key" in p.stderr
    c1.write_text(text.replace("authenticate = false", ""))  # no key given at all
    p = subprocess.run([companion_exe(), "--config", str(c1)], capture_output=True, text=True,
                       timeout=60, env={"PATH": "/usr/bin:/bin"})
    assert p.returncode == 78 and "no team key" in p.stderr, p.stderr

    c1.write_text(text.replace("authenticate = false", f'key_file = "{team_key}"'))
    c2 = write_config(tmp_path / "uav2" / "uav2.toml", vehicle="uav2", team=TEAM,
                      mav_port=free_port(), listen=z2, connect=[z1], system_id=2)
    c2.write_text(c2.read_text().replace("authenticate = false", f'key_file = "{team_key}"'))
    d1 = procs([companion_exe(), "--config", str(c1)])
    d2 = procs([companion_exe(), "--config", str(c2)])
    for d, other in ((d1, "uav2"), (d2, "uav1")):
        d.wait_for("team key loaded")
        d.wait_for(f"peer peer={other} alive=True")

    # Ground station without the key: every change refused, by every vehicle.
    p = gs(z1, "mission", "load", str(FIG11))
    assert p.returncode == 1, p.stderr
    assert "uav1 refused" in p.stderr and "uav2 refused" in p.stderr, p.stderr
    assert "unsigned" in p.stderr, p.stderr
    # With a wrong key it cannot verify a single answer (the vehicles sign theirs), so it
    # sends nothing, and says so.
    p = gs(z1, "mission", "load", str(FIG11), key_path=wrong_key)
    assert p.returncode == 1, p.stderr
    assert "uav1" in p.stderr and "uav2" in p.stderr and "bad_signature" in p.stderr, p.stderr
    assert "is --key-file the team's key" in p.stderr, p.stderr
    doc = states(z1)  # reading the state needs no key: it is published in the clear anyway
    assert all(s["mission"] is None for s in doc["vehicles"].values()), doc
    d1.wait_for("refused cmd message from cmd: unsigned")
    client = open_client(ZenohConfig(connect=(f"tcp/127.0.0.1:{z2}",), lease_s=1.0))
    try:  # a command signed with a wrong key, sent anyway
        query(client, TEAM, "*", {"cmd": "mission_load", "scenario": FIG11.read_text()},
              guard=Guard(TeamKey(b"0" * 64), "gs-wrong", 1), timeout_s=3.0)
    finally:
        client.close()
    d2.wait_for("refused cmd message from cmd: bad_signature")

    # With the key the mission loads; then the team elects a coordinator and allocates.
    p = gs(z1, "mission", "load", str(FIG11), key_path=team_key)
    assert p.returncode == 0, p.stderr
    end = time.monotonic() + 60
    while True:
        doc = states(z1)
        v = doc["vehicles"]
        if (len(v) == 2 and all(s["mission"] == "paper-fig11" for s in v.values())
                and len({s["coordinator"] for s in v.values()}) == 1
                and v["uav1"]["coordinator"] is not None
                and sorted(t for s in v.values() for t in s["tasks"]) == ["t1", "t2", "t3"]):
            break
        assert time.monotonic() < end, doc
        time.sleep(0.5)
    before = settled(doc)
    counted = {vid: s["rejected"]["total"] for vid, s in v.items()}

    for args, k in ((("activate",), None), (("activate",), wrong_key),
                    (("target", "add", "--id", "evil", "--lat", "37.74", "--lon", "-92.14"),
                     wrong_key)):
        p = gs(z1, *args, key_path=k)
        assert p.returncode == 1 and "refused" in p.stderr, p.stderr

    # A raw zenoh peer: forged operator commands, a bid and a coordinator claim on the market,
    # unsigned, signed with a wrong key, and a genuine frame of uav1's replayed.
    rogue = open_client(ZenohConfig(connect=(f"tcp/127.0.0.1:{z1}", f"tcp/127.0.0.1:{z2}"),
                                    lease_s=1.0))
    heard: list[bytes] = []
    sub = rogue.declare_subscriber(key(TEAM, "market", "uav1"),
                                   lambda s: heard.append(bytes(s.payload.to_bytes())))
    try:
        end = time.monotonic() + 30
        while len(list(rogue.info.peers_zid())) < 2 or len(heard) < 5:  # meet both daemons
            assert time.monotonic() < end, "the rogue peer did not meet the team"
            time.sleep(0.1)
        stranger = Guard(TeamKey(b"0" * 64), "uav2", 10**6)
        for msg in forged("hijack"):
            for where in ("uav2", "rogue"):
                ch = key(TEAM, "market", where)
                rogue.put(ch, encode(msg))
                rogue.put(ch, stranger.seal(ch, encode(msg)))
        rogue.put(key(TEAM, "mission"), json.dumps({"scenario": FIG11.read_text()}).encode())
        assert heard, "no market frame of uav1 heard"
        for frame in heard[:3]:
            rogue.put(key(TEAM, "market", "uav1"), frame)  # replayed to uav2
        time.sleep(3.0)  # > 2 heartbeats and a phase limit (10 s sim at speed-up 10)
        doc = states(z1)
        assert settled(doc) == before, (before, doc)
        d1.wait_for("refused market message from market/uav2: unsigned")
        d1.wait_for("refused market message from market/uav2: bad_signature")
        for d in (d1, d2):
            d.wait_for("refused market message from market/rogue: unsigned")
            d.wait_for("refused market message from market/rogue: bad_signature")
            d.wait_for("refused mission message from mission: unsigned")
        d2.wait_for("refused market message from market/uav1: replay")
        for vid, s in doc["vehicles"].items():
            r = s["rejected"]
            # uav2 does not hear what is put on its own key: 10 frames on market/rogue; uav1
            # hears 20; each hears the mission put; uav2 the 3 replays.
            market = 20 if vid == "uav1" else 13
            assert r["total"] - counted[vid] >= market + 1, (vid, r)
            assert r["by_reason"]["unsigned"] >= 6 and r["by_reason"]["bad_signature"] >= 5
        assert doc["vehicles"]["uav2"]["rejected"]["by_reason"]["replay"] >= 3
        assert doc["rejected"] == {vid: s["rejected"]["total"]
                                   for vid, s in doc["vehicles"].items()}
        table = gs(z1, "status").stdout
        assert "rejected" in table and "bad_signature" in table, table

        # A member's garbage (the codec fuzz corpus, signed with the team key): past the
        # signature, refused by the codec, counted by reason, and still nothing changes.
        member = Guard(TeamKey(SECRET.encode()), "uav9", 1)
        junk = [p for i, (kind, p) in enumerate(corpus()) if kind in NEVER_VALID and i % 40 == 0]
        assert len(junk) > 50
        ch = key(TEAM, "market", "uav9")
        market_before = doc["vehicles"]["uav1"]["rejected"]["by_channel"]["market"]
        for payload in junk:
            rogue.put(ch, member.seal(ch, payload))
        end = time.monotonic() + 30
        while True:
            doc = states(z1)
            r = doc["vehicles"]["uav1"]["rejected"]
            if r["by_channel"]["market"] >= market_before + len(junk) or time.monotonic() > end:
                break
            time.sleep(0.5)
        assert r["by_channel"]["market"] == market_before + len(junk), r
        assert {"malformed", "wrong_version"} <= set(r["by_reason"]), r
        assert settled(doc) == before, (before, doc)

        # Control: the same claim signed with the team key moves uav1 to term 1001 — the
        # refusals above are the authentication's doing, not the market ignoring the messages.
        # (shadows the real uav2: above its incarnation, which counts from the wall clock)
        member = Guard(TeamKey(SECRET.encode()), "uav2", 2**52)
        claim = forged("hijack")[-1]
        ch = key(TEAM, "market", "uav2")
        rogue.put(ch, member.seal(ch, encode(claim)))
        d1.wait_for("epoch=1001", 20.0)
    finally:
        sub.undeclare()
        rogue.close()

    # The control shadowed uav2 (its signed frames now count as replays to uav1), so the team
    # cannot form again: `activate` says so and changes nothing; with --force the operator with
    # the key still commands the team.
    p = gs(z1, "activate", "--ready-timeout-s", "5", key_path=team_key)
    assert p.returncode == 1 and "team not formed" in p.stderr and "uav2" in p.stderr, p.stderr
    assert not any(s["active"] for s in states(z1)["vehicles"].values())
    p = gs(z1, "activate", "--ready-timeout-s", "0", "--force", key_path=team_key)
    assert p.returncode == 0, p.stderr
    assert all(s["active"] for s in states(z1)["vehicles"].values())
    for d in (d1, d2):
        assert d.stop() == 0
        assert SECRET not in d.output()
        assert "target=evil" not in d.output() and "hijack" not in d.output()
