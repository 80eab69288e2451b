"""`ecops-companion` at start: what `--check` passed used to crash the daemon with a traceback
and exit 1 (a systemd restart loop). Now `--check` finds what it can (endpoints, ports, the
state directory) and what is left fails the start with one line: exit 78 for configuration,
75 when a retry may help (an address in use)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def companion(*args: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def config(tmp_path: Path, mav_port: int, *, listen: str, state_dir: Path | str) -> Path:
    path = tmp_path / "uav1.toml"
    path.write_text(f'[vehicle]\nid = "uav1"\nteam = "start"\n[mavlink]\n'
                    f'url = "udpin://127.0.0.1:{mav_port}"\nsystem_id = 1\n'
                    f'[zenoh]\nlisten = ["{listen}"]\nlease_s = 1.0\n'
                    f'[runtime]\nstate_dir = "{state_dir}"\n[security]\nauthenticate = false\n')
    return path


def one_line(proc: subprocess.CompletedProcess[str], code: int, *needles: str) -> None:
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert proc.stderr.startswith("ecops-companion: ") and proc.stderr.count("\n") == 1, \
        proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    for n in needles:
        assert n in proc.stderr, proc.stderr


@pytest.mark.parametrize(("listen", "needle"), [
    ("tcp/nonsense", "expected tcp/HOST:PORT"),
    ("tcp/127.0.0.1:99999", "port must be in 0..65535"),
])
def test_check_refuses_endpoints_zenoh_would_refuse_at_start(
        tmp_path: Path, free_port: Callable[[], int], listen: str, needle: str) -> None:
    cfg = config(tmp_path, free_port(), listen=listen, state_dir=tmp_path / "state")
    for args in (("--check",), ()):
        one_line(companion("--config", str(cfg), *args), 78, "zenoh.listen", needle)


def test_check_refuses_a_state_directory_that_cannot_be_made(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory\n")
    for state, needle in ((blocker / "state", "cannot create it"),
                          (blocker, "exists and is not a directory")):
        cfg = config(tmp_path, free_port(), listen=f"tcp/127.0.0.1:{free_port()}",
                     state_dir=state)
        for args in (("--check",), ()):
            one_line(companion("--config", str(cfg), *args), 78, "runtime.state_dir", needle)
    ok = config(tmp_path, free_port(), listen=f"tcp/127.0.0.1:{free_port()}",
                state_dir=tmp_path / "new" / "state")
    proc = companion("--config", str(ok), "--check")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "new" / "state").is_dir()
    assert not list((tmp_path / "new" / "state").iterdir())  # the probe file is gone


def test_a_listen_address_in_use_fails_the_start_in_one_line(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    port = free_port()
    with socket.socket() as held:
        held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        held.bind(("127.0.0.1", port))
        held.listen()
        cfg = config(tmp_path, free_port(), listen=f"tcp/127.0.0.1:{port}",
                     state_dir=tmp_path / "state")
        assert companion("--config", str(cfg), "--check").returncode == 0
        one_line(companion("--config", str(cfg)), 75, "zenoh: cannot open the session")


def test_a_state_file_the_daemon_cannot_replace_fails_the_start_in_one_line(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    """--check can write in the directory, the start cannot replace its incarnation file."""
    state = tmp_path / "state"
    (state / "incarnation").mkdir(parents=True)
    cfg = config(tmp_path, free_port(), listen=f"tcp/127.0.0.1:{free_port()}", state_dir=state)
    assert companion("--config", str(cfg), "--check").returncode == 0
    one_line(companion("--config", str(cfg)), 78, "runtime.state_dir: cannot write",
             f"{state / 'incarnation'}: Is a directory")


def test_check_refuses_a_scenario_the_market_would_refuse_at_start(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    """reward = 2e9 passed --check, then TaskSpec refused it at start: exit 1, a restart loop."""
    scen = tmp_path / "mission.toml"
    fig11 = Path(__file__).resolve().parents[2] / "scenarios" / "paper-fig11.toml"
    scen.write_text(fig11.read_text().replace("reward = 100.0", "reward = 2e9", 1))
    cfg = config(tmp_path, free_port(), listen=f"tcp/127.0.0.1:{free_port()}",
                 state_dir=tmp_path / "state")
    team = 'team = "start"'
    cfg.write_text(cfg.read_text().replace(team, f'{team}\nscenario = "{scen}"'))
    for args in (("--check",), ()):
        one_line(companion("--config", str(cfg), *args), 78, "targets[0].reward", "1e+09")


def _can_mount_tmpfs() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs none /mnt"],
                           capture_output=True, timeout=30)
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs root and mount namespaces")
def test_a_full_disk_at_start_is_one_line_not_a_traceback(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    """A real full file system: a 64 kB tmpfs in a private mount namespace, filled up."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    state = mnt / "state"
    cfg = config(tmp_path, free_port(), listen=f"tcp/127.0.0.1:{free_port()}",
                 state_dir=state)
    script = (f"mount -t tmpfs -o size=64k none {mnt} && mkdir {state} && "
              f"(dd if=/dev/zero of={mnt}/fill bs=4k 2>/dev/null; true) && "
              f'exec "{sys.executable}" -m companion.cli --config {cfg}')
    proc = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True,
                          text=True, timeout=90)
    one_line(proc, 78, "runtime.state_dir", "No space left on device")
