"""Cooperative modes: admittance with a noise deadband, engaged by the pedal."""

from __future__ import annotations

import numpy as np

from common.modes import Mode
from follower.admittance import soft_deadband
from sim.scripted import constant_push
from tests.helpers import rig, tip


def run(r, seconds, pedal=True):
    for _ in range(int(seconds / r.dt)):
        r.cycle(pedal=pedal)


def test_zero_handle_force_gives_no_motion_beyond_one_micrometre_per_second():
    for mode in (Mode.COOPERATIVE, Mode.ADAPTIVE_COOPERATIVE):
        r = rig(mode)
        run(r, 0.2)  # engaged, hand off the handle: only sensor noise
        a = r.trace.arrays()
        assert a["state"][-1] == "following"
        speeds = np.linalg.norm(np.diff(a["tip"], axis=0), axis=1) / r.dt
        assert speeds.max() < 1e-6, speeds.max()
        assert np.abs(a["q_dot_cmd"]).max() == 0.0


def test_a_push_moves_the_handle_along_the_push_and_the_pedal_is_needed():
    r = rig(Mode.COOPERATIVE, hand=constant_push([0.2, 0, 0, 0, 0, 0]))
    start = tip(r)
    run(r, 0.5, pedal=False)
    assert np.linalg.norm(tip(r) - start) < 1e-9  # nothing moves without the pedal
    run(r, 0.5, pedal=True)
    kin, _ = r.world.truth()
    moved_body = kin.R_spatial_body.T @ (tip(r) - start)
    assert moved_body[0] > 2e-4  # along +x_B
    run(r, 0.3, pedal=False)
    assert r.core.state.value == "hold"
    before = tip(r)
    run(r, 0.3, pedal=False)
    assert np.linalg.norm(tip(r) - before) < 1e-7


def test_soft_deadband_is_zero_inside_and_continuous_outside():
    assert not soft_deadband(np.array([0.006, -0.008, 0.0]), 0.01).any()  # |x| = 0.01: inside
    out = soft_deadband(np.array([0.0, 0.03, -0.04]), 0.01)  # |x| = 0.05 -> 0.04, same direction
    assert np.allclose(out, [0.0, 0.024, -0.032])


def test_a_small_oblique_push_moves_along_its_own_direction():
    """A deadband per component turned a push of 12 and 24 mN (deadband 10 mN) into motion at
    2 : 14 instead of 1 : 2 (34 deg off); on the norm the direction is kept."""
    push = np.array([0.012, 0.024, 0, 0, 0, 0])
    quiet = ("sim.handle.force_noise_N=0", "sim.handle.torque_noise_Nm=0", "sim.eye.sclera_stiffness_N_m=1e-6")
    r = rig(Mode.COOPERATIVE, *quiet, hand=constant_push(push))
    run(r, 0.2)
    out = r.cycle(pedal=True)
    v = out.v_user_body[:3]
    cosine = v @ push[:3] / np.linalg.norm(v) / np.linalg.norm(push[:3])
    assert np.degrees(np.arccos(min(cosine, 1.0))) < 2.0


def test_a_pedal_held_into_a_cooperative_mode_does_not_engage_until_pressed_again():
    """Found by a review: a switch from teleoperation (where the pedal is not read) into a
    cooperative mode with the pedal held, or stuck, engaged at once and moved the handle's push
    through, even straight out of a fault with a reset in the same cycle."""
    for via_fault in (False, True):
        r = rig(Mode.TELEOPERATION, hand=constant_push([0.2, 0, 0, 0, 0, 0]))
        run(r, 0.1, pedal=True)  # a foot resting on the pedal while teleoperated
        if via_fault:
            r.core.fault("a fault before the switch (test)")
            assert r.core.reset_fault()
        ok, reason = r.core.request_mode(Mode.COOPERATIVE)
        assert ok, reason
        start = tip(r)
        run(r, 0.3, pedal=True)
        assert r.core.state.value == "idle" and np.linalg.norm(tip(r) - start) < 1e-9
        run(r, 0.05, pedal=False)
        run(r, 0.3, pedal=True)  # released and pressed: now it engages
        assert r.core.state.value == "following" and np.linalg.norm(tip(r) - start) > 1e-5
