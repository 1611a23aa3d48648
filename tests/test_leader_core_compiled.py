"""The compiled leader core against the reference, cycle by cycle, and SO(3)'s kernels against Pinocchio.

Seeded operator sessions (a stylus that wanders and turns, up to half a turn from where it was
engaged; engage, clutch and release; scale requests; follower samples with forces, some
implausible, some late, some without a force) go through both cores; every sample sent, force
rendered and event must agree (poses to 1e-12)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from common.config import load_config
from common.messages import FollowerMeasured
from common.readings import DeviceSample
from common.so3_kernel import exp3, log3
from leader.core import LeaderCore, make_leader_core
from leader.core_compiled import CompiledLeaderCore

MS = 1_000_000


def _follower(seq, fs, rot, leader="L"):
    return FollowerMeasured(
        seq, seq * MS, "teleoperation", "following", (0.0,) * 5, (0.0,) * 5, (0.0, 0.0, 0.0), rot, fs,
        None if fs is None else math.hypot(*fs), 0.0, 0.015, (0.0,) * 6, (False, False), (0.0, 0.0), (0.004, 0.004),
        None, leader, 0, None, 0, 0.0, 0, (), None,
    )  # fmt: skip


@pytest.mark.slow  # (seconds of closed-loop runs: CI's full suite runs it, the quick loop does not)
@pytest.mark.parametrize("seed,overrides", [
    (0, []), (1, ["leader.registration_rpy_deg=[10, -20, 90]", "leader.rotation_scale=0.5"]),
    (2, ["leader.rotation_scale=1.0", "leader.scale=1.0"]), (3, ["leader.haptic_gain=3.0", "leader.haptic_max_N=0.2"]),
])  # fmt: skip
def test_the_compiled_leader_core_sends_and_renders_what_the_reference_does(seed, overrides):
    cfg = load_config(overrides).leader
    reference, compiled = LeaderCore(cfg, "L", epoch_base=1000), CompiledLeaderCore(cfg, "L", epoch_base=1000)
    rng = np.random.default_rng(seed)
    p, R = np.zeros(3), np.eye(3)
    engage = clutch = False
    seq = 0
    for k in range(4000):
        t_ns = k * MS
        p = p + rng.normal(size=3) * 2e-4
        R = pin.exp3(rng.normal(size=3) * (0.05 if rng.random() < 0.05 else 0.005)) @ R
        if rng.random() < 0.01:
            engage = not engage
        if rng.random() < 0.01:
            clutch = not clutch
        device = DeviceSample(k * 1e-3, p.copy(), R.copy(), engage, clutch)
        follower = None
        if rng.random() < 0.8:
            seq += 1 if rng.random() < 0.97 else -3  # now and then out of order
            fs = None if rng.random() < 0.05 else tuple(rng.normal(size=2) * (0.05 if rng.random() < 0.95 else 5.0))
            late_ns = int(rng.uniform(0, 200) * MS)
            follower = (_follower(max(seq, 1), fs, tuple(rng.normal(size=3) * 0.5)), t_ns - late_ns)
        scale = float(rng.choice([0.05, 0.2, 0.7])) if rng.random() < 0.003 else None
        a = reference.step(t_ns, device, follower, scale)
        b = compiled.step(t_ns, device, follower, scale)
        for name in ("leader", "epoch", "seq", "t", "t0", "engaged", "scale"):
            assert getattr(a.servo, name) == getattr(b.servo, name), (k, name)
        for name in ("dp", "dr", "cp", "cr"):
            ours, theirs = getattr(b.servo, name), getattr(a.servo, name)
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12, err_msg=f"{k} {name}")
        np.testing.assert_allclose(b.haptic_device, a.haptic_device, rtol=0, atol=1e-12, err_msg=str(k))
        assert a.transmitting == b.transmitting and a.events == b.events and a.echo == b.echo
        assert reference.rejected == compiled.rejected and reference.refused == compiled.refused
    assert reference.epoch > 1010  # the session engaged and clutched many times
    ma, mb = reference.measured(4000 * MS, 1), compiled.measured(4000 * MS, 1)
    np.testing.assert_allclose(mb.haptic, ma.haptic, rtol=0, atol=1e-12)
    assert replace(ma, haptic=None) == replace(mb, haptic=None)


def test_the_default_leader_core_is_compiled_and_the_reference_is_there_on_request():
    cfg = load_config().leader
    assert type(make_leader_core(cfg, "L", 0)) is CompiledLeaderCore
    assert type(make_leader_core(cfg, "L", 0, reference=True)) is LeaderCore


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.1, 1.0, 2.5, 3.0, math.pi - 0.02, math.pi - 1e-3,
                                   math.pi - 1e-6, math.pi])  # fmt: skip
def test_exp3_and_log3_are_pinocchio_s(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 2**32)
    R, w = np.empty((3, 3)), np.empty(3)
    for _ in range(300):
        axis = rng.normal(size=3)
        v = axis / np.linalg.norm(axis) * angle
        exp3(v, R)
        np.testing.assert_allclose(R, pin.exp3(v), rtol=0, atol=1e-15)
        log3(pin.exp3(v), w)
        assert np.linalg.norm(w) <= math.pi + 1e-12
        np.testing.assert_allclose(pin.exp3(w), pin.exp3(v), rtol=0, atol=1e-12)  # the same rotation
        if angle < math.pi - 1e-4:  # (at pi the axis's sign is free)
            # near pi Pinocchio's own formula keeps fewer digits (the rotation check above holds to 1e-12)
            tolerance = 1e-13 if angle <= 3.0 else 1e-11
            np.testing.assert_allclose(w, pin.log3(pin.exp3(v)), rtol=0, atol=tolerance)


BAD_ORIENTATIONS = {
    "zero": np.zeros((3, 3)), "scaled": 1e-3 * np.eye(3), "reflection": np.diag([1.0, 1.0, -1.0]),
    "minus identity": -np.eye(3), "sheared": np.array([[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
    "nan": np.array([[1.0, np.nan, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "inf": np.diag([np.inf, 1.0, 1.0]),
}  # fmt: skip


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
@pytest.mark.parametrize("bad", sorted(BAD_ORIENTATIONS))
def test_a_device_sample_that_is_not_a_pose_sends_no_motion_and_releases(cls, bad):
    """A driver's glitch (a zeroed transform, NaN, a reflection): the logarithm of a matrix that is not a
    rotation is whatever its formula makes of it, up to half a turn. Nothing moves: the core stops
    transmitting, says why, and a good sample with the button still held begins a new epoch at zero."""
    core = cls(load_config().leader, "L", epoch_base=1000)
    R = pin.exp3(np.array([0.1, -0.2, 0.3]))
    core.step(0, DeviceSample(0.0, np.zeros(3), R, True, False))
    out = core.step(MS, DeviceSample(0.001, np.array([1e-3, 0.0, 0.0]), R, True, False))
    assert out.transmitting and out.servo.cp[0] > 0
    epoch, cp = out.servo.epoch, out.servo.cp
    out = core.step(2 * MS, DeviceSample(0.002, np.array([2e-3, 0.0, 0.0]), BAD_ORIENTATIONS[bad], True, False))
    assert not out.transmitting and not out.servo.engaged
    assert out.servo.dp == (0.0, 0.0, 0.0) and np.abs(out.servo.dr).max() < 1e-15 and out.servo.cp == cp
    assert [(e.kind.value, e.cause) for e in out.events] == [("release", "device")]
    assert core.rejected["device"] == 1 and core.measured(2 * MS, 1).p_device == (1e-3, 0.0, 0.0)
    out = core.step(3 * MS, DeviceSample(0.003, np.array([5e-3, 0.0, 0.0]), BAD_ORIENTATIONS[bad], True, False))
    assert not out.transmitting and out.events == ()  # said once
    out = core.step(4 * MS, DeviceSample(0.004, np.array([9e-3, 0.0, 0.0]), R, True, False))
    assert out.transmitting and out.servo.epoch == epoch + 1 and out.servo.cp == (0.0, 0.0, 0.0)  # no jump


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
def test_a_non_finite_stylus_position_sends_no_motion_either(cls):
    core = cls(load_config().leader, "L", epoch_base=1000)
    core.step(0, DeviceSample(0.0, np.zeros(3), np.eye(3), True, False))
    out = core.step(MS, DeviceSample(0.001, np.array([np.nan, 0.0, 0.0]), np.eye(3), True, False))
    assert not out.transmitting and out.servo.dp == (0.0, 0.0, 0.0) and out.events[0].cause == "device"


def test_log3_of_what_is_not_a_rotation_is_nan_and_never_raises():
    out = np.empty(3)
    for name, R in BAD_ORIENTATIONS.items():
        if name == "sheared":  # (its determinant is 1: the core's own check refuses it, above)
            continue
        log3(np.ascontiguousarray(R, dtype=float), out)
        assert np.isnan(out).all(), name


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
def test_an_orientation_just_inside_the_device_check_moves_as_in_the_reference(cls):
    """Found by review: the device check takes an orientation 1e-6 from orthonormal, and the kernel's
    log3 refused anything whose determinant was 1e-6 off; their products compound, so the compiled
    core raised (and the leader stopped) where the reference sent."""
    core = cls(load_config().leader, "L", epoch_base=1000)
    R = pin.exp3(np.array([0.2, 0.1, -0.3])) * (1.0 + 4e-7)  # 8e-7 from orthonormal: taken; det 1 + 1.2e-6
    core.step(0, DeviceSample(0.0, np.zeros(3), R, True, False))
    out = core.step(MS, DeviceSample(0.001, np.array([1e-3, 0.0, 0.0]), R @ pin.exp3(np.array([0.0, 0.0, 0.01])),
                                      True, False))  # fmt: skip
    assert out.transmitting and np.isfinite(out.servo.cr).all() and abs(np.linalg.norm(out.servo.cr) - 0.01) < 1e-5
