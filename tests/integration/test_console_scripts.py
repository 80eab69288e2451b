"""Every console script of SPEC 5.1 is installed and answers without a traceback."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

SCRIPTS = ["ecops-companion", "groundstation", "ecops-sitl"]


def _script(name: str) -> str:
    found = shutil.which(name, path=str(Path(sys.executable).parent))
    assert found, f"console script {name} is not installed next to {sys.executable}"
    return found


@pytest.mark.parametrize("name", SCRIPTS)
def test_help_exits_zero(name: str) -> None:
    proc = subprocess.run([_script(name), "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout


@pytest.mark.parametrize("name", SCRIPTS)
def test_bad_arguments_exit_2_without_traceback(name: str) -> None:
    proc = subprocess.run(
        [_script(name), "--no-such-flag"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert f"{name}: error:" in proc.stderr
