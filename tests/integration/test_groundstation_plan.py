"""The installed `groundstation plan` console script prints the SPEC 5.3 object."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ecops.scenario import parse_scenario
from tests.unit.test_plan_preview import FIG11, _check_contract

pytestmark = pytest.mark.slow


def test_console_script_plan_json(tmp_path: Path) -> None:
    exe = shutil.which("groundstation", path=str(Path(sys.executable).parent))
    assert exe
    runs = []
    for hash_seed in ("1", "2"):  # same seed, same plan, whatever order sets iterate in
        proc = subprocess.run(
            [exe, "plan", str(FIG11), "--json", "--seed", "2"],
            capture_output=True, text=True, timeout=300, cwd=tmp_path,
            env={**os.environ, "PYTHONHASHSEED": hash_seed},
        )
        assert proc.returncode == 0, proc.stderr
        runs.append(json.loads(proc.stdout))
    obj = runs[0]
    _check_contract(parse_scenario(FIG11.read_bytes(), str(FIG11)), obj)
    for r in runs:
        r.pop("planning_time_s")
    assert runs[0] == runs[1]
    assert not list(tmp_path.iterdir())  # writes nothing unless asked
    bad = subprocess.run([exe, "plan", str(tmp_path / "none.toml")], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.count("\n") == 1
