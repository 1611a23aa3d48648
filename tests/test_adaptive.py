"""The adaptive sclera force controller on its own, with a spring for the sclera."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from follower.adaptive import AdaptiveScleraForce

DT = 1e-3


def spring_run(cfg, stiffness, seconds, start_offset_m, intent=0.0):
    """Integrate x_dot = V(F = k x) on axis x, with y unloaded; returns forces and outputs."""
    ctrl = AdaptiveScleraForce(cfg)
    x = start_offset_m
    forces, outs = [], []
    for k in range(int(seconds / DT)):
        f = stiffness * x
        out = ctrl.step(k * DT, np.array([f, 0.0]), (intent, 0.0))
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
        out = ctrl.step(k * DT, np.array([2.0, -2.0]), (0.0, 0.0))
    assert (np.array(out.compliance) >= cfg.compliance_min_m_per_N).all()
    assert (np.array(out.compliance) <= cfg.compliance_max_m_per_N).all()


def test_releases_when_relaxed_or_when_the_user_moves_away(config):
    cfg = config.control.adaptive
    ctrl = AdaptiveScleraForce(cfg)
    ctrl.step(0.0, np.array([0.11, 0.0]), np.zeros(2))
    assert ctrl.active[0]
    # relaxed before min_active_s: still active (hysteresis in time)
    ctrl.step(0.1 * cfg.min_active_s, np.array([0.01, 0.0]), np.zeros(2))
    assert ctrl.active[0]
    ctrl.step(1.1 * cfg.min_active_s, np.array([0.01, 0.0]), np.zeros(2))
    assert not ctrl.active[0]
    # user moving away from the sclera (negative x while F_sx > 0) at 60 mN: released
    ctrl.step(10.0, np.array([0.11, 0.0]), np.zeros(2))
    ctrl.step(10.0 + 1.1 * cfg.min_active_s, np.array([0.06, 0.0]), np.array([-1e-3, 0.0]))
    assert not ctrl.active[0]
    # ... but not while the user pushes further in, when the law may chase f_d (60 < f_d = 67 mN)
    chasing = AdaptiveScleraForce(replace(cfg, chase=True))
    chasing.step(20.0, np.array([0.11, 0.0]), np.zeros(2))
    chasing.step(20.0 + 1.1 * cfg.min_active_s, np.array([0.06, 0.0]), np.array([1e-3, 0.0]))
    assert chasing.active[0]
    # without chase (the default) a force below f_d is released to the user, not chased
    ctrl.step(20.0, np.array([0.11, 0.0]), np.zeros(2))
    ctrl.step(20.0 + 1.1 * cfg.min_active_s, np.array([0.06, 0.0]), np.array([1e-3, 0.0]))
    assert not ctrl.active[0]


def test_compliance_estimate_moves_towards_the_truth_on_a_spring(config):
    cfg = config.control.adaptive
    for stiffness in (100.0, 400.0):
        _, outs, ctrl = spring_run(cfg, stiffness, 3.0, 0.105 / stiffness)
        error_before = abs(cfg.compliance_initial_m_per_N - 1 / stiffness)
        assert abs(ctrl.compliance[0] - 1 / stiffness) < 0.5 * error_before


forces = st.floats(-0.5, 0.5)
histories = st.lists(
    st.tuples(st.floats(1e-4, 0.05), forces, forces, st.floats(-0.01, 0.01), st.floats(-0.01, 0.01), st.booleans()),
    min_size=1,
    max_size=60,
)


@settings(max_examples=300, deadline=None)
@given(history=histories, chase=st.booleans(), activation=st.sampled_from(["axis", "norm"]))
def test_outside_following_the_law_never_points_into_the_sclera(config, history, chase, activation):
    """Random forces, step lengths, user intents and engage states: whenever the operator is not
    following (and, without chase, also while following), the commanded lateral velocity of the
    shaft at the sclera has V . F_s <= 0: it can only lower |F_s|."""
    ctrl = AdaptiveScleraForce(replace(config.control.adaptive, chase=chase, activation=activation))
    t = 0.0
    for dt, fx, fy, ix, iy, following in history:
        t += dt
        out = ctrl.step(t, np.array([fx, fy]), (ix, iy), following=following)
        vx, vy = out.velocity_body_xy
        if activation == "axis" and not (chase and following):
            assert vx * fx <= 0.0 and vy * fy <= 0.0
        if not (chase and following):
            assert vx * fx + vy * fy <= 0.0


def test_with_chase_the_law_moves_back_into_the_sclera_to_restore_f_d(config):
    """The paper's law (chase): once the force is below f_d it pushes back in; in hold it never does."""
    cfg = replace(config.control.adaptive, chase=True)
    for following, into in ((True, True), (False, False)):
        ctrl = AdaptiveScleraForce(cfg)
        ctrl.step(0.0, np.array([0.105, 0.0]), (0.0, 0.0), following=following)
        out = ctrl.step(0.05, np.array([0.060, 0.0]), (0.0, 0.0), following=following)
        assert out.active[0] and out.f_des[0] > 0.060
        assert (out.velocity_body_xy[0] > 0.0) == into


def test_the_compliance_estimate_integrates_the_time_that_passed(config):
    """The same force history, stepped every 1 ms or every 5 ms: the same estimate (it used to be
    integrated with a fixed step while f_d used the real time)."""
    cfg = config.control.adaptive
    results = []
    for step in (0.001, 0.005):
        ctrl = AdaptiveScleraForce(cfg)
        for k in range(int(0.6 / step) + 1):
            t = k * step
            ctrl.step(t, np.array([0.08 + 0.03 * np.exp(-t / 0.2), 0.0]), (0.0, 0.0), following=False)
        results.append(ctrl.compliance[0])
    assert results[0] != cfg.compliance_initial_m_per_N
    assert results[1] == pytest.approx(results[0], rel=0.02)


def test_norm_activation_bounds_the_norm_of_a_diagonal_load(config):
    """Per axis, a load at 45 deg reaches 141 mN before either component crosses 100 mN; on the norm
    it activates at 100 mN, and the relief points against the force."""
    force = np.array([0.075, 0.075])  # |F| = 106 mN, each component 75 mN
    axis = AdaptiveScleraForce(config.control.adaptive)
    assert axis.step(0.0, force, (0.0, 0.0)).active == (False, False)
    norm = AdaptiveScleraForce(replace(config.control.adaptive, activation="norm"))
    out = norm.step(0.0, force, (0.0, 0.0))
    assert out.active == (True, True)
    out = norm.step(0.001, force, (0.0, 0.0))
    v = np.array(out.velocity_body_xy)
    assert np.linalg.norm(v) > 0 and v @ force / np.linalg.norm(v) / np.linalg.norm(force) == pytest.approx(-1.0)
