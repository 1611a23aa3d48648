"""The whole system through the real drivers: ``demo --emulated-hardware``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.processes import ROOT

DROPS = (("hyperion", 2.5, 0.5), ("netft", 6.5, 0.5), ("galil", 10.5, 0.5))  # (each waits for the one before)
# The tip's travel from the fault to rest: from at most the 5 mm/s tip limit, the Galil's 500 mm/s^2
# deceleration is 25 um; the rest is the time until the stop is sent and the joint reading that shows
# it arrives. Here the emulated lab shares the two cores with both nodes (together about 1.9 cores):
# with anything else running, Linux's fair server then takes each core from every real-time thread on
# it for up to 50 ms a second, so a stop may go out, or its reading come back, 50 ms late (0.25 mm
# at the limit; 0.15-0.18 mm seen). The stop's distance on a machine that does not stall is checked
# in virtual time (tests/test_reading_health.py: 0.1 mm); the motion after the stop stays at 2 um.
STOP_MM = 0.3


@pytest.mark.network
@pytest.mark.slow
def test_the_demo_runs_through_the_galil_hyperion_and_netft_drivers_and_rides_out_each_streams_drop():
    """The demo through the real drivers, with each device's link cut mid-run and brought back (``--drop``):
    the follower faults naming the device, the robot stops and then does not move, and the documented
    reset once the link is back lets the operator engage again. No other fault happens in the run."""
    drops = [a for d, at, span in DROPS for a in ("--drop", f"{d}:{at}:{span}")]
    out = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "demo", "--emulated-hardware", "--duration", "18", "--json", "--no-rrd",
         *drops],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads(out.stdout)
    log = (Path(summary["logs"]) / "follower.log").read_text()
    assert "backend galil+hyperion+netft" in log and "Galil DMC4060 connected" in log
    assert summary["engaged"] and summary["states"].get("following", 0) > 1000
    episodes = summary["fault_episodes"]
    faults = [(round(e["start_s"] - episodes[0]["start_s"], 2), e["fault"]) for e in episodes]
    drops = summary["drops"]
    # each outage's fault, as the follower's status said it (the demo's own 1 kHz subscription may lose
    # whole seconds of samples on a loaded machine); the faults the stream saw are those, in that order
    assert [(d["device"], (d["fault"] or "").split(":")[0]) for d in drops] == [(d, d) for d, _, _ in DROPS], (
        drops, faults, summary["states"])  # fmt: skip
    seen = [e["fault"].split(":")[0] for e in episodes]
    assert episodes and seen == [d for d, _, _ in DROPS if d in seen], (faults, drops, summary["states"])
    for drop in drops:
        assert drop["phase"] == "cleared" and drop["resets"] >= 1 and drop["resumed"], drop
    for episode in episodes:
        assert episode["moved_after_stop_mm"] < 0.002, episode  # (encoder noise: a few counts of 0.25 um)
        assert episode["moved_mm"] < STOP_MM, episode
    assert "closed the command connection" not in log  # the demo stops the follower before the emulated lab
    assert 0 < summary["max_fs_mN"] < 1000 and summary["rtt_p50_ms"] > 0
