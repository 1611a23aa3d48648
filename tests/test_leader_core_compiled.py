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
from leader.core import DEVICE_SETTLE_NS, LeaderCore, make_leader_core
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
    transmitting, says why, and once the device has been good for DEVICE_SETTLE_NS with the button still
    held, a new epoch begins at zero."""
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
    settled = 3 * MS + DEVICE_SETTLE_NS
    for t in range(4 * MS, settled, 10 * MS):
        out = core.step(t, DeviceSample(t * 1e-9, np.array([3e-3, 0.0, 0.0]), R, True, False))
        assert not out.transmitting and out.events == () and out.servo.dp == (0.0, 0.0, 0.0)
    out = core.step(settled, DeviceSample(settled * 1e-9, np.array([3e-3, 0.0, 0.0]), R, True, False))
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


def _engaged(cls, scale=None):
    core = cls(load_config().leader, "L", epoch_base=1000)
    if scale is not None:
        core.request_scale(scale)
    R = pin.exp3(np.array([0.1, -0.2, 0.3]))
    core.step(0, DeviceSample(0.0, np.zeros(3), R, True, False))
    out = core.step(MS, DeviceSample(0.001, np.array([1e-4, 0.0, 0.0]), R, True, False))
    assert out.transmitting
    return core, R, out


GLITCHES = {  # found by review: each ended the leader's loop (InvalidInput from ServoCr) or was sent as one jump
    "6 cm position jump": lambda p, R: (p + np.array([0.06, 0.0, 0.0]), R),
    "3 m position jump": lambda p, R: (p + np.array([3.0, 0.0, 0.0]), R),
    "position 1e300": lambda p, R: (np.array([1e300, 0.0, 0.0]), R),
    "orientation transposed": lambda p, R: (p, R.T.copy()),
    "2 cm jump (4 mm at the scale: within one sample's bound)": lambda p, R: (p + np.array([0.0, 0.02, 0.0]), R),
}


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
@pytest.mark.parametrize("glitch", sorted(GLITCHES))
def test_a_device_glitch_moves_nothing_and_never_ends_the_loop(cls, glitch):
    """One glitched sample from the driver (OpenHaptics passes the transform unchecked): refused as a
    device sample, with no motion; the release sample can still be built; after the glitch the device
    settles and a new epoch begins at zero, so nothing jumps on recovery either."""
    core, R, out = _engaged(cls)
    epoch, cp = out.servo.epoch, out.servo.cp
    p = np.array([1e-4, 0.0, 0.0])
    bad_p, bad_R = GLITCHES[glitch](p, R)
    out = core.step(2 * MS, DeviceSample(0.002, bad_p, bad_R, True, False))
    assert not out.transmitting and not out.servo.engaged
    assert out.servo.dp == (0.0, 0.0, 0.0) and np.abs(out.servo.dr).max() < 1e-12 and out.servo.cp == cp
    assert [(e.kind.value, e.cause) for e in out.events] == [("release", "device")]
    assert "further than a hand can" in out.events[0].text
    assert core.release_sample(2 * MS) is None  # (not transmitting: nothing to release, nothing raised)
    t = 3 * MS
    while t < 2 * MS + DEVICE_SETTLE_NS:
        out = core.step(t, DeviceSample(t * 1e-9, p, R, True, False))
        assert not out.transmitting and out.servo.dp == (0.0, 0.0, 0.0)
        t += 5 * MS
    out = core.step(t, DeviceSample(t * 1e-9, p, R, True, False))
    assert out.transmitting and out.servo.epoch == epoch + 1 and out.servo.cp == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
def test_a_device_that_stays_where_it_jumped_resumes_from_there_without_a_jump(cls):
    """A driver that re-homes: the first sample at the new place is refused, the next ones are near it."""
    core, R, out = _engaged(cls)
    p = np.array([0.05, 0.0, 0.0])
    t = 2 * MS
    out = core.step(t, DeviceSample(t * 1e-9, p, R, True, False))
    assert not out.transmitting and out.events[0].cause == "device"
    while not out.transmitting:
        t += MS
        out = core.step(t, DeviceSample(t * 1e-9, p, R, True, False))
        assert t <= 2 * MS + DEVICE_SETTLE_NS + MS
    assert out.servo.cp == (0.0, 0.0, 0.0) and out.servo.dp == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
def test_motion_beyond_what_a_sample_may_carry_is_refused_not_raised(cls):
    """At scale 1, a hand that moves steadily (every sample plausible) 0.6 m from where it engaged would
    make cp pass the wire's 0.5 m bound: ServoCr raised and the leader stopped. The core refuses the
    sample instead, and the last sample sent stays the motion's state."""
    core = cls(load_config().leader, "L", epoch_base=1000)
    core.request_scale(1.0)
    R = np.eye(3)
    out, t, x = None, 0, 0.0
    sent = []
    while x < 0.6:
        out = core.step(t, DeviceSample(t * 1e-9, np.array([x, 0.0, 0.0]), R, True, False))
        sent.append(out.servo)
        if not out.transmitting and t > 0:
            break
        t += MS
        x += 2e-3  # 2 m/s: within a hand's speed
    assert not out.transmitting and [e.cause for e in out.events] == ["device"]
    assert "more than one servo_cr sample may carry" in out.events[0].text
    assert max(abs(s.cp[0]) for s in sent) <= 0.5 and out.servo.dp == (0.0, 0.0, 0.0)
    assert out.servo.cp == sent[-2].cp  # the last sample sent


