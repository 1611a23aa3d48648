"""Fault injection with real processes (one injection per kind; the bench does twenty)."""

from __future__ import annotations

import pytest

from bench import faults

pytestmark = [pytest.mark.network, pytest.mark.slow]

# the simulated kinds are each tried once on a real follower by test_fault_injection.py; here the
# bench's own path for them, on the two whose bound is the tightest in time and in motion
SIM_KINDS = ("drive-runaway", "loop-stall")


def test_every_fault_halts_within_the_watchdog_holds_still_and_resumes_without_a_jump():
    result = faults.main(injections=1, sim_kinds=SIM_KINDS)
    for kind, s in result["kinds"].items():
        if kind in SIM_KINDS:
            # ok includes the bench's motion bound (0.1 mm, plus the runaway's and the operator's own motion)
            assert s["ok"] == s["asked"] == 1, (kind, s["failures"], s)
            assert s["max_true_motion_um"] is not None and s["max_detect_ms"] <= s["bound_ms"] + faults.SCHEDULING_MS
            continue
        assert s["ok"] == s["injections"] == 1, (kind, s["failures"], s)
        assert s["jumps"] == 0 and s["max_hold_motion_um"] < 10, (kind, s)
        if kind != "follower_restarted":  # tripped on the first cycle after the deadline
            late = max(2 * faults.CYCLE_MS, s["max_trip_cycle_gap_ms"])
            assert s["max_trip_age_ms"] <= faults.WATCHDOG_MS + late + 0.5, (kind, s)
    assert result["hung_processes"] == 0
