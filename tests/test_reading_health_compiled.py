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
