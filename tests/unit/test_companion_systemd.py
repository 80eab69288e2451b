"""The unit file passes `systemd-analyze verify` with no output at all, and stays hardened.

`verify` exits 0 even for unknown keys (SPEC 4), so any stderr/stdout line is a failure.
ExecStart must point at an existing executable for verify, so the test renders the unit with
the venv's `ecops-companion` in place of /opt/ecops/bin (what the install does with its path).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "ecops-companion@.service"
INSTALLED = "/opt/ecops/bin/ecops-companion"

pytestmark = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                reason="systemd-analyze missing (make test installs systemd)")


def render(tmp_path: Path, text: str | None = None, instance: str = "uav1") -> Path:
    exe = shutil.which("ecops-companion", path=str(Path(sys.executable).parent))
    assert exe, "ecops-companion is not installed next to the test's python"
    body = (text if text is not None else UNIT.read_text()).replace(INSTALLED, exe)
    out = tmp_path / f"ecops-companion@{instance}.service"
    out.write_text(body)
    return out


def verify(unit: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                          text=True, timeout=60, cwd=unit.parent)


def test_unit_verifies_without_any_warning(tmp_path: Path) -> None:
    proc = verify(render(tmp_path))
    assert proc.returncode == 0 and proc.stderr == "" and proc.stdout == "", proc.stderr


def test_the_check_catches_an_unknown_key(tmp_path: Path) -> None:
    broken = UNIT.read_text().replace("NoNewPrivileges=yes", "NoNewPrivilege=yes")
    proc = verify(render(tmp_path, broken))
    assert "Unknown key" in proc.stderr  # and systemd still exits 0 on it
    assert proc.returncode == 0


def test_unit_contract() -> None:
    text = UNIT.read_text()
    for line in ("Type=notify", "Restart=on-failure", "RestartPreventExitStatus=78",
                 "StateDirectory=ecops-companion/%i",
                 f"ExecStart={INSTALLED} --config /etc/ecops/%i.toml"):
        assert line in text.splitlines(), line
    assert re.search(r"^WatchdogSec=\d+", text, re.M)


def test_unit_is_hardened(tmp_path: Path) -> None:
    proc = subprocess.run(["systemd-analyze", "security", "--offline=yes",
                           str(render(tmp_path))], capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", proc.stdout + proc.stderr)
    assert m, proc.stdout + proc.stderr
    assert float(m.group(1)) <= 3.0
