"""Teleoperation tracks the cumulative increment: nothing lost, nothing added twice."""

from __future__ import annotations

import numpy as np
import pytest

from common.modes import Mode
from sim.scripted import ScriptedLeader
from tests.helpers import line, rig, run_leader, tip

ONE_MM_X = np.array([1e-3, 0.0, 0.0])


def moved_tip(deliver=None, seconds=1.5, total=ONE_MM_X):
    r = rig(Mode.TELEOPERATION)
    start = tip(r)
    leader = ScriptedLeader(line(total, 0.5), engage_at=0.005)
    run_leader(r, leader, seconds, deliver)
    return tip(r) - start, r


def test_increments_totalling_one_millimetre_move_the_tip_one_millimetre():
    moved, r = moved_tip()
    assert moved[0] == pytest.approx(1e-3, abs=0.02e-3)
    assert np.abs(moved[1:]).max() < 0.02e-3
    assert r.core.state.value == "following"


def test_half_of_the_samples_lost_loses_no_motion():
    rng = np.random.default_rng(7)
    moved, _ = moved_tip(deliver=lambda k, s: s if rng.random() < 0.5 else None)
    assert moved[0] == pytest.approx(1e-3, abs=0.02e-3)


def test_every_sample_twice_and_out_of_order_adds_no_motion():
    """Each sample arrives twice, and pairs arrive swapped: 2, 1, 1, 2, 4, 3, 3, 4, ..."""
    r = rig(Mode.TELEOPERATION)
    start = tip(r)
    leader = ScriptedLeader(line(ONE_MM_X, 0.5), engage_at=0.0)
    samples = [leader.sample(k * r.dt) for k in range(800)]
    order = []
    for a, b in zip(samples[0::2], samples[1::2]):
        order += [b, a, a, b]
    seen = []
    for s in order:  # one arrival per cycle
        out = r.cycle(s)
        seen.append(s.seq)
    for _ in range(800):
        r.cycle(None)
    assert seen[:8] == [2, 1, 1, 2, 4, 3, 3, 4]
    moved = tip(r) - start
    assert moved[0] == pytest.approx(1e-3, abs=0.02e-3)
    assert np.abs(moved[1:]).max() < 0.02e-3
    assert out.state.value == "following"


def test_motion_before_engage_and_after_release_is_not_applied():
    r = rig(Mode.TELEOPERATION)
    start = tip(r)
    leader = ScriptedLeader(line(ONE_MM_X, 1.0), engage_at=0.2, release_at=0.7)
    run_leader(r, leader, 1.5)
    moved = tip(r) - start
    # engaged for 0.5 s of a 1 s ramp: half a millimetre, then hold
    assert moved[0] == pytest.approx(0.5e-3, abs=0.02e-3)
    assert r.core.state.value == "hold"


def test_rotation_increments_rotate_the_tool_about_its_tip():
    r = rig(Mode.TELEOPERATION, "sim.eye.sclera_stiffness_N_m=100")
    kin0, _ = r.world.truth()
    turn = np.array([0.02, 0.0, 0.0])  # 20 mrad about spatial x
    leader = ScriptedLeader(lambda t: np.zeros(3), rotation=lambda t: turn * min(t / 0.5, 1.0))
    run_leader(r, leader, 2.0)
    kin1, _ = r.world.truth()
    import pinocchio as pin

    achieved = pin.log3(kin1.R_spatial_body @ kin0.R_spatial_body.T)
    # the roll about the tool axis cannot be produced: compare the part orthogonal to it
    axis = kin0.tool_axis_spatial
    want = turn - axis * (turn @ axis)
    got = achieved - axis * (achieved @ axis)
    assert np.linalg.norm(got - want) < 0.05 * np.linalg.norm(want)
    assert np.linalg.norm(kin1.p_spatial_tip - kin0.p_spatial_tip) < 0.05e-3


def pointing_after_roll_then_tilt(roll_deg: float, seconds: float = 4.5) -> float:
    """Roll the stylus about the tool axis by ``roll_deg`` over 1 s, then tilt it 10 deg over 1 s;
    returns the angle (deg) between the tool axis and the asked one ``seconds`` after engaging."""
    import pinocchio as pin

    # the controller's own claim, so the robot is its URDF here (with the calibration error on, a roll
    # about the true axis is a roll about an axis 0.2 deg off the controller's, which the
    # roll-then-tilt scenario makes about the controller's axis)
    soft = ("sim.eye.sclera_stiffness_N_m=1e-6", "sim.eye.retina_stiffness_N_m=1e-6", "sim.calibration.enabled=false")
    r = rig(Mode.TELEOPERATION, *soft)
    kin, _ = r.world.truth()
    z0 = kin.R_spatial_body[:, 2].copy()
    tilt_axis = np.cross(z0, [0.0, 0.0, 1.0])
    tilt_axis /= np.linalg.norm(tilt_axis)
    roll, tilt = np.radians(roll_deg), np.radians(10.0)

    def rotation(t):
        rolled, tilted = min(t / 1.0, 1.0), min(max(t - 1.5, 0.0) / 1.0, 1.0)
        return pin.log3(pin.exp3(tilt_axis * tilt * tilted) @ pin.exp3(z0 * roll * rolled))

    leader = ScriptedLeader(lambda t: np.zeros(3), engage_at=0.01, rotation=rotation)
    run_leader(r, leader, seconds)
    kin, _ = r.world.truth()
    asked = pin.exp3(tilt_axis * tilt) @ z0
    return float(np.degrees(np.arccos(np.clip(kin.R_spatial_body[:, 2] @ asked, -1.0, 1.0))))


@pytest.mark.slow
@pytest.mark.parametrize("roll_deg", [0.0, 90.0, 150.0])
def test_stylus_roll_never_turns_the_pointing(roll_deg):
    """SHER cannot roll the tool: a roll of the stylus must not enter the orientation error. It used
    to eat the rate limit and bend the error: 2.2 deg (90 deg roll) and 3.7 deg (150) off after 6 s."""
    assert pointing_after_roll_then_tilt(roll_deg) < 0.2


def test_swing_is_the_smallest_rotation_between_the_axes():
    import pinocchio as pin

    from follower.teleoperation import swing

    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b = rng.normal(size=(2, 3))
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        r = np.array(swing(*a, *b))
        assert abs(r @ a) < 1e-12  # no twist about a
        assert np.allclose(pin.exp3(r) @ a, b, atol=1e-9)
        assert np.linalg.norm(r) == pytest.approx(np.arccos(np.clip(a @ b, -1, 1)), abs=1e-9)
    assert swing(0, 0, 1, 0, 0, 1) == (0.0, 0.0, 0.0)
    r = np.array(swing(0, 0, 1, 0, 0, -1))
    assert np.allclose(pin.exp3(r) @ [0, 0, 1], [0, 0, -1], atol=1e-9)
