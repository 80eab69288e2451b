"""`ecops-sitl fly` runs an authenticated team (issue 8): a fresh run key (0600) reaches every
daemon, which signs with it; while the team flies, a ground station without the key is refused
by every vehicle (logged, counted in `groundstation status`), and the operator with
`--key-file RUN_DIR/config/team.key` commands it. Stopped by SIGTERM once that is shown, which
must stop every child (SITLs, relays, daemons) and keep the record (`summary.json` "interrupted",
each daemon's "stopping on signal"): about 40 s (Fig. 11, two vehicles, speed-up 5). The same
flight serves both (they were two flights of Fig. 11 up to activation).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from companion.security import read_key
from tests.integration.test_fly import SCENARIOS, activated, fly_cmd, wait_file

pytestmark = pytest.mark.slow


def gs(net: dict[str, Any], *args: str, key_file: str | None = None
       ) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "groundstation.cli", *args, "--team", net["team"],
           "--lease-s", "1", "--timeout", "5"]
    for ep in net["connect"]:  # the daemons do not gossip: name every one
        cmd += ["--connect", ep]
    if key_file is not None:
        cmd += ["--key-file", key_file]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin"})


def test_fly_team_is_authenticated(tmp_path: Path) -> None:
    run_dir = tmp_path / "fig11"
    proc = subprocess.Popen(fly_cmd(SCENARIOS / "paper-fig11.toml", run_dir, 5.0, "--quiet",
                                    "--no-pictures"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_file(run_dir / "network.json", proc)
        end = time.monotonic() + 120
        while not activated(run_dir):
            assert proc.poll() is None and time.monotonic() < end, "fly did not activate"
            time.sleep(0.2)
        net = json.loads((run_dir / "network.json").read_text())
        key_file = Path(net["key_file"])
        assert key_file == run_dir / "config" / "team.key"
        assert key_file.stat().st_mode & 0o777 == 0o600
        fingerprint = read_key(key_file).fingerprint

        p = gs(net, "target", "add", "--id", "evil", "--lat", "37.74", "--lon", "-92.14")
        assert p.returncode == 1, p.stderr
        assert "uav1 refused" in p.stderr and "uav2 refused" in p.stderr, p.stderr
        p = gs(net, "target", "add", "--id", "late", "--lat", "37.745", "--lon", "-92.14",
               key_file=str(key_file))
        assert p.returncode == 0, p.stderr
        p = gs(net, "status", "--json")
        assert p.returncode == 0, p.stderr
        doc = json.loads(p.stdout)
        for vid, st in doc["vehicles"].items():
            assert st["auth"] == fingerprint, vid
            assert st["rejected"]["by_reason"].get("unsigned", 0) >= 1, (vid, st["rejected"])
            assert st["rejected"]["by_channel"].get("market", 0) == 0, (vid, st["rejected"])
        pids = json.loads((run_dir / "network.json").read_text())["pids"]
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    # SIGTERM mid-flight stops every child and keeps the record
    assert proc.returncode == 130, out
    for vid, both in pids.items():
        for what, pid in both.items():
            assert pid, (vid, what)
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["run"]["ended"].startswith("interrupted")
    assert set(summary["vehicles"]) == {"uav1", "uav2"}
    secret = key_file.read_text().strip()
    logs = {vid: (run_dir / "logs" / f"{vid}-companion.log").read_text()
            for vid in ("uav1", "uav2")}
    for vid, log in logs.items():
        assert f"team key loaded (fingerprint {fingerprint})" in log
        assert "stopping on signal" in log and "Traceback" not in log, vid
        assert re.search(r"refused cmd message from cmd: unsigned", log), vid
        assert "target=evil" not in log and secret not in log
        assert secret not in (run_dir / "config" / f"{vid}.toml").read_text()
    # the first vehicle asked takes it; the other has heard it from the team by then, or not
    assert any("target_added target=late" in log for log in logs.values())
