"""Faults shaped to slip past the reading checks (found by an adversarial review): a drive
creeping below every rate bound with nothing commanded, a frozen encoder that dithers by a
count, records slower than the resync gap, readings stamped in the future, a stamp that does
not advance while the positions change. Each must fault, with the true (simulated) tip moving
less than 0.1 mm after the fault began."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.config import load_config
from common.errors import ConfigError
from common.modes import Mode
from follower.core import CycleInput
from sim.scripted import ScriptedLeader
from tests.helpers import line, rig, tip

pytestmark = pytest.mark.slow  # seconds of simulation per case

MAX_MOTION_M = 1e-4


def _teleop(reading, seconds: float = 2.0, period: int = 1, path=None):
    """Teleoperation engaged on a scripted leader; ``reading(k, joints, t)`` replaces the joint
    reading of cycle k (None: the true one); records come every ``period`` cycles and are held
    in between. Returns the rig and the true tip position at k = 300 (the fault's start)."""
    r = rig(Mode.TELEOPERATION)
    leader = ScriptedLeader(path or line(np.array([0.0, 0.004, 0.0]), 0.8), engage_at=0.0, leader_id="L1")
    held = p0 = None
    for k in range(int(seconds / r.dt)):
        w = r.world
        if (s := leader.sample(w.t)) is not None:
            r.receive(s)
        if k == 300:
            p0 = tip(r)
        if k % period == 0:
            true = w.read_joints()
            held = reading(k, true, w.t) or true
        out = r.core.step(CycleInput(t=w.t, joints=held, fbg=w.read_fbg(), handle=w.read_wrench(),
                                     servo=tuple(r._newest.values()), pedal=True))  # fmt: skip
        w.power(out.state != "fault")
        w.command_joint_velocity(out.q_dot)
        w.advance(r.dt)
        if out.state.value == "fault":
            break
    return r, p0


def test_a_drive_creeping_below_every_rate_bound_with_nothing_commanded_faults():
    r = rig(Mode.TELEOPERATION, "sim.fault.kind=drive-runaway", "sim.fault.at_s=0.3", "sim.fault.magnitude=0.0002",
            "sim.fault.joint=0")  # fmt: skip
    p0 = None
    for k in range(int(10.3 / r.dt)):  # nobody engaged: idle, zero commanded; 0.2 mm/s is 2 mm in 10 s
        if k == 300:
            p0 = tip(r)
        if r.cycle(None).state.value == "fault":
            break
    assert r.core.fault_reason.startswith("drift_at_rest"), r.core.fault_reason
    assert np.linalg.norm(tip(r) - p0) < MAX_MOTION_M


def test_a_frozen_encoder_dithering_by_one_count_is_still_frozen():
    res = np.array([0.25e-6, 0.25e-6, 0.25e-6, 1e-5, 1e-5])  # one count of each encoder (m, m, m, rad, rad)
    stuck = {}

    def dither(k, true, t):
        if k < 300:
            return None
        stuck.setdefault("j", true)
        return replace(stuck["j"], t=t, q=stuck["j"].q + res * (k % 2), q_dot=np.zeros(5))

    # a 12 um move, then the operator holds still while engaged: the command never decays
    r, p0 = _teleop(dither, seconds=5.3, path=lambda t: np.array([0.0, 12e-6 * min(max(t - 0.3, 0) / 0.2, 1.0), 0]))
    assert r.core.fault_reason.startswith("encoder_frozen"), r.core.fault_reason
    assert np.linalg.norm(tip(r) - p0) < MAX_MOTION_M


@pytest.mark.parametrize("period", [6, 8])
def test_records_slower_than_5_ms_are_still_checked(period):
    """A Galil DMC-41x3 streams its record every 7.8 ms: the checks must run between records."""
    stuck = {}

    def frozen(k, true, t):
        if k < 300:
            return None
        stuck.setdefault("j", true)
        return replace(stuck["j"], t=true.t, q_dot=np.zeros(5))

    r, p0 = _teleop(frozen, period=period)
    assert r.core.state.value == "fault", r.core.fault_reason
    assert np.linalg.norm(tip(r) - p0) < MAX_MOTION_M


@pytest.mark.parametrize("period", [2, 6, 8])
def test_healthy_records_at_those_periods_do_not_fault(period):
    r, _ = _teleop(lambda k, true, t: None, period=period)
    assert r.core.state.value == "following" and r.core.fault_reason is None


def test_a_frozen_reading_stamped_in_the_future_is_refused():
    frozen = {}

    def ahead(k, true, t):
        if k < 300:
            return None
        return frozen.setdefault("j", replace(true, t=true.t + 1.0))

    r, p0 = _teleop(ahead, seconds=1.0)
    assert r.core.rejected["joints_future_stamp"] > 0 and r.core.state.value == "fault"
    assert np.linalg.norm(tip(r) - p0) < MAX_MOTION_M


def test_positions_that_change_under_a_stamp_that_does_not_advance_fault():
    first = {}

    def same_stamp(k, true, t):
        if k < 300:
            return None
        return replace(true, t=first.setdefault("t", true.t))  # the truth, under a stamp stuck at 0.3 s

    r, p0 = _teleop(same_stamp, seconds=1.0)
    assert r.core.state.value == "fault"
    assert r.core.fault_reason.startswith(("joint_stamp", "joints_stale")), r.core.fault_reason
    assert np.linalg.norm(tip(r) - p0) < MAX_MOTION_M


def test_a_resync_gap_within_the_age_bound_is_refused():
    with pytest.raises(ConfigError, match="resync_gap_ms"):
        load_config(["control.readings.resync_gap_ms=5"])
