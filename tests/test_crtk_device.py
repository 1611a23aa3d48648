"""The CRTK device's safety rules (leader/crtk.py CrtkInput), with the real leader core: a stale
pose, a non-ENABLED state or a refused pose disengages, and nothing resumes without a new press."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.ros_messages import typestore
from common.config import load_config
from leader.core import LeaderCore
from leader.crtk import MAX_POSITION_M, CrtkInput, wrench_stamped_cdr

STALE_S = 0.05
Q_ID = (0.0, 0.0, 0.0, 1.0)


class Rig:
    """A CrtkInput driven on a 1 ms virtual clock, feeding the real leader core."""

    def __init__(self) -> None:
        self.input = CrtkInput(STALE_S)
        self.core = LeaderCore(load_config(["leader.scale=0.5"]).leader, "crtk", epoch_base=0)
        self.t = 0.0
        self.stamp = 1_000_000_000
        self.x = 0.0

    def pose(self, x=None, q=Q_ID, stamp=None):
        if x is not None:
            self.x = x
        self.stamp += 1_000_000
        return self.input.on_pose(self.t, self.stamp if stamp is None else stamp, "base", (self.x, 0.0, 0.0), q)

    def step(self, n=1, poses=True):
        out = None
        for _ in range(n):
            self.t += 0.001
            if poses:
                self.pose()
            out = self.core.step(round(self.t * 1e9), self.input.sample(self.t))
        return out

    def ready(self):
        self.input.on_operating_state("ENABLED")
        self.input.on_operator_present(True)
        return self.step(5)


def test_an_enabled_fresh_device_with_the_operator_present_engages_and_is_scaled():
    rig = Rig()
    out = rig.ready()
    assert out.transmitting
    rig.pose(x=0.004)
    out = rig.step()
    assert out.servo.cp[0] == pytest.approx(0.5 * 0.004)


def test_nothing_engages_before_a_pose_and_an_enabled_state():
    rig = Rig()
    rig.input.on_operator_present(True)
    assert not rig.step(5, poses=False).transmitting  # no pose at all
    assert rig.input.fault(rig.t) == "no measured_cp received"
    assert not rig.step(5).transmitting  # poses, but no operating_state yet
    rig.input.on_operating_state("ENABLED")
    assert not rig.step(5).transmitting  # still held down since the fault: needs a new press
    rig.input.on_operator_present(False)
    rig.input.on_operator_present(True)
    assert rig.step().transmitting


def test_a_stale_pose_disengages_within_the_bound_and_only_a_new_press_resumes():
    rig = Rig()
    assert rig.ready().transmitting
    t_last = rig.t
    for _ in range(round(STALE_S / 0.001) - 1):  # the device goes quiet: younger than the bound, still engaged
        assert rig.step(poses=False).transmitting
    for _ in range(3):
        out = rig.step(poses=False)
        if not out.transmitting:
            break
    assert not out.transmitting and not out.servo.engaged
    assert rig.t - t_last <= STALE_S + 0.002  # within the bound plus a cycle
    assert "stale" in rig.input.fault(rig.t)
    assert not rig.step(20).transmitting  # poses are back, the pedal still held: no resume
    rig.input.on_operator_present(False)
    rig.input.on_operator_present(True)
    assert rig.step().transmitting


def test_a_pose_that_repeats_its_stamp_is_not_fresh():
    rig = Rig()
    assert rig.ready().transmitting
    frozen = rig.stamp
    for _ in range(int(STALE_S / 0.001) + 3):
        rig.t += 0.001
        assert rig.input.on_pose(rig.t, frozen, "base", (0.01, 0, 0), Q_ID) == "not newer than the last"
        out = rig.core.step(round(rig.t * 1e9), rig.input.sample(rig.t))
    assert not out.transmitting
    assert out.servo.cp == (0.0, 0.0, 0.0)  # the frozen stream's pose was never used


@pytest.mark.parametrize("state", ["DISABLED", "PAUSED", "FAULT", "", "enabled"])
def test_an_operating_state_other_than_enabled_disengages(state):
    rig = Rig()
    assert rig.ready().transmitting
    rig.input.on_operating_state(state)
    assert not rig.step().transmitting
    rig.input.on_operating_state("ENABLED")
    assert not rig.step(5).transmitting  # a DISABLED blip between two cycles still needs a new press
    rig.input.on_operator_present(False)
    rig.input.on_operator_present(True)
    assert rig.step().transmitting


BAD_POSES = [
    dict(x=math.nan),
    dict(x=math.inf),
    dict(q=(math.nan, 0.0, 0.0, 1.0)),
    dict(q=(0.0, 0.0, 0.0, 0.0)),
    dict(q=(0.0, 0.0, 0.5, 1.0)),
    dict(x=MAX_POSITION_M * 1.5),
    dict(stamp=0),
]


@pytest.mark.parametrize("bad", BAD_POSES)
def test_a_bad_pose_is_refused_never_used_and_disengages(bad):
    rig = Rig()
    assert rig.ready().transmitting
    before = rig.core.step(round(rig.t * 1e9), rig.input.sample(rig.t)).servo.cp
    x_before = rig.x
    assert rig.pose(**bad) is not None
    rig.x = x_before
    rig.t += 0.001
    out = rig.core.step(round(rig.t * 1e9), rig.input.sample(rig.t))
    assert not out.transmitting
    assert np.isfinite(out.servo.cp).all() and out.servo.cp == before
    assert sum(rig.input.refused.values()) == 1
    assert not rig.step(10).transmitting  # good poses again, but no resume without a new press


@given(x=st.floats(allow_nan=True, allow_infinity=True), qw=st.floats(allow_nan=True, allow_infinity=True))
def test_whatever_pose_arrives_the_core_never_sees_a_non_finite_or_out_of_workspace_one(x, qw):
    rig = Rig()
    rig.ready()
    rig.input.on_pose(rig.t, rig.stamp + 10_000_000, "base", (x, 0.0, 0.0), (0.0, 0.0, 0.0, qw))
    s = rig.input.sample(rig.t)
    assert np.isfinite(s.p_device).all() and np.isfinite(s.R_device).all()
    assert np.linalg.norm(s.p_device) <= MAX_POSITION_M
    assert np.allclose(s.R_device @ s.R_device.T, np.eye(3), atol=1e-9)


def test_clutch_stops_transmitting_and_its_release_starts_a_new_epoch_from_there():
    rig = Rig()
    rig.ready()
    rig.pose(x=0.002)
    rig.step()
    epoch = rig.core.epoch
    rig.input.on_clutch(True)
    rig.pose(x=-0.010)  # the hand re-centres while clutched
    out = rig.step(3)
    assert not out.transmitting
    rig.input.on_clutch(False)
    out = rig.step()
    assert out.transmitting and rig.core.epoch == epoch + 1
    assert out.servo.cp == pytest.approx((0.0, 0.0, 0.0))  # re-anchored: no jump
    rig.pose(x=-0.008)
    assert rig.step().servo.cp[0] == pytest.approx(0.5 * 0.002)


def test_the_servo_cf_wrench_decodes_with_rosbags():
    store = typestore()
    for frame in ("", "MTMR_base", "abc"):
        data = wrench_stamped_cdr(1_700_000_000_123_456_789, frame, (0.1, -0.2, 0.3))
        msg = store.deserialize_cdr(data, "geometry_msgs/msg/WrenchStamped")
        assert data[:4] == b"\x00\x01\x00\x00"
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
        assert msg.header.frame_id == frame
        assert (msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z) == (0.1, -0.2, 0.3)
        assert (msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z) == (0.0, 0.0, 0.0)
        ref = store.types["geometry_msgs/msg/WrenchStamped"]
        assert data == store.serialize_cdr(msg, ref.__msgtype__)
