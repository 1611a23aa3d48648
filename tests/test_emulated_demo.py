"""The whole system through the real drivers: ``demo --emulated-hardware``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.processes import ROOT


@pytest.mark.network
@pytest.mark.slow
def test_the_demo_runs_through_the_galil_hyperion_and_netft_drivers():
    out = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "demo", "--emulated-hardware", "--duration", "8", "--json", "--no-rrd"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads(out.stdout)
    log = (Path(summary["logs"]) / "follower.log").read_text()
    assert "backend galil+hyperion+netft" in log and "Galil DMC4060 connected" in log
    assert summary["engaged"] and summary["states"].get("following", 0) > 1000
    faults = [line for line in log.splitlines() if "fault" in line.lower()][:5]
    assert "fault" not in summary["states"], (summary["states"], faults)
    assert "closed the command connection" not in log  # the demo stops the follower before the emulated lab
    assert 0 < summary["max_fs_mN"] < 1000 and summary["rtt_p50_ms"] > 0
