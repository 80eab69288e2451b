"""Zenoh mutual TLS between real peer processes (groundwork for issue 8's authentication): two
team members with certificates from the team CA talk; a stranger with a certificate from
another CA, one without a client certificate, and one speaking plain TCP to the TLS port get
no session and hear nothing. (Which mechanism the team uses, and the daemon-level refusals of
load/activate/inject/bid/coordinate, are still to be decided and tested.)"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from testbed.zenoh_probe import Probe

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")]

EXT = ("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
       "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_pki(d: Path) -> None:
    """Team CA and rogue CA; members a, b signed by the team CA, stranger s by the rogue."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("team", "rogue"):
        openssl("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2",
                "-subj", f"/CN={ca}-ca", cwd=d)
    (d / "ext").write_text(EXT)
    for who, ca in (("a", "team"), ("b", "team"), ("s", "rogue")):
        openssl("req", *ec, "-keyout", f"{who}.key", "-out", f"{who}.csr", "-subj", f"/CN={who}",
                cwd=d)
        openssl("x509", "-req", "-in", f"{who}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
                "-CAcreateserial", "-out", f"{who}.pem", "-days", "2", "-extfile", "ext", cwd=d)


def tls(d: Path, who: str | None, ca: str = "team") -> list[str]:
    out = ["--zenoh", f'transport/link/tls/root_ca_certificate="{d / ca}.pem"']
    if who is not None:
        for side in ("listen", "connect"):
            out += ["--zenoh", f'transport/link/tls/{side}_private_key="{d / who}.key"',
                    "--zenoh", f'transport/link/tls/{side}_certificate="{d / who}.pem"']
        out += ["--zenoh", "transport/link/tls/enable_mtls=true"]
    return out


def peer(d: Path, name: str, listen: list[str], connect: list[str], extra: list[str]) -> Probe:
    argv = [sys.executable, "-m", "testbed.zenoh_probe", "peer", "--name", name,
            "--prefix", "ecops/mtls", "--lease-s", "1", "--zenoh", "scouting/gossip/enabled=false"]
    for e in listen:
        argv += ["--listen", e]
    for e in connect:
        argv += ["--connect", e]
    with (d / f"{name}.err").open("wb") as err:
        proc = subprocess.Popen([*argv, *extra], stdout=subprocess.PIPE, stderr=err)
    return Probe(proc, name)


def heard(p: Probe, sender: str) -> int:
    return sum(1 for e in p.snapshot() if e["ev"] == "rx" and e["peer"] == sender)


def test_only_team_certificates_get_a_session(tmp_path: Path,
                                              free_port: Callable[[], int]) -> None:
    make_pki(tmp_path)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    probes = [peer(tmp_path, "a", [endpoint], [], tls(tmp_path, "a"))]
    try:
        time.sleep(0.5)
        probes += [
            peer(tmp_path, "b", [], [endpoint], tls(tmp_path, "b")),
            peer(tmp_path, "rogue", [], [endpoint], tls(tmp_path, "s")),  # trusts team CA
            peer(tmp_path, "nocert", [], [endpoint], tls(tmp_path, None)),
            peer(tmp_path, "plain", [], [f"tcp/127.0.0.1:{port}"], []),
        ]
        a, b, *strangers = probes
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and min(heard(a, "b"), heard(b, "a")) < 20:
            time.sleep(0.1)
        assert heard(a, "b") >= 20 and heard(b, "a") >= 20  # the team talks over mTLS
        time.sleep(2.0)  # the strangers have kept retrying all along
        for s in strangers:
            assert heard(a, s.name) == 0, s.name
            assert heard(s, "a") == 0 and heard(s, "b") == 0, s.name
            assert not any(e["ev"] == "transports" and e["zids"] for e in s.snapshot()), s.name
        alive = {e["peer"] for e in a.snapshot() if e["ev"] == "alive"}
        assert alive == {"b"}
    finally:
        for p in probes:
            p.stop()


def companion_tls(d: Path, who: str, ca: str = "team") -> list[str]:
    """The same, through the companion's own `[zenoh]` keys (companion.network.zenoh_config)."""
    return ["--companion", f'tls_root_ca="{d / ca}.pem"',
            "--companion", f'tls_certificate="{d / who}.pem"',
            "--companion", f'tls_private_key="{d / who}.key"']


def test_the_companion_tls_keys_make_the_same_mutual_tls(tmp_path: Path,
                                                         free_port: Callable[[], int]) -> None:
    make_pki(tmp_path)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    probes = [peer(tmp_path, "a", [endpoint], [], companion_tls(tmp_path, "a"))]
    try:
        time.sleep(0.5)
        probes += [peer(tmp_path, "b", [], [endpoint], companion_tls(tmp_path, "b")),
                   peer(tmp_path, "rogue", [], [endpoint], companion_tls(tmp_path, "s"))]
        a, b, rogue = probes
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and min(heard(a, "b"), heard(b, "a")) < 20:
            time.sleep(0.1)
        assert heard(a, "b") >= 20 and heard(b, "a") >= 20
        time.sleep(1.0)
        assert heard(a, "rogue") == 0 and heard(rogue, "a") == 0
    finally:
        for p in probes:
            p.stop()
