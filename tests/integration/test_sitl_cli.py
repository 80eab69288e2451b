"""`ecops-sitl run` as a process: clear errors, endpoints of every kind, packet loss, stats.

Short runs (a few wall seconds each): errors exit 2 at once, the rest stop by `--duration`.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.integration.sitl_process import HOME_ARG, expect, mavutil, run_sitl

ML = mavutil.mavlink


def _run(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sitl.cli", "run", *args],
                          capture_output=True, text=True, timeout=timeout_s)


@pytest.mark.parametrize(("args", "needle"), [
    (["--home", "37.7,-92.1,0"], "--home"),
    (["--home", "97.0,-92.1,0,0"], "out of range"),
    (["--home", "37.7,-92.1,zero,0"], "expected numbers"),
    (["--autopilot", "inav"], "invalid choice: 'inav'"),
    (["--out", "serial:/dev/ttyS0"], "bad endpoint 'serial:/dev/ttyS0'"),
    (["--out", "udpout:127.0.0.1:0"], "port 1-65535"),
    (["--dropout", "10"], "START_S:DURATION_S"),
    ([], "give at least one --out"),
])
def test_bad_arguments_give_one_line_and_exit_2(args: list[str], needle: str) -> None:
    proc = _run(*args)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize("kind", ["udpin", "tcpin"])
def test_an_endpoint_that_cannot_be_bound_is_a_clear_error(
    kind: str, free_port: Callable[[], int]
) -> None:
    port = free_port()
    sock_type = socket.SOCK_DGRAM if kind == "udpin" else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, sock_type) as taken:
        taken.bind(("127.0.0.1", port))
        if kind == "tcpin":
            taken.listen()
        proc = _run("--home", HOME_ARG, "--out", f"{kind}:127.0.0.1:{port}")
    assert proc.returncode == 2, proc.stderr
    assert f"cannot open endpoint {kind}:127.0.0.1:{port}" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_udpout_udpin_and_tcpin_endpoints_serve_at_once(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    p_out, p_in, p_tcp = free_port(), free_port(), free_port()
    with run_sitl(tmp_path, "--speedup", "5", "--instance", "4",
                  "--out", f"udpout:127.0.0.1:{p_out}", "--out", f"udpin:127.0.0.1:{p_in}",
                  "--out", f"tcpin:127.0.0.1:{p_tcp}"):
        a = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p_out}", source_system=4,
                                       source_component=191)
        # Clients of a udpin/tcpin endpoint speak first; the SITL answers to their address.
        b = mavutil.mavlink_connection(f"udpout:127.0.0.1:{p_in}", source_system=255,
                                       source_component=190)
        c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{p_tcp}", source_system=250,
                                       source_component=190, retries=20)
        try:
            for conn in (a, b, c):
                conn.mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                hb = expect(conn, "HEARTBEAT", cond=lambda m: m.get_srcSystem() == 4)
                assert hb.type == ML.MAV_TYPE_FIXED_WING
                # Commands are answered on the endpoint they came in on.
                conn.mav.command_long_send(4, 1, ML.MAV_CMD_REQUEST_MESSAGE, 0,
                                           ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
                ack = expect(conn, "COMMAND_ACK",
                             cond=lambda m: m.command == ML.MAV_CMD_REQUEST_MESSAGE)
                assert ack.result == ML.MAV_RESULT_ACCEPTED
                assert ack.target_system == conn.source_system
                expect(conn, "AUTOPILOT_VERSION")
        finally:
            for conn in (a, b, c):
                conn.close()


def test_random_loss_drops_the_requested_share_and_stats_are_written(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    port = free_port()
    stats = tmp_path / "stats.json"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", port))
        sink.settimeout(0.2)
        proc = subprocess.Popen(
            [sys.executable, "-m", "sitl.cli", "run", "--home", HOME_ARG,
             "--out", f"udpout:127.0.0.1:{port}", "--speedup", "20", "--duration", "60",
             "--loss-pct", "30", "--seed", "3", "--stats", str(stats)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        received = 0
        while True:  # read as it comes: the socket buffer holds only a few hundred packets
            try:
                sink.recv(4096)
                received += 1
            except TimeoutError:
                if proc.poll() is not None:
                    break
        out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 0, out
    st = json.loads(stats.read_text())
    assert st["sim_s"] == pytest.approx(60.0, abs=0.1)
    share = st["dropped"] / (st["dropped"] + st["sent"])
    assert 0.25 < share < 0.35, st
    # Loopback UDP delivers what was not dropped (unless this process is starved of CPU).
    assert 0.9 * st["sent"] <= received <= st["sent"]
