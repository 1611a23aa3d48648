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
    secure = setup.startswith("tls")
    assert out["controls_detected"] == {f"{setup}:control": True} | ({f"{setup}:request-control": True} if secure
                                                                      else {})  # fmt: skip
    kinds = out["kinds"]
    expected = {"wildcard-servo", "wildcard-mode", "wildcard-reset", "hijack", "mimic", "lockout", "spoofed-measured",
                "cp-jump"} | ({"others-scale", "others-mode", "others-reset"} if secure else set())  # fmt: skip
    assert {k.split(":")[1] for k in kinds} >= expected
    failed = {k: r for k, r in kinds.items() if r["moved"] or r["changed"] or r["pushed"] or r["locked_out"]}
    assert not failed, failed
    assert out["not_ready"] <= 2 and out["tries"] >= len(kinds), out  # skipped only if the leader was not driving
    floods = out["floods"]
    assert {k.split(":")[1] for k in floods} == set(attacks.FLOODS)
    # Rates compared within the run, never against a wall-clock figure, and with the room a loaded CI machine
    # needs for one 0.5 s slice: the bench's own targets (>= 990 Hz; 2x the quiet slices' misses and holds plus
    # 0.1 %) are for its longer slices, with its figures in docs/performance.md.
    for key, r in floods.items():
        assert r["rate_hz"] >= 0.9 * r["quiet_rate_hz"], (key, r)
        assert r["misses"] / r["cycles"] <= 2 * r["quiet_misses"] / r["quiet_cycles"] + 0.015, (key, r)
        # the follower still followed the leader through most of the flood (a hold of the simulated surgeon's own
        # re-engage, about 0.4 s, can fall in either slice on a loaded machine; the flood this was written for
        # held the follower for good)
        assert 0 < r["samples"] and r["not_following"] <= r["quiet_not_following"] + 0.5 * r["samples"], (key, r)
        # and it was following when quiet: a follower in fault would show nothing of a flood (and once did)
        assert r["quiet_not_following"] <= 0.5 * r["quiet_samples"], (key, r)
    weak = {k: round(r["sent_per_s"]) for k, r in floods.items() if r["sent_per_s"] < (100 if "status" in k else 4000)}
    if weak:  # (the claims above are asserted all the same; a CI machine once gave a flooder a fifteenth of a core)
        pytest.skip(f"this machine was too loaded to flood ({weak} a second): the claims are not shown")
