"""``sher-teleop bench cycle --robot galil``: the follower core on the Galil, HYPERION and Net
F/T drivers against the emulated lab in another process, beside the simulated backend; its
last line is JSON (issue 16). No time is asserted, only that the run measured what it says."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.network, pytest.mark.slow]


def test_bench_cycle_with_the_galil_backend_runs_the_real_drivers_and_reports_json():
    done = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "bench", "cycle", "--robot", "galil", "--cycles", "400"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["bench"] == "cycle-hardware" and result["cycles"] == 400
    assert result["drivers_state"] == "following" and result["drivers_fault"] is None, result
    # the Galil streamed a record every 2 ms through the run (0-5 of about 420 lost on a quiet machine, 47 in
    # a clean-clone run of the suite: the benchmark's busy loop starves the receiving thread; the loss is a
    # figure for the benchmark to print, not a bound of the drivers)
    assert result["galil_records"] > 100 and result["galil_records_lost"] < result["galil_records"] / 4, result
    for key in ("drivers_io_p50_us", "sim_io_p50_us", "drivers_core_p50_us", "sim_core_p50_us", "ratio"):
        assert result[key] > 0, key
    assert "real drivers (Galil + HYPERION + Net F/T" in done.stdout
