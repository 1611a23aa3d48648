"""``bench attacks`` with one try of every attack, in every setup (with and without certificates,
directly and through a router): nothing succeeds, the control is seen, and the floods of mode and
reset requests, status queries and a second stream leave the follower at its rate."""

from __future__ import annotations

import pytest

from bench import attacks

pytestmark = [pytest.mark.network, pytest.mark.slow]


@pytest.mark.parametrize("setup", attacks.SETUPS)
def test_no_attack_moves_the_robot_changes_a_setting_pushes_the_stylus_or_locks_the_leader_out(setup):
    out = attacks.main(tries=1, setups=(setup,), slice_s=0.5)
    assert out["controls_detected"] == {f"{setup}:control": True}
    kinds = out["kinds"]
    expected = {"wildcard-servo", "hijack", "mimic", "lockout", "spoofed-measured", "cp-jump"}
    assert {k.split(":")[1] for k in kinds} >= expected | ({"others-scale"} if setup.startswith("tls") else set())
    failed = {k: r for k, r in kinds.items() if r["moved"] or r["changed"] or r["pushed"] or r["locked_out"]}
    assert not failed, failed
    assert out["not_ready"] <= 2 and out["tries"] >= len(kinds), out  # skipped only if the leader was not driving
    floods = out["floods"]
    assert {k.split(":")[1] for k in floods} == set(attacks.FLOODS)
    for key, r in floods.items():  # (rates compared within the run, never against a wall-clock figure)
        assert r["rate_hz"] >= 0.9 * r["quiet_rate_hz"], (key, r)
        assert r["misses"] / r["cycles"] <= 2 * r["quiet_misses"] / r["quiet_cycles"] + 0.015, (key, r)
    weak = {k: round(r["sent_per_s"]) for k, r in floods.items() if r["sent_per_s"] < (100 if "status" in k else 4000)}
    if weak:  # (the claims above are asserted all the same; a CI machine once gave a flooder a fifteenth of a core)
        pytest.skip(f"this machine was too loaded to flood ({weak} a second): the claims are not shown")