ODD_SAMPLES = {
    "p (3,1)": (np.zeros((3, 1)), np.eye(3)), "p (4,)": (np.zeros(4), np.eye(3)),
    "R (9,)": (np.zeros(3), np.eye(3).reshape(9)), "R (3,3,1)": (np.zeros(3), np.eye(3).reshape(3, 3, 1)),
    "complex": (np.zeros(3, dtype=complex), np.eye(3, dtype=complex)),
    "str": (np.array(["0", "0", "0"]), np.eye(3).astype(str)),
    "object str": (np.array(["0", "0", "0"], dtype=object), np.eye(3).astype(object)),
    "masked": (np.ma.masked_array(np.zeros(3), mask=[1, 0, 0]), np.eye(3)),
    "longdouble": (np.zeros(3, dtype=np.longdouble), np.eye(3, dtype=np.longdouble)),
    "int": (np.zeros(3, dtype=int), np.eye(3, dtype=int)),
    "float16": (np.zeros(3, dtype=np.float16), np.eye(3, dtype=np.float16)),
    "big-endian": (np.zeros(3, dtype=">f8"), np.eye(3, dtype=">f8")),
    "list": ([0.0, 0.0, 0.0], np.eye(3)),
    "None": (None, np.eye(3)),
}  # fmt: skip


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
@pytest.mark.parametrize("odd", sorted(ODD_SAMPLES))
def test_odd_containers_and_types_are_refused_by_both_cores_never_raised(cls, odd):
    """Found by review: the compiled core raised on shapes the reference refused, and the device check
    itself raised on complex, string and masked arrays."""
    core, R, out = _engaged(cls)
    p, R_odd = ODD_SAMPLES[odd]
    out = core.step(2 * MS, DeviceSample(0.002, p, R_odd, True, False))
    assert not out.transmitting and out.servo.dp == (0.0, 0.0, 0.0) and out.events[0].cause == "device"


@pytest.mark.parametrize("cls", [LeaderCore, CompiledLeaderCore])
def test_a_flickering_device_is_said_once_and_moves_nothing(cls):
    """Good and bad samples in turn for 3 s: a new epoch every 2 ms and a log line pair each before; now
    one refusal is said, and the device must be good for DEVICE_SETTLE_NS before motion resumes."""
    core, R, out = _engaged(cls)
    events = []
    for i in range(3000):
        t = (2 + i) * MS
        bad = i % 2 == 0
        out = core.step(t, DeviceSample(t * 1e-9, np.zeros(3), np.zeros((3, 3)) if bad else R, True, False))
        events += out.events
        assert not out.transmitting and out.servo.dp == (0.0, 0.0, 0.0)
    assert [(e.kind.value, e.cause) for e in events] == [("release", "device")]


