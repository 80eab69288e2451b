"""A keyless peer on the team's network (issue 13), with real daemons, real zenoh and the real
`groundstation` processes: it answers commands for vehicles that do not exist (or replays the
answers of ones that do), feeds the ground station ill-typed states, plans and events, declares
hundreds of presence tokens, and sends commands too deep or too large to parse. Nothing it does
may count as an acknowledgement or a team member, crash a ground-station command, grow a
daemon's memory or log without bound, or go unanswered and uncounted.

The rogue is a plain zenoh session (as in test_auth.py). About 60 s in all.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import pytest

from companion.config import ZenohConfig
from companion.network import key, open_client
from companion.security import Guard
from ecops.market import auth
from ecops.market.auth import TeamKey
from tests.integration.test_auth import FIG11, SECRET, gs, key_file, states
from tests.integration.test_companion_daemon import Proc, companion_exe, procs, write_config

pytestmark = pytest.mark.slow

__all__ = ["procs"]

TEAM = "sec"  # test_auth.gs talks to this team


def keyed(config: Path, team_key: Path) -> Path:
    config.write_text(config.read_text().replace("authenticate = false",
                                                 f'key_file = "{team_key}"'))
    return config


def daemon(tmp_path: Path, vid: str, procs: Callable[..., Proc], *, listen: int, mav: int,
           connect: list[int] = (), scenario: Path | None = None, system_id: int = 1,
           team_key: Path | None = None) -> Proc:
    (tmp_path / vid).mkdir()
    cfg = write_config(tmp_path / vid / f"{vid}.toml", vehicle=vid, team=TEAM, mav_port=mav,
                       listen=listen, connect=list(connect), scenario=scenario,
                       system_id=system_id)
    if team_key is not None:
        keyed(cfg, team_key)
    return procs([companion_exe(), "--config", str(cfg)])


def rogue_session(listen: int, *ports: int) -> Any:
    """A keyless peer that dials the daemons and listens, so that gossip (on by default)
    brings a ground station that dials only a daemon to it as well."""
    return open_client(ZenohConfig(listen=(f"tcp/127.0.0.1:{listen}",),
                                   connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports),
                                   lease_s=1.0))


def meet(session: Any, n: int, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while len(list(session.info.peers_zid())) < n:
        assert time.monotonic() < end, "the rogue peer did not meet the team"
        time.sleep(0.1)


def frame_payload(data: bytes) -> bytes:
    """What a signed frame carries (read without the key: what any peer can see)."""
    if not auth.is_sealed(data):
        return data
    fields = msgspec.msgpack.decode(data[len(auth.MAGIC):-auth.TAG_BYTES])
    return bytes(fields[5])


def answers(session: Any, vid: str, payload: bytes, timeout_s: float = 10.0
            ) -> list[dict[str, Any]]:
    """The answers to a raw query, as JSON objects (signed or not)."""
    out = []
    for r in session.get(key(TEAM, "cmd", vid), payload=payload, timeout=timeout_s):
        if r.ok is not None:
            out.append(json.loads(frame_payload(bytes(r.ok.payload.to_bytes()))))
    return out


def test_forged_and_replayed_answers_are_no_acknowledgement(
        tmp_path: Path, free_port: Callable[[], int], procs: Callable[..., Proc]) -> None:
    team_key = key_file(tmp_path / "team.key", SECRET)
    z1 = free_port()
    d1 = daemon(tmp_path, "uav1", procs, listen=z1, mav=free_port(), scenario=FIG11,
                team_key=team_key)
    d1.wait_for("mission_loaded")
    rogue = rogue_session(free_port(), z1)
    try:
        meet(rogue, 1)
        # Genuine answers of uav1, as any peer can get them: a status answer and a refusal.
        status_answer = refusal = None
        end = time.monotonic() + 20
        while status_answer is None or refusal is None:
            assert time.monotonic() < end, "uav1 did not answer the rogue"
            for r in rogue.get(key(TEAM, "cmd", "uav1"), payload=b'{"cmd": "status"}',
                               timeout=2):
                if r.ok is not None:
                    status_answer = bytes(r.ok.payload.to_bytes())
            for r in rogue.get(key(TEAM, "cmd", "uav1"), payload=b'{"cmd": "activate"}',
                               timeout=2):
                if r.ok is not None:
                    refusal = bytes(r.ok.payload.to_bytes())
        assert json.loads(frame_payload(refusal))["ok"] is False
        fake_state = {**json.loads(frame_payload(status_answer))["state"],
                      "vehicle": "uav2", "active": False}
        wrong = Guard(TeamKey(b"0" * 64), "uav2", 10**6)
        cmd_uav2 = key(TEAM, "cmd", "uav2")

        def on_query(q: Any) -> None:
            data = bytes(q.payload.to_bytes()) if q.payload is not None else b"{}"
            cmd = json.loads(frame_payload(data)).get("cmd", "")
            target = str(q.key_expr).rsplit("/", 1)[-1]
            if target in ("uav2", "*"):
                forged = json.dumps({"vehicle": "uav2", "cmd": cmd, "ok": True, "t": 0.0,
                                     "state": fake_state}).encode()
                q.reply(cmd_uav2, status_answer)  # uav1's genuine frame, for uav2
                q.reply(cmd_uav2, wrong.seal(cmd_uav2, forged))  # a wrong key
                q.reply(cmd_uav2, forged)  # unsigned (last: zenoh's default keeps it)
            if target in ("uav1", "*"):
                q.reply(key(TEAM, "cmd", "uav1"), refusal)  # genuine, to another request
            q.drop()

        queryable = rogue.declare_queryable(key(TEAM, "cmd", "*"), on_query)
        time.sleep(1.0)
        # uav2 does not exist: no acknowledgement, nothing activated, and it is said why.
        p = gs(z1, "activate", "--scenario", str(FIG11), key_path=team_key)
        assert p.returncode == 1, (p.stdout, p.stderr)
        assert "acknowledged" not in p.stdout
        assert "uav2" in p.stderr and "refused" in p.stderr, p.stderr
        assert "Traceback" not in p.stderr
        # Only the rogue answers for uav2: it is silent, not present.
        p = gs(z1, "status", "--json", "--vehicles", "uav1,uav2", key_path=team_key)
        assert p.returncode == 1 and "no answer from uav2" in p.stderr, p.stderr
        doc = json.loads(p.stdout)
        assert set(doc["vehicles"]) == {"uav1"} and doc["missing"] == ["uav2"], doc
        assert doc["vehicles"]["uav1"]["active"] is False
        refused = doc["groundstation"]["rejected"]["by_reason"]
        for reason in ("unsigned", "bad_signature", "wrong_channel", "replay"):
            assert refused.get(reason, 0) >= 1, (reason, refused)
        table = gs(z1, "status", "--vehicles", "uav1,uav2", key_path=team_key)
        assert "ground station refused" in table.stdout, table.stdout
        # uav1's genuine acknowledgement is found among the rogue's replays of its refusal.
        p = gs(z1, "activate", "--vehicles", "uav1", key_path=team_key)
        assert p.returncode == 0, p.stderr
        assert "uav1 acknowledged" in p.stdout
        queryable.undeclare()
    finally:
        rogue.close()
    assert d1.stop() == 0


def test_ill_typed_payloads_do_not_crash_status_or_watch(
        tmp_path: Path, free_port: Callable[[], int], procs: Callable[..., Proc]) -> None:
    z1 = free_port()
    d1 = daemon(tmp_path, "uav1", procs, listen=z1, mav=free_port())
    d1.wait_for("zenoh peer")
    rogue = rogue_session(free_port(), z1)
    try:
        meet(rogue, 1)
        bad_state = {"vehicle": "uav9", "mission": None, "active": False, "link": "up",
                     "current_waypoint": "x", "tasks": []}

        def on_query(q: Any) -> None:
            cmd = key(TEAM, "cmd", "uav9")
            q.reply(cmd, b'{"vehicle": "uav9", "ok": true, "state": ' + b"[" * 200_000)
            q.reply(cmd, json.dumps({"vehicle": "uav9", "cmd": "status", "ok": True,
                                     "state": bad_state}).encode())  # (last: kept by zenoh)
            q.drop()

        queryable = rogue.declare_queryable(key(TEAM, "cmd", "uav9"), on_query)
        time.sleep(1.0)
        p = gs(z1, "status", "--json")
        assert "Traceback" not in p.stderr, p.stderr
        assert p.returncode == 0, p.stderr
        doc = json.loads(p.stdout)
        assert set(doc["vehicles"]) == {"uav1"}
        assert doc["groundstation"]["rejected"]["by_reason"]["malformed"] >= 2
        p = gs(z1, "status")
        assert "Traceback" not in p.stderr, p.stderr
        assert p.returncode == 0 and "uav9" not in p.stdout, p.stdout

        # watch: the rogue puts ill-typed states, plans and events for uav1 all along
        stop = time.monotonic() + 6.0
        import threading

        def flood() -> None:
            while time.monotonic() < stop:
                rogue.put(key(TEAM, "state", "uav1"),
                          json.dumps({**bad_state, "vehicle": "uav1"}).encode())
                rogue.put(key(TEAM, "plan", "uav1"),
                          json.dumps({"vehicle": "uav1", "waypoints": "zz"}).encode())
                rogue.put(key(TEAM, "events", "uav1"), b'{"kind": "visited", "target": '
                          + b"[" * 100_000)
                rogue.put(key(TEAM, "state", "ghost"), json.dumps(bad_state).encode())
                time.sleep(0.1)

        t = threading.Thread(target=flood, daemon=True)
        t.start()
        pic = tmp_path / "map.png"
        p = gs(z1, "watch", "--scenario", str(FIG11), "--map", str(pic), "--duration", "3",
               "--interval", "0.5", "--map-every", "1")
        t.join()
        assert "Traceback" not in p.stderr, p.stderr
        assert p.returncode == 0, p.stderr
        assert "uav1" in p.stdout and "ghost" not in p.stdout
        assert re.search(r"refused \d+", p.stdout), p.stdout
        queryable.undeclare()
    finally:
        rogue.close()
    assert d1.stop() == 0


GHOSTS = 300
LOG_LINES = 50  # of a daemon, about the ghosts, in all (before the fix: two per ghost)


def test_strangers_presence_tokens_are_no_members(
        tmp_path: Path, free_port: Callable[[], int], procs: Callable[..., Proc]) -> None:
    team_key = key_file(tmp_path / "team.key", SECRET)
    z1, z2 = free_port(), free_port()
    rogue = rogue_session(free_port(), z1, z2)
    try:
        tokens = [rogue.liveliness().declare_token(key(TEAM, "presence", f"ghost{i:03d}"))
                  for i in range(GHOSTS)]
        d1 = daemon(tmp_path, "uav1", procs, listen=z1, mav=free_port(), scenario=FIG11,
                    team_key=team_key)
        d2 = daemon(tmp_path, "uav2", procs, listen=z2, mav=free_port(), connect=[z1],
                    system_id=2, team_key=team_key)  # no mission yet
        d1.wait_for("peer peer=uav2 alive=True")
        meet(rogue, 2)
        time.sleep(2.0)  # every token has reached both daemons
        doc = states(z1, key_path=team_key)
        v = doc["vehicles"]
        assert set(v) == {"uav1", "uav2"} and doc["missing"] == [], doc["missing"]
        # The mission's roster are uav1's only peers; the strangers are counted, not logged.
        assert v["uav1"]["peers"] == ["uav2"], len(v["uav1"]["peers"])
        assert v["uav1"]["rejected"]["by_channel"]["presence"] >= GHOSTS
        # Before a mission the set is bounded, and so is the log.
        assert len(v["uav2"]["peers"]) <= 64, len(v["uav2"]["peers"])
        # (At most 20 `peer` lines per 10 s, and the ignored tokens at powers of two.)
        for d in (d1, d2):
            lines = [x for x in d.lines if "ghost" in x]
            assert len(lines) <= LOG_LINES, (len(lines), lines[-5:])

        p = gs(z1, "status", key_path=team_key)
        assert p.returncode == 0, p.stderr
        assert "ghost" not in p.stdout and "no answer" not in p.stdout
        p = gs(z1, "mission", "load", str(FIG11), key_path=team_key)
        assert p.returncode == 0, p.stderr
        end = time.monotonic() + 20
        while states(z1, key_path=team_key)["vehicles"]["uav2"]["peers"] != ["uav1"]:
            assert time.monotonic() < end, "uav2 did not find uav1 among the strangers"
            time.sleep(0.5)
        p = gs(z1, "activate", key_path=team_key)
        assert p.returncode == 0, p.stderr
        assert "uav1, uav2 acknowledged" in p.stdout
        for t in tokens:
            t.undeclare()
        time.sleep(2.0)
    finally:
        rogue.close()
    for d in (d1, d2):
        lines = [x for x in d.lines if "ghost" in x]
        assert len(lines) <= LOG_LINES, (len(lines), lines[-5:])
        assert d.stop() == 0


def test_commands_are_sized_then_verified_then_parsed(
        tmp_path: Path, free_port: Callable[[], int], procs: Callable[..., Proc]) -> None:
    team_key = key_file(tmp_path / "team.key", SECRET)
    z1 = free_port()
    d1 = daemon(tmp_path, "uav1", procs, listen=z1, mav=free_port(), team_key=team_key)
    d1.wait_for("zenoh peer")
    rogue = rogue_session(free_port(), z1)
    try:
        meet(rogue, 1)
        end = time.monotonic() + 20
        while not answers(rogue, "uav1", b'{"cmd": "ping"}', 2.0):
            assert time.monotonic() < end, "uav1 does not answer"
        before = states(z1)["vehicles"]["uav1"]["rejected"]
        # A stranger's 200,000-deep list: refused by its size, answered.
        [a] = answers(rogue, "uav1", b"[" * 200_000)
        assert a["ok"] is False and "oversized" in a["error"], a
        # 60,000 deep (within the size limit): refused unsigned, never parsed.
        [a] = answers(rogue, "uav1", b"[" * 60_000)
        assert a["ok"] is False and "unsigned" in a["error"], a
        # 50 MB of well-formed status request: refused by its size, not parsed and answered.
        big = b'{"cmd": "status", "pad": "' + b"x" * (50 * 1024 * 1024) + b'"}'
        [a] = answers(rogue, "uav1", big, 30.0)
        assert a["ok"] is False and "oversized" in a["error"], a
        # A member's (signed) deep payload passes the signature and is refused by the parser.
        member = Guard(TeamKey(SECRET.encode()), "gs-test", 1)
        ch = key(TEAM, "cmd", "uav1")
        [a] = answers(rogue, "uav1", member.seal(ch, b"[" * 60_000))
        assert a["ok"] is False and "bad command" in a["error"], a
        after = states(z1)["vehicles"]["uav1"]["rejected"]
        grown = {r: after["by_reason"].get(r, 0) - before["by_reason"].get(r, 0)
                 for r in ("unsigned", "oversized", "malformed")}
        assert grown == {"unsigned": 1, "oversized": 2, "malformed": 1}, (before, after)
        assert after["by_channel"]["cmd"] - before["by_channel"].get("cmd", 0) == 4
    finally:
        rogue.close()
    out = d1.output()
    assert "RecursionError" not in out and "Traceback" not in out
    assert d1.stop() == 0
