"""The one reader of operator-given files (shared.files): a FIFO, a device, a directory or
an oversized file is refused with one line before anything is read, by every command that
reads a scenario or a daemon config (a FIFO used to hang them forever, /dev/zero to read until
MemoryError)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ecops.limits import MAX_SCENARIO_BYTES
from ecops.scenario import ScenarioError
from shared.files import InputFileError, read_input_file, read_scenario, regular_file_problem

ROOT = Path(__file__).resolve().parents[2]
FIG11 = ROOT / "scenarios" / "paper-fig11.toml"


@pytest.fixture
def odd_files(tmp_path: Path) -> dict[str, Path]:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    big = tmp_path / "big.toml"
    big.write_bytes(FIG11.read_bytes() + b"#" * MAX_SCENARIO_BYTES + b"\n")
    return {"a FIFO": fifo, "a character device": Path("/dev/zero"), "a directory": folder,
            "more than": big}


@pytest.mark.timeout(20)
def test_reader_refuses_what_is_not_a_small_regular_file(odd_files: dict[str, Path],
                                                         tmp_path: Path) -> None:
    for what, path in odd_files.items():
        with pytest.raises(InputFileError, match=what):
            read_input_file(path, limit=MAX_SCENARIO_BYTES)
        with pytest.raises(ScenarioError, match=f"^{path}: cannot read: .*{what}"):
            read_scenario(path)
        if what != "more than":
            assert what in str(regular_file_problem(path))
    with pytest.raises(InputFileError) as info:
        read_input_file(tmp_path / "missing.toml", limit=10)
    assert info.value.strerror == "No such file or directory"
    link = tmp_path / "link.toml"
    link.symlink_to(FIG11)
    mission, text = read_scenario(link)
    assert mission.name == "paper-fig11" and text == FIG11.read_text()
    assert regular_file_problem(link) is None
    assert read_input_file(FIG11, limit=FIG11.stat().st_size) == FIG11.read_bytes()
    with pytest.raises(InputFileError, match="more than the 10"):
        read_input_file(FIG11, limit=10)


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=60,
                          cwd=cwd, env={**os.environ, "ECOPS_CONNECT": "tcp/127.0.0.1:9"})


@pytest.mark.parametrize("command", [
    ["-m", "groundstation.cli", "plan", "SCEN", "--json"],
    ["-m", "groundstation.cli", "mission", "load", "SCEN"],
    ["-m", "testbed.cli", "fly", "SCEN", "--out", "run"],
    ["-m", "groundstation.plot", "SCEN", "-o", "x.png"],
    ["-m", "companion.cli", "--config", "CONF", "--check"],
    ["-m", "companion.cli", "--config", "SCEN", "--check"],
], ids=["plan", "mission-load", "fly", "plot", "companion-scenario", "companion-config"])
def test_every_command_refuses_a_fifo_and_dev_zero(command: list[str], tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    for scen in (fifo, Path("/dev/zero")):
        conf = tmp_path / "c.toml"
        conf.write_text(f'[vehicle]\nid = "uav1"\nteam = "t"\nscenario = "{scen}"\n'
                        '[mavlink]\nurl = "udpin://127.0.0.1:45999"\nsystem_id = 1\n'
                        '[security]\nauthenticate = false\n')
        args = [str(scen) if a == "SCEN" else str(conf) if a == "CONF" else a for a in command]
        proc = _run(args, tmp_path)
        assert proc.returncode in (2, 78), proc
        lines = proc.stderr.splitlines()
        assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert str(scen) in lines[0] and "not a regular file" in lines[0], lines[0]
