"""The compiled joint checks against the reference, reading by reading: the same faults in the same
words, the same peaks and the same state, over drives that move, stop, stall, jump, freeze and run
away, read on time, late, twice, and across long gaps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.errors import InvalidInput
from follower.reading_health import ReadingHealth
from follower.reading_health_compiled import CompiledReadingHealth
from sim.robot import SimRobot

ARRAYS = ("_v_pred", "_tracking", "_mismatch", "_unchanged", "_q_moved", "_q_rest", "_rest_allow", "_cmd_prev")


def _outcome(health, t, reading, command):
    try:
        health.joints(t, reading, command)
        return None
    except InvalidInput as exc:  # (SensorFault is one)
        return type(exc).__name__, exc.kind, str(exc)


def _same_state(reference, compiled):
    for name in ARRAYS:
        a, b = getattr(reference, name), getattr(compiled, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert np.array_equal(a, b), (name, a, b)
    assert (reference._t_call, reference._t_call_prev, reference._velocity_off) == (
        compiled._t_call, compiled._t_call_prev, compiled._velocity_off)
    assert reference.peaks == compiled.peaks


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_joint_checks_say_what_the_reference_says(config, model, seed):
    rng = np.random.default_rng(seed)
    cfg = config.control.readings
    timeout = config.sim.robot.command_timeout_s
    reference = ReadingHealth(cfg, model.limits, timeout)
    compiled = CompiledReadingHealth(cfg, model.limits, timeout)
    robot = SimRobot(model.limits, config.sim.robot, np.zeros(5))
    t, command = 0.0, np.zeros(5)
    faults = kinds = 0
    seen = set()
    offset = np.zeros(5)
    for k in range(3000):
        roll = rng.random()
        step_ms = 1 if roll < 0.85 else (0 if roll < 0.88 else (int(rng.integers(2, 30)) if roll < 0.98 else 70))
        for _ in range(step_ms):
            robot.advance(1e-3)
            t += 1e-3
        reading = robot.read_joints()
        event = rng.random()
        if event < 0.01:  # a jump of one joint
            offset[rng.integers(5)] += rng.choice([-1, 1]) * 10.0 ** rng.uniform(-5, -3)
        q = reading.q + offset
        if event > 0.995:  # a frozen encoder for a while
            q = getattr(reference, "_last_q", q)
        reference._last_q = q
        q_dot = reading.q_dot + (rng.normal(0, 5e-4, 5) if event > 0.99 else 0.0)
        if rng.random() < 0.02:  # a new command: moving, reversing or stopping
            command = rng.choice([0.0, 1.0, -1.0]) * rng.uniform(0, 0.5, 5) * model.limits.velocity
            robot.command_joint_velocity(command)
        r = replace(reading, q=q, q_dot=q_dot)
        now = t + (rng.uniform(0, 0.004) if rng.random() < 0.01 else 0.0)  # now and then read late
        a, b = _outcome(reference, now, r, command), _outcome(compiled, now, r, command)
        assert a == b, (k, a, b)
        _same_state(reference, compiled)
        if a is not None:
            faults += 1
            seen.add(a[1])
            if a[0] == "SensorFault":  # the core faults; a reset forgets the checks' state
                reference.reset(), compiled.reset()
                offset[:] = 0.0
                kinds += 1
    assert faults > 5 and len(seen) >= 3, seen


def test_the_fbg_and_handle_checks_say_what_the_reference_says(config, model):
    """Random FBG and handle readings, now and then saturated, frozen, stale, from the future or
    disagreeing with each other: the same refusals and faults in the same words, the same filter."""
    from common.readings import FbgReading, WrenchReading

    rng = np.random.default_rng(11)
    cfg, timeout = config.control.readings, config.sim.robot.command_timeout_s
    reference, compiled = ReadingHealth(cfg, model.limits, timeout), CompiledReadingHealth(cfg, model.limits, timeout)
    outcomes = set()
    t = 0.0
    wrench = rng.normal(0, 0.05, 6)
    for k in range(4000):
        t += 1e-3
        roll = rng.random()
        if roll > 0.995:
            wrench = wrench.copy()  # a frozen sensor repeats it
        else:
            wrench = rng.normal(0, 0.05, 6) + (np.array([0, 0, 13.0, 0, 0, 0]) if roll < 0.003 else 0.0)
        fs = -wrench[:2] + (0.3 if 1000 < k < 1100 else 0.0) + rng.normal(0, 1e-3, 2)  # a drifting FBG for a while
        stamp = t - (0.05 if roll < 0.006 else 0.0) + (0.01 if 0.006 < roll < 0.008 else 0.0)
        handle = WrenchReading(t=stamp, wrench_body=wrench)
        fbg = FbgReading(t=t, fs_body=fs, ftip=float(rng.uniform(0, 0.01)), depth=0.01)
        for method, args in (("handle", (t, handle)), ("fbg_against_handle", (t, fbg, handle))):
            results = []
            for health in (reference, compiled):
                try:
                    getattr(health, method)(*args)
                    results.append(None)
                except InvalidInput as exc:
                    results.append((type(exc).__name__, exc.kind, str(exc)))
            assert results[0] == results[1], (k, method, results)
            outcomes.add(results[0] and results[0][1])
        assert np.array_equal(reference._fbg_handle, compiled._fbg_handle)
    assert {None, "handle_saturated", "handle_stale", "handle_future_stamp", "fbg_mismatch"} <= outcomes, outcomes


# ----------------------------------------------------------------- the three readings in one call
def _corrupt(rng, joints, fbg, handle, held):
    """One cycle's readings, now and then broken the ways a backend or a fault breaks them: NaN, out of
    range, the wrong types (lists, ints, bools, float32, numpy scalars, None), stale, future and repeated
    stamps, frozen values, a saturated handle, an FBG drifting off the handle's reaction."""
    roll = rng.random()
    if roll < 0.55:
        return joints, fbg, handle
    which = int(rng.integers(3))
    if roll < 0.75:  # a frozen value (the same reading restamped): the unchanged-value checks
        old = held[which]
        if old is not None:
            new = (joints, fbg, handle)[which]
            restamped = replace(old, t=new.t)
            return tuple(restamped if i == which else r for i, r in enumerate((joints, fbg, handle)))
        return joints, fbg, handle
    bad = [joints, fbg, handle]
    r = bad[which]
    field = {0: ("q", "q_dot"), 1: ("fs_body", "ftip", "depth"), 2: ("wrench_body",)}[which]
    kind = int(rng.integers(13))
    name = field[int(rng.integers(len(field)))]
    value = getattr(r, name)
    if kind == 0:
        value = np.array(value, dtype=float) if isinstance(value, np.ndarray) else value
        if isinstance(value, np.ndarray):
            value = value.copy()
            value[int(rng.integers(len(value)))] = rng.choice([np.nan, np.inf, -np.inf])
        else:
            value = float(rng.choice([np.nan, np.inf]))
        bad[which] = replace(r, **{name: value})
    elif kind == 1:
        scale = rng.choice([5.0, 50.0, 1e3])
        bad[which] = replace(r, **{name: value * scale})
    elif kind == 2:
        bad[which] = replace(r, **{name: value.tolist() if isinstance(value, np.ndarray) else int(value)})
    elif kind == 3:
        bad[which] = replace(r, **{name: value.astype(np.float32) if isinstance(value, np.ndarray) else True})
    elif kind == 4:
        bad[which] = replace(r, t=r.t - rng.choice([0.004, 0.02, 0.2, 2.0]))  # stale, or stamped back
    elif kind == 5:
        bad[which] = replace(r, t=r.t + rng.choice([0.0005, 0.002, 0.05]))  # in the future
    elif kind == 6:
        bad[which] = replace(r, t=rng.choice([int(round(r.t)), np.float64(r.t), np.float32(r.t), True, np.nan]))
    elif kind == 7 and which == 2:
        w = value.copy()
        w[int(rng.integers(6))] = rng.choice([-1, 1]) * rng.uniform(10.0, 19.0)  # saturated, within the range
        bad[which] = replace(r, wrench_body=w)
    elif kind == 8 and which == 1:
        bad[which] = replace(r, fs_body=value + rng.choice([-1, 1]) * rng.uniform(0.02, 0.3, 2))  # off the handle
    elif kind == 9 and isinstance(value, np.ndarray):
        bad[which] = replace(r, **{name: value[:-1]})  # too short
    elif kind == 10 and isinstance(value, np.ndarray):
        bad[which] = replace(r, **{name: value.astype(np.int64)})
    elif kind == 11 and isinstance(value, np.ndarray):
        ro = value.copy()
        ro.setflags(write=False)
        bad[which] = replace(r, **{name: ro})
    elif kind == 12 and isinstance(value, np.ndarray):  # floats the checks refuse (found by review)
        bad[which] = replace(r, **{name: value.astype(rng.choice([np.float16, np.longdouble, ">f8"]))})
    return tuple(bad)


