"""Pinocchio (the loop) against the paper's product of exponentials (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ModelError
from common.kinematics import HANDLE_FRAME, TIP_FRAME, SherModel
from common.poe import load_poe, twist_exp


def random_configurations(model, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(model.limits.lower, model.limits.upper, size=(n, 5))


def body_twist(g_from: np.ndarray, g_to: np.ndarray) -> np.ndarray:
    """(v, w) such that g_to ~ g_from exp(xi^) for a small motion (first order)."""
    d = np.linalg.inv(g_from) @ g_to
    w = np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) / 2.0
    return np.concatenate([d[:3, 3], w])


def test_pinocchio_matches_product_of_exponentials_on_1000_configurations(model):
    poe = load_poe(model.urdf_path)
    for q in random_configurations(model, 1000):
        for frame in (HANDLE_FRAME, TIP_FRAME):
            g_pin, g_poe = model.forward(q, frame), poe.forward(q, frame)
            assert np.abs(g_pin[:3, 3] - g_poe[:3, 3]).max() < 1e-9  # m
            assert np.abs(g_pin[:3, :3] - g_poe[:3, :3]).max() < 1e-9  # rad (small angles)
        kin = model.kinematics(q)
        assert np.abs(kin.J_body - poe.body_jacobian(q)).max() < 1e-9


def test_body_jacobian_matches_finite_differences(model):
    eps = 1e-6
    for q in random_configurations(model, 200, seed=1):
        J = model.kinematics(q).J_body
        for i in range(5):
            dq = np.zeros(5)
            dq[i] = eps
            g_minus, g_plus = model.forward(q - dq), model.forward(q + dq)
            column = body_twist(g_minus, g_plus) / (2 * eps)
            assert np.abs(column - J[:, i]).max() < 1e-6, (q, i)


def test_tip_jacobian_matches_finite_differences(model):
    eps = 1e-6
    for q in random_configurations(model, 100, seed=2):
        J = model.kinematics(q).J_tip_linear_spatial
        for i in range(5):
            dq = np.zeros(5)
            dq[i] = eps
            dp = model.forward(q + dq, TIP_FRAME)[:3, 3] - model.forward(q - dq, TIP_FRAME)[:3, 3]
            assert np.abs(dp / (2 * eps) - J[:, i]).max() < 1e-6


def test_tip_is_on_minus_z_of_the_handle_and_there_is_no_roll(model):
    assert model.tool_length == pytest.approx(0.045)
    for q in random_configurations(model, 50, seed=3):
        kin = model.kinematics(q)
        assert np.allclose(
            kin.p_spatial_tip, kin.p_spatial_body - model.tool_length * kin.tool_axis_spatial, atol=1e-12
        )
        # Five independent joints, and no joint rates give a pure roll about the tool axis.
        assert np.linalg.matrix_rank(kin.J_body) == 5
        roll = np.array([0, 0, 0, 0, 0, 1.0])
        x = np.linalg.lstsq(kin.J_body, roll, rcond=None)[0]
        assert np.linalg.norm(kin.J_body @ x - roll) > 0.5


def test_twist_exp_of_revolute_keeps_the_axis_point_fixed():
    w, point = np.array([0.0, 1.0, 0.0]), np.array([0.1, 0.0, 0.2])
    xi = np.concatenate([-np.cross(w, point), w])
    g = twist_exp(xi, 0.7)
    assert np.allclose(g[:3, :3] @ point + g[:3, 3], point)


def test_urdf_limits_are_read(model):
    lim = model.limits
    assert lim.prismatic.tolist() == [True, True, True, False, False]
    assert np.allclose(lim.upper[:3], 0.05) and np.allclose(lim.velocity[:3], 0.01)
    assert np.allclose(lim.velocity[3:], np.deg2rad(30), atol=1e-4)


def test_missing_or_wrong_model_is_a_clear_error(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        SherModel(tmp_path / "nope.urdf")
    bad = tmp_path / "two.urdf"
    bad.write_text(
        '<robot name="r"><link name="a"/><link name="b"/>'
        '<joint name="j" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="1 0 0"/>'
        '<limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>'
    )
    with pytest.raises(ModelError, match="expects"):
        SherModel(bad)


def test_the_compiled_kinematics_match_pinocchio_and_the_oracle_to_1e_12(model):
    """The cycle's kinematics (the paper's product of exponentials, compiled) against Pinocchio and the
    numpy oracle, within the limits and a fifth beyond each side."""
    from common.poe_kernel import PoeKinematics

    compiled, poe = PoeKinematics(model), load_poe(model.urdf_path)
    rng = np.random.default_rng(3)
    span = model.limits.upper - model.limits.lower
    for q in model.limits.lower + span * rng.uniform(-0.2, 1.2, size=(2000, 5)):
        ours, pin_ = compiled(q), model.kinematics(q)
        for field in ("R_spatial_body", "p_spatial_body", "p_spatial_tip", "J_body", "J_tip_linear_spatial"):
            assert np.abs(getattr(ours, field) - getattr(pin_, field)).max() <= 1e-12, field
        g = poe.forward(q, HANDLE_FRAME)
        assert np.abs(ours.R_spatial_body - g[:3, :3]).max() <= 1e-12
        assert np.abs(ours.p_spatial_body - g[:3, 3]).max() <= 1e-12
        assert np.abs(ours.p_spatial_tip - poe.forward(q, TIP_FRAME)[:3, 3]).max() <= 1e-12
        assert np.abs(ours.J_body - poe.body_jacobian(q, HANDLE_FRAME)).max() <= 1e-12
    first, second = compiled(np.zeros(5)), compiled(np.ones(5) * 0.01)
    assert not np.shares_memory(first.J_body, second.J_body)  # each call's arrays are its own
