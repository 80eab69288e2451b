"""Message authentication (ecops.market.auth, companion.security): a frame verifies only with
the team key, on the channel and from the sender it was signed for, once; keys load from files
and systemd credentials with one-line errors that never show the key."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import ConfigError, SecurityConfig, parse_config
from companion.security import Guard, KeyFileError, load_team_key, read_key, wall_ms
from ecops.market import auth
from ecops.market.auth import AuthError, ReplayGuard, TeamKey, open_frame, seal, unseal

KEY = TeamKey(b"k" * 32)
OTHER = TeamKey(b"x" * 32)
CH = "ecops/t/market/uav1"


def frame(counter: int = 1, *, key: TeamKey = KEY, channel: str = CH, sender: str = "uav1",
          incarnation: int = 1, payload: bytes = b"hello", t_ms: int = 0) -> bytes:
    return seal(key, channel, sender, incarnation, counter, t_ms, payload)


def reason(fn: object, *args: object, **kw: object) -> str:
    with pytest.raises(AuthError) as exc:
        fn(*args, **kw)  # type: ignore[operator]
    return exc.value.reason


def test_round_trip_and_every_refusal_has_its_reason() -> None:
    g = ReplayGuard()
    chans = frozenset({CH})
    f = open_frame(KEY, g, frame(), channels=chans, sender="uav1")
    assert (f.sender, f.incarnation, f.counter, f.payload) == ("uav1", 1, 1, b"hello")
    assert reason(open_frame, KEY, g, frame(), channels=chans) == auth.REPLAY
    assert reason(unseal, KEY, b"\x93\x01\xa4junk") == auth.UNSIGNED
    assert reason(unseal, KEY, frame(key=OTHER)) == auth.BAD_SIGNATURE
    tampered = bytearray(frame(2))
    tampered[10] ^= 1
    assert reason(unseal, KEY, bytes(tampered)) == auth.BAD_SIGNATURE
    assert reason(unseal, KEY, frame(2)[:-1]) == auth.BAD_SIGNATURE
    assert reason(unseal, KEY, auth.MAGIC) == auth.BAD_SIGNATURE
    assert reason(open_frame, KEY, g, frame(3, channel="ecops/t/cmd/uav2"),
                  channels=chans) == auth.WRONG_CHANNEL
    assert reason(open_frame, KEY, g, frame(4), channels=chans,
                  sender="uav2") == auth.WRONG_SENDER
    assert reason(open_frame, KEY, g, frame(5, t_ms=0), channels=chans, now_ms=61_000,
                  max_age_ms=60_000) == auth.STALE
    assert reason(unseal, KEY, b"\x00" * (auth.MAX_FRAME_BYTES + 1)) == auth.OVERSIZED
    # refused frames used no replay slot: counters 3, 4 and 5 are still fresh
    for c in (3, 4, 5):
        assert open_frame(KEY, g, frame(c), channels=chans).counter == c


def test_replay_window() -> None:
    g = ReplayGuard()
    assert g.check("a", 1, 10)
    assert not g.check("a", 1, 10)
    assert g.check("a", 1, 8)  # a little out of order: fine, once
    assert not g.check("a", 1, 8)
    assert g.check("a", 1, 10 + auth.WINDOW)
    assert not g.check("a", 1, 10)  # fell out of the window
    assert not g.check("a", 0, 10_000)  # a former life
    assert g.check("a", 2, 1)  # a restart: a new incarnation starts its counter again
    assert not g.check("a", 1, 10_000)
    assert g.check("b", 0, 1)  # senders are independent


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 300), min_size=1, max_size=200))
def test_no_counter_is_ever_accepted_twice(counters: list[int]) -> None:
    g = ReplayGuard()
    accepted = [c for c in counters if g.check("s", 1, c)]
    assert len(accepted) == len(set(accepted))
    assert max(counters) in accepted


def test_the_oldest_sender_is_forgotten_first() -> None:
    g = ReplayGuard(max_senders=3)
    for s in "abc":
        assert g.check(s, 1, 1)
    assert g.check("a", 1, 2)  # a heard again: b is now the oldest
    assert g.check("d", 1, 1)
    assert g.check("b", 1, 1)  # forgotten, so fresh again (hence the age bound on commands)
    assert not g.check("a", 1, 2)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_verify(data: bytes) -> None:
    with pytest.raises(AuthError):
        unseal(KEY, auth.MAGIC + data)
    with pytest.raises(AuthError):
        unseal(KEY, data)


def test_key_never_shows() -> None:
    secret = b"0123456789abcdef" * 4
    k = TeamKey(secret)
    assert secret.decode() not in repr(k) and len(k.fingerprint) == 12
    with pytest.raises(ValueError, match="at least 32"):
        TeamKey(b"short")


def write_key(path: Path, text: str, mode: int = 0o600) -> Path:
    path.write_text(text)
    path.chmod(mode)
    return path


def test_key_files(tmp_path: Path) -> None:
    good = write_key(tmp_path / "team.key", "a" * 64 + "\n")
    assert read_key(good).fingerprint == TeamKey(b"a" * 64).fingerprint  # newline stripped
    cases = {
        write_key(tmp_path / "short.key", "tooshort\n"): "at least 32",
        write_key(tmp_path / "open.key", "a" * 64, 0o644): "readable by others",
        tmp_path / "none.key": "no such key file",
        tmp_path: "not a regular file",
    }
    for path, needle in cases.items():
        with pytest.raises(KeyFileError, match=needle) as exc:
            read_key(path)
        assert "\n" not in str(exc.value) and "tooshort" not in str(exc.value)
    if os.geteuid() != 0:  # root reads anything
        unreadable = write_key(tmp_path / "locked.key", "a" * 64, 0o000)
        with pytest.raises(KeyFileError, match="cannot read"):
            read_key(unreadable)


BASE = """[vehicle]\nid = "uav1"\nteam = "t"\n[mavlink]\nurl = "udpin://127.0.0.1:1"
system_id = 1\n"""


def test_config_security_section(tmp_path: Path) -> None:
    cfg = parse_config(BASE, "u.toml", base_dir=tmp_path, env={})
    assert cfg.security == SecurityConfig()  # authenticate by default, from the credential
    with pytest.raises(ConfigError, match=r"^u\.toml: security: no team key: .*"
                       r"authenticate = false"):
        load_team_key(cfg.security, "u.toml", env={})
    cred = tmp_path / "creds"
    cred.mkdir()
    write_key(cred / "ecops-team-key", "c" * 40)
    k = load_team_key(cfg.security, "u.toml", env={"CREDENTIALS_DIRECTORY": str(cred)})
    assert k is not None and k.fingerprint == TeamKey(b"c" * 40).fingerprint

    write_key(tmp_path / "team.key", "short")
    cfg = parse_config(BASE + '[security]\nkey_file = "team.key"\n', "u.toml",
                       base_dir=tmp_path, env={})
    assert cfg.security.key_file == tmp_path / "team.key"
    with pytest.raises(ConfigError, match=r"^u\.toml: security\.key_file = '.*team\.key': "
                       r".*at least 32"):
        load_team_key(cfg.security, "u.toml", env={})

    cfg = parse_config(BASE + "[security]\nauthenticate = false\n", "u.toml", env={})
    assert load_team_key(cfg.security, "u.toml", env={}) is None
    assert cfg.security.market_max_age_s == 300.0
    cfg = parse_config(BASE + "[security]\nmarket_max_age_s = 0\n", "u.toml", env={})
    assert cfg.security.market_max_age_s == 0.0  # not bounded
    for bad, needle in (("authenticate = 1", "security.authenticate = 1"),
                        ('key_credential = "../x"', "security.key_credential"),
                        ('key_file = ""', "security.key_file"),
                        ("command_max_age_s = 0", "security.command_max_age_s"),
                        ("market_max_age_s = -1", "security.market_max_age_s"),
                        ("keyfile = 'x'", "security.keyfile: unknown key")):
        with pytest.raises(ConfigError, match=needle):
            parse_config(BASE + f"[security]\n{bad}\n", "u.toml", env={})


def test_zenoh_keys() -> None:
    from companion.network import zenoh_config

    text = BASE + "[zenoh]\ngossip = false\nopen_timeout_ms = 1000\nconnect_retry_ms = 250\n"
    cfg = parse_config(text, "u.toml", env={})
    assert (cfg.zenoh.gossip, cfg.zenoh.open_timeout_ms, cfg.zenoh.connect_retry_ms) == (
        False, 1000, 250)
    conf = str(zenoh_config(cfg.zenoh))
    assert "open_timeout" in conf
    default = parse_config(BASE, "u.toml", env={}).zenoh
    assert (default.gossip, default.open_timeout_ms, default.connect_retry_ms) == (
        True, None, None)
    for bad in ("gossip = 0", "open_timeout_ms = 5", "connect_retry_ms = 1.5"):
        with pytest.raises(ConfigError, match=f"zenoh.{bad.split()[0]}"):
            parse_config(BASE + f"[zenoh]\n{bad}\n", "u.toml", env={})


def test_guard_counts_and_signs() -> None:
    gs = Guard(KEY, "gs-1", 5)
    rx = Guard(KEY, "uav1", 1)
    chans = frozenset({"ecops/t/cmd/uav1"})
    sealed = gs.seal("ecops/t/cmd/uav1", b'{"cmd":"activate"}')
    assert rx.verify("cmd", sealed, channels=chans, operator=True) == b'{"cmd":"activate"}'
    assert rx.verify("cmd", sealed, channels=chans, operator=True) is None  # replayed
    assert rx.verify("cmd", b'{"cmd":"activate"}', channels=chans) is None
    old = auth.seal(KEY, "ecops/t/cmd/uav1", "gs-2", 1, 1, wall_ms() - 120_000, b"{}")
    assert rx.check("cmd", old, channels=chans, operator=True) == (None, auth.STALE)
    assert rx.counts() == {"total": 3, "by_reason": {"replay": 1, "stale": 1, "unsigned": 1},
                           "by_channel": {"cmd": 3}}
    plain = Guard(None, "uav1", 1)
    assert plain.seal("x", b"p") == b"p"
    assert plain.verify("market", b"p", channels=frozenset()) == b"p"
    assert plain.verify("market", sealed, channels=frozenset()) is None
    assert plain.counts()["by_reason"] == {"signed": 1}


def test_the_unit_passes_the_key_as_a_credential() -> None:
    from companion.security import KEY_CREDENTIAL

    unit = (Path(__file__).resolve().parents[2] / "systemd" / "ecops-companion@.service")
    lines = unit.read_text().splitlines()
    assert f"LoadCredential={KEY_CREDENTIAL}:/etc/ecops/team.key" in lines
    assert "RestartPreventExitStatus=243" in lines  # a missing key is not retried forever


def test_fly_gives_every_process_the_run_key_and_the_recommended_zenoh_keys(
        tmp_path: Path) -> None:
    from companion.config import load_config
    from testbed.fly import Fly, FlyOptions

    root = Path(__file__).resolve().parents[2]
    src = root / "scenarios" / "paper-fig11.toml"
    text = src.read_text()
    mission = parse_scenario_text(text, str(src))
    f = Fly(mission, text, tmp_path / "run", FlyOptions(team="t1"))
    f.prepare()
    assert f.key_path.stat().st_mode & 0o777 == 0o600
    fp = read_key(f.key_path).fingerprint
    for i, v in enumerate(f.vehicles.values()):
        cfg = load_config(v.config)
        assert cfg.security.authenticate and cfg.security.key_file == f.key_path
        key = load_team_key(cfg.security, str(v.config), env={})
        assert key is not None and key.fingerprint == fp
        z = cfg.zenoh
        assert (z.gossip, z.open_timeout_ms, z.connect_retry_ms) == (False, 1000, 250)
        assert len(z.connect) == i  # only the vehicles before it: one link per pair
    again = Fly(mission, text, tmp_path / "run2", FlyOptions(team="t1"))
    again.prepare()
    assert read_key(again.key_path).fingerprint != fp  # a fresh key per run
    plain = Fly(mission, text, tmp_path / "run3", FlyOptions(team="t1", authenticate=False))
    plain.prepare()
    assert not plain.key_path.exists()
    for v in plain.vehicles.values():
        assert load_config(v.config).security.authenticate is False


def parse_scenario_text(text: str, source: str) -> object:
    from ecops.scenario import parse_scenario

    return parse_scenario(text, source)


def test_zenoh_tls_keys(tmp_path: Path) -> None:
    for name in ("ca.pem", "me.pem", "me.key"):
        (tmp_path / name).write_text("x")
    tls = ('tls_root_ca = "ca.pem"\ntls_certificate = "me.pem"\ntls_private_key = "me.key"\n'
           'listen = ["tls/0.0.0.0:7447"]\n')
    cfg = parse_config(BASE + "[zenoh]\n" + tls, "u.toml", base_dir=tmp_path, env={})
    assert cfg.zenoh.tls_root_ca == tmp_path / "ca.pem"
    for text, needle in (
            (tls.replace('tls_private_key = "me.key"\n', ""), "zenoh.tls_private_key: required"),
            (tls.replace("me.key", "gone.key"), "zenoh.tls_private_key = 'gone.key': no such"),
            (tls.replace("tls/0.0.0.0", "tcp/0.0.0.0"), "every endpoint must be tls/")):
        with pytest.raises(ConfigError, match=needle):
            parse_config(BASE + "[zenoh]\n" + text, "u.toml", base_dir=tmp_path, env={})


# --- replays across a restart (issue 13) -----------------------------------------------------

MCH = "ecops/t/market/uav2"
T0_MS = 1_750_000_000_000


def clocked(key: TeamKey | None, sender: str, incarnation: int, clock: list[int],
            skew_ms: int = 0, **kw: float) -> Guard:
    return Guard(key, sender, incarnation, clock_ms=lambda: clock[0] + skew_ms, **kw)


def test_a_restarted_receiver_refuses_what_its_former_life_heard(tmp_path: Path) -> None:
    from companion.security import parse_replay, replay_json
    from companion.state import StateDir

    clock = [T0_MS]
    chans = frozenset({MCH})
    rx = clocked(KEY, "uav1", 1, clock)
    tx = clocked(KEY, "uav2", 7, clock, skew_ms=40_000)  # its clock 40 s ahead: no matter
    heard = [tx.seal(MCH, b"m%d" % i) for i in range(3)]
    older = clocked(KEY, "uav2", 6, clock, skew_ms=40_000).seal(MCH, b"a former life")
    assert rx.verify("market", older, channels=chans, sender="uav2") == b"a former life"
    for f in heard[:2]:
        assert rx.verify("market", f, channels=chans, sender="uav2") is not None
    sd = StateDir(tmp_path)
    sd.save_replay(replay_json(rx.replay_records()))
    clock[0] += 1_000
    assert rx.verify("market", heard[2], channels=chans, sender="uav2")  # after the save
    clock[0] += 3_000  # SIGKILL; systemd starts it again
    recorded = [older, *heard]

    # What a restart used to be: a guard that knows nothing takes every recorded frame again.
    forgetful = clocked(KEY, "uav1", 2, clock)
    assert all(forgetful.verify("market", f, channels=chans, sender="uav2") for f in recorded)

    rx2 = clocked(KEY, "uav1", 2, clock)
    records = StateDir(tmp_path).load_replay(parse_replay)
    assert records is not None
    rx2.restore_replay(records)
    for f in recorded:  # heard before the save, heard after it, of a former incarnation
        assert rx2.check("market", f, channels=chans, sender="uav2") == (None, auth.REPLAY)
    # The running peer goes on, and its next life (counter from 1 again) is taken at once.
    assert rx2.verify("market", tx.seal(MCH, b"new"), channels=chans, sender="uav2") == b"new"
    tx2 = clocked(KEY, "uav2", 8, clock, skew_ms=40_000)
    assert rx2.verify("market", tx2.seal(MCH, b"next"), channels=chans, sender="uav2")
    # A peer never heard before the restart (nothing saved for it) is taken as before.
    ch3 = "ecops/t/market/uav3"
    tx3 = clocked(KEY, "uav3", 1, clock)
    assert rx2.verify("market", tx3.seal(ch3, b"hi"), channels=frozenset({ch3}), sender="uav3")


def test_market_frames_are_bounded_in_age_with_room_for_clock_skew() -> None:
    clock = [T0_MS]
    chans = frozenset({MCH})
    rx = clocked(KEY, "uav1", 1, clock)
    for skew_s, ok in ((-299, True), (299, True), (-301, False), (301, False)):
        tx = clocked(KEY, "uav2", 1000 + skew_s, clock, skew_ms=skew_s * 1000)
        assert rx.check("market", tx.seal(MCH, b"x"), channels=chans)[1] == (
            None if ok else auth.STALE), skew_s
    unbounded = clocked(KEY, "uav1", 1, clock, market_max_age_s=0.0)
    far = clocked(KEY, "uav2", 1, clock, skew_ms=-10**9)
    assert unbounded.verify("market", far.seal(MCH, b"x"), channels=chans) == b"x"


def test_the_replay_file_is_checked_field_by_field() -> None:
    from companion.security import parse_replay, replay_json
    from ecops.market.auth import SenderRecord

    good = [SenderRecord("uav2", 7, 12, -40), SenderRecord("gs-1", 1, 3, None)]
    assert parse_replay(replay_json(good)) == good
    for bad in (b"[]", b'{"version": 2, "senders": []}', b'{"version": 1}',
                b'{"version": 1, "senders": [["a", 1, 2]]}',
                b'{"version": 1, "senders": [["a", -1, 2, 0]]}',
                b'{"version": 1, "senders": [["a", 1, true, 0]]}',
                b'{"version": 1, "senders": [["a", 1, 2, 1.5]]}',
                b'{"version": 1, "senders": [["a", 1, 2, NaN]]}',
                b'{"version": 1, "senders": [["", 1, 2, 0]]}',
                b'{"version": 1, "senders": [["a", 1, 2, 0], ["a", 1, 3, 0]]}',
                b'{"version": 1, "senders": [["a", 1, 2, 100000000000000000]]}'):
        with pytest.raises(ValueError):
            parse_replay(bad)