def _near(rng, p0, R0, previous, t_ns):
    """A device pose near one of the device checks' bounds, or past it, in one of the forms a driver gives;
    a jump is from the ``previous`` pose the core holds (t_ns, p, R), just under or over the bound of its dt."""
    kind = rng.integers(8)
    p, R = p0.copy(), R0.copy()
    dt = min(max((t_ns - previous[0]) * 1e-9, 0.0), 0.01) if previous is not None else 0.0
    if kind == 0:  # orthonormality at the tolerance: one row scaled by 1 +- about 5e-7 (|dot - 1| about 1e-6)
        R[rng.integers(3)] *= 1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(4.9e-7, 5.1e-7)
    elif kind == 1 and previous is not None:  # a jump of the bound (3 m/s * dt + 15 mm) +- 1e-4 of it
        d = rng.normal(size=3)
        p = np.array(previous[1]) + d / np.linalg.norm(d) * (3.0 * dt + 0.015) * rng.uniform(0.9999, 1.0001)
        R = np.array(previous[2])
    elif kind == 2 and previous is not None:  # a turn of the bound (40 rad/s * dt + 0.1 rad) +- 1e-4 of it
        w = rng.normal(size=3)
        R = pin.exp3(w / np.linalg.norm(w) * (40.0 * dt + 0.1) * rng.uniform(0.9999, 1.0001)) @ np.array(previous[2])
        p = np.array(previous[1])
    elif kind == 3:
        R = -R  # a reflection
    elif kind == 4:
        p = p.astype(np.float32)
        R = R.astype(np.float32)  # float32: within the float32 rounding of a rotation (about 1e-7)
    elif kind == 5:
        R = np.asfortranarray(R)  # a column-major copy, as some drivers hand over
    elif kind == 6:
        p = np.broadcast_to(p, (3,))  # a read-only view
    return p, R


@pytest.mark.parametrize("seed", range(2))
def test_the_compiled_device_checks_judge_every_pose_near_their_bounds_as_the_reference(seed):
    """The compiled core passes a pose by one kernel call only well inside every bound; at the bounds,
    and for the other forms a driver gives (float32, column-major, read-only), its verdict, words and
    state are the reference's, cycle by cycle."""
    cfg = load_config().leader
    reference, compiled = LeaderCore(cfg, "L", epoch_base=1000), CompiledLeaderCore(cfg, "L", epoch_base=1000)
    rng = np.random.default_rng(seed)
    p, R = np.zeros(3), pin.exp3(np.array([0.2, -0.1, 0.4]))
    refused = 0
    for k in range(8000):
        t_ns = (k + 1000) * MS + int(rng.integers(-400_000, 400_000))  # irregular stamps, 0.2-1.8 ms apart
        p = p + rng.normal(size=3) * 1e-4
        R = pin.exp3(rng.normal(size=3) * 0.003) @ R
        near = rng.random() < 0.04  # (rare: after a refusal the core waits 100 ms before a new epoch)
        sample_p, sample_R = _near(rng, p, R, reference._previous_pose, t_ns) if near else (p.copy(), R.copy())
        device = DeviceSample(t_ns * 1e-9, sample_p, sample_R, rng.random() < 0.97, rng.random() < 0.02)
        a, b = reference.step(t_ns, device), compiled.step(t_ns, device)
        assert a.events == b.events and a.transmitting == b.transmitting, k
        assert (a.servo.epoch, a.servo.engaged, a.servo.dp, a.servo.cp) == (b.servo.epoch, b.servo.engaged,
                                                                            b.servo.dp, b.servo.cp) or np.allclose(
            np.r_[a.servo.dp, a.servo.cp], np.r_[b.servo.dp, b.servo.cp], rtol=0, atol=1e-12), k  # fmt: skip
        assert reference.rejected == compiled.rejected, k
        assert reference._previous_pose[0] == compiled._previous_pose[0], k
        np.testing.assert_array_equal(np.array(reference._previous_pose[2]), np.array(compiled._previous_pose[2]))
        refused = reference.rejected["device"]
    assert refused > 40  # many samples were past a bound, and were refused alike


def test_buttons_of_any_type_never_compile_the_device_check_anew():
    """Found by review: a driver giving its buttons as 0 or None made numba compile a new version of the
    device check inside the control loop (8.8 s for ``engage=0``): a stall the follower's watchdog holds."""
    from leader.core_compiled import device_plainly_good

    core, R, _ = _engaged(CompiledLeaderCore)
    before = len(device_plainly_good.signatures)
    for k, (engage, clutch) in enumerate([(0, 0), (None, None), ("", 0), (1, 0), (np.bool_(True), np.bool_(False))]):
        core.step((3 + k) * MS, DeviceSample((3 + k) * 1e-3, np.zeros(3), R, engage, clutch))
    assert len(device_plainly_good.signatures) == before
