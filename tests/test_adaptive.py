"""The adaptive sclera force controller on its own, with a spring for the sclera."""

from __future__ import annotations

import numpy as np
import pytest

from follower.adaptive import AdaptiveScleraForce

DT = 1e-3


def spring_run(cfg, stiffness, seconds, start_offset_m, intent=0.0):
    """Integrate x_dot = V(F = k x) on axis x, with y unloaded; returns forces and outputs."""
    ctrl = AdaptiveScleraForce(cfg)
    x = start_offset_m
    forces, outs = [], []
    for k in range(int(seconds / DT)):
        f = stiffness * x
        out = ctrl.step(k * DT, DT, np.array([f, 0.0]), np.array([intent, 0.0]))
        if out.active[0]:
            x += out.velocity_body_xy[0] * DT
        forces.append(f)
        outs.append(out)
    return np.array(forces), outs, ctrl


def test_activates_above_the_threshold_only(config):
    cfg = config.control.adaptive
    forces, outs, _ = spring_run(cfg, 200.0, 0.1, 0.99 * cfg.activation_N / 200.0)
    assert not any(o.active[0] for o in outs)
    forces, outs, _ = spring_run(cfg, 200.0, 0.1, 1.01 * cfg.activation_N / 200.0)
    assert outs[0].active == (True, False)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_brings_the_force_down_along_the_trajectory_to_half_the_threshold(config, sign):
    cfg = config.control.adaptive
    forces, outs, _ = spring_run(cfg, 200.0, 3.0, sign * 0.105 / 200.0)
    # held (the user pushes on): converges to T_s / 2 and never rises above the start
    assert forces[-1] == pytest.approx(sign * cfg.activation_N / 2, abs=2e-3)
    assert (sign * forces <= 0.105 + 1e-9).all()
    tracking = np.array([abs(f - o.f_des[0]) for f, o in zip(forces, outs) if o.active[0]])
    assert tracking[200:].max() < 5e-3


def test_compliance_estimate_is_projected_onto_its_bounds(config):
    cfg = config.control.adaptive
    ctrl = AdaptiveScleraForce(cfg)
    for k in range(5000):  # an absurd force that never follows the trajectory
        out = ctrl.step(k * DT, DT, np.array([2.0, -2.0]), np.zeros(2))
    assert (np.array(out.compliance) >= cfg.compliance_min_m_per_N).all()
    assert (np.array(out.compliance) <= cfg.compliance_max_m_per_N).all()


def test_releases_when_relaxed_or_when_the_user_moves_away(config):
    cfg = config.control.adaptive
    ctrl = AdaptiveScleraForce(cfg)
    ctrl.step(0.0, DT, np.array([0.11, 0.0]), np.zeros(2))
    assert ctrl.active[0]
    # relaxed before min_active_s: still active (hysteresis in time)
    ctrl.step(0.1 * cfg.min_active_s, DT, np.array([0.01, 0.0]), np.zeros(2))
    assert ctrl.active[0]
    ctrl.step(1.1 * cfg.min_active_s, DT, np.array([0.01, 0.0]), np.zeros(2))
    assert not ctrl.active[0]
    # user moving away from the sclera (negative x while F_sx > 0) at 60 mN: released
    ctrl.step(10.0, DT, np.array([0.11, 0.0]), np.zeros(2))
    ctrl.step(10.0 + 1.1 * cfg.min_active_s, DT, np.array([0.06, 0.0]), np.array([-1e-3, 0.0]))
    assert not ctrl.active[0]
    # ... but not while the user pushes further in
    ctrl.step(20.0, DT, np.array([0.11, 0.0]), np.zeros(2))
    ctrl.step(20.0 + 1.1 * cfg.min_active_s, DT, np.array([0.06, 0.0]), np.array([1e-3, 0.0]))
    assert ctrl.active[0]


def test_compliance_estimate_moves_towards_the_truth_on_a_spring(config):
    cfg = config.control.adaptive
    for stiffness in (100.0, 400.0):
        _, outs, ctrl = spring_run(cfg, stiffness, 3.0, 0.105 / stiffness)
        error_before = abs(cfg.compliance_initial_m_per_N - 1 / stiffness)
        assert abs(ctrl.compliance[0] - 1 / stiffness) < 0.5 * error_before