def _cycle(core, inp):
    try:
        return core.step(inp), None
    except Exception as exc:  # noqa: BLE001 - both must raise the same
        return None, (type(exc).__name__, str(exc))


@pytest.mark.parametrize("mode", ["teleoperation", "adaptive-teleoperation", "cooperative", "adaptive-cooperative"])
def test_the_fused_reading_checks_decide_as_the_reference_does(config, model, mode):
    """The compiled core's one call for the three readings against the reference core's checks, on the
    same corrupted readings: the same refusals and faults in the same words, the same counts, states
    and commands, cycle by cycle."""
    from common.modes import Mode
    from follower.core import CycleInput, FollowerCore
    from sim.world import SimWorld

    rng = np.random.default_rng(len(mode))
    m = Mode(mode)
    ours, ref = FollowerCore(model, config, m), FollowerCore(model, config, m, reference=True)
    assert ours._fused_checks and not ref._fused_checks
    world = SimWorld(config.sim, model)
    held = (None, None, None)
    frozen = None
    rejected = set()
    faults = 0
    for k in range(4000):
        joints, fbg, handle = world.read_joints(), world.read_fbg(), world.read_wrench()
        if frozen is None and rng.random() < 0.01:  # a sensor that freezes for a while (a few to 100 cycles)
            which = int(rng.integers(3))
            frozen = which, (joints, fbg, handle)[which], k + int(rng.integers(3, 100))
        if frozen is not None:
            which, value, until = frozen
            new = replace(value, t=(joints, fbg, handle)[which].t)
            joints, fbg, handle = (new if i == which else r for i, r in enumerate((joints, fbg, handle)))
            frozen = None if k >= until else frozen
        readings = _corrupt(rng, joints, fbg, handle, held)
        held = (joints, fbg, handle) if rng.random() < 0.9 else held
        inp = CycleInput(t=world.t, joints=readings[0], fbg=readings[1], handle=readings[2], pedal=k > 50)
        a, ea = _cycle(ours, inp)
        b, eb = _cycle(ref, inp)
        assert ea == eb, k
        if a is None:
            continue
        assert [(e.kind, e.cause, e.text) for e in a.events] == [(e.kind, e.cause, e.text) for e in b.events], k
        assert (a.state, ours.fault_reason, ours.rejected) == (b.state, ref.fault_reason, ref.rejected), k
        assert np.abs(a.q_dot - b.q_dot).max() <= 1e-12, k
        assert (a.fbg is None, a.handle is None, a.kin is None) == (b.fbg is None, b.handle is None, b.kin is None)
        rejected |= set(ours.rejected)
        if a.state.value == "fault":
            faults += 1
            ours.reset_fault(), ref.reset_fault()
        world.command_joint_velocity(a.q_dot)
        slow = (k // 400) % 3 == 2  # now and then a loop that runs every few ms (fewer samples per frozen span)
        for _ in range(int(rng.integers(2, 9)) if slow else 1):
            world.advance(config.control.dt)
    assert faults >= 3, faults
    kinds = {"joints", "fbg", "handle", "joints_stale", "fbg_stale", "handle_stale", "handle_saturated",
             "fbg_frozen", "handle_frozen", "encoder_frozen"}  # fmt: skip
    assert len(rejected & kinds) >= 7, rejected


@pytest.mark.parametrize("dtype", [np.longdouble, np.float16, ">f8"])
def test_a_reading_of_floats_the_checks_do_not_compare_is_refused_not_followed(config, model, dtype):
    """Found by review: a frozen handle wrench delivered as long doubles never looked frozen to the compiled
    core (its packed state rounds to float64), which kept the robot moving on it; Pinocchio misread another
    byte order. Float32 and float64 in the machine's byte order are taken; anything else is refused."""
    from common.modes import Mode
    from follower.core import CycleInput, FollowerCore
    from sim.world import SimWorld

    for reference in (False, True):
        core, world = FollowerCore(model, config, Mode.COOPERATIVE, reference=reference), SimWorld(config.sim, model)
        for _ in range(5):
            j, f, h = world.read_joints(), world.read_fbg(), world.read_wrench()
            core.step(CycleInput(t=world.t, joints=j, fbg=f, handle=h, pedal=True))
            world.advance(config.control.dt)
        h = world.read_wrench()
        out = core.step(CycleInput(t=world.t, joints=world.read_joints(), fbg=world.read_fbg(),
                                   handle=replace(h, wrench_body=h.wrench_body.astype(dtype)), pedal=True))  # fmt: skip
        assert out.handle is None and core.rejected["handle"] == 1 and not out.q_dot.any()
        assert "float32 or float64" in [e.text for e in out.events if e.cause == "handle"][0]
