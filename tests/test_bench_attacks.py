"""``bench attacks`` with one try of every attack: nothing succeeds, and the control is seen."""

from __future__ import annotations

import pytest

from bench import attacks

pytestmark = [pytest.mark.network, pytest.mark.slow]


def test_no_attack_moves_the_robot_changes_a_setting_pushes_the_stylus_or_locks_the_leader_out():
    out = attacks.main(tries=1)
    assert all(out["controls_detected"].values()) and len(out["controls_detected"]) == 2, out["controls_detected"]
    kinds = out["kinds"]
    expected = {"wildcard-servo", "hijack", "mimic", "lockout", "spoofed-measured", "cp-jump", "others-scale"}
    assert {k.split(":")[1] for k in kinds} >= expected
    failed = {k: r for k, r in kinds.items() if r["moved"] or r["changed"] or r["pushed"] or r["locked_out"]}
    assert not failed, failed
    assert out["not_ready"] <= 2 and out["tries"] >= len(kinds), out  # skipped only if the leader was not driving
