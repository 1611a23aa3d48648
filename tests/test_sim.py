"""The simulated world: joint loop, hard stops, encoders, eye physics, sensor noise."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import load_config
from sim.eye import tool_contact
from sim.robot import SimRobot
from sim.world import SimWorld

DT = 1e-3


@pytest.fixture
def world(model, config):
    return SimWorld(config.sim, model)


def test_starts_inserted_through_the_trocar_with_no_sclera_force(world, config):
    kin, contact = world.truth()
    assert contact.depth == pytest.approx(config.sim.start.depth_m, abs=1e-12)
    assert np.linalg.norm(contact.fs_spatial) < 1e-12
    assert np.allclose(contact.sclera_point, world.geometry.trocar_spatial, atol=1e-12)
    # the tip is inside the eye, short of the retina, and the tool points at the centre
    inside = np.linalg.norm(kin.p_spatial_tip - world.geometry.center_spatial)
    assert inside < world.geometry.retina_radius
    to_center = world.geometry.center_spatial - world.geometry.trocar_spatial
    assert np.allclose(-kin.tool_axis_spatial, to_center / np.linalg.norm(to_center))


def test_depth_is_configurable(model):
    w = SimWorld(load_config(["sim.start.depth_m=0.02"]).sim, model)
    assert w.truth()[1].depth == pytest.approx(0.02)


@pytest.mark.parametrize("stiffness", [100.0, 200.0, 400.0])
def test_sclera_force_is_proportional_to_the_lateral_offset_at_the_trocar(model, world, stiffness):
    kin, _ = world.truth()
    axis = kin.tool_axis_spatial
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    offset = 0.4e-3
    c = tool_contact(world.geometry, kin.p_spatial_tip + offset * side, axis, stiffness, 200.0)
    assert np.allclose(c.fs_spatial, stiffness * offset * side, atol=1e-12)
    # moving along the shaft changes depth, not the sclera force
    c = tool_contact(world.geometry, kin.p_spatial_tip - 2e-3 * axis, axis, stiffness, 200.0)
    assert np.linalg.norm(c.fs_spatial) < 1e-12 and c.depth == pytest.approx(0.017)


def test_tip_touching_the_retina_makes_a_tip_force(world):
    kin, _ = world.truth()
    axis = kin.tool_axis_spatial
    g = world.geometry
    # insert until the tip is 0.1 mm beyond the retina along the shaft direction
    distance_to_retina = g.retina_radius + np.linalg.norm(kin.p_spatial_tip - g.center_spatial)
    tip = kin.p_spatial_tip - (distance_to_retina + 1e-4) * axis
    c = tool_contact(g, tip, axis, 200.0, 300.0)
    assert np.linalg.norm(c.ftip_spatial) == pytest.approx(300.0 * 1e-4, rel=1e-3)


def test_body_motion_along_plus_x_raises_the_sclera_force_x(world):
    kin, _ = world.truth()
    moved = kin.p_spatial_tip + 1e-4 * kin.R_spatial_body[:, 0]
    c = tool_contact(world.geometry, moved, kin.tool_axis_spatial, 200.0, 200.0)
    assert (kin.R_spatial_body.T @ c.fs_spatial)[0] == pytest.approx(0.02)


def test_fbg_noise_is_about_half_a_millinewton_rms(world, config):
    samples = np.array([world.read_fbg().fs_body for _ in range(4000)])
    rms = samples.std(axis=0)
    assert np.allclose(rms, config.sim.fbg.force_noise_N, rtol=0.1)
    assert np.abs(samples.mean(axis=0)).max() < 1e-4


def test_handle_sensor_feels_the_sclera_reaction(model, config):
    w = SimWorld(config.sim, model)
    w.robot.q[0] += 1e-3  # shaft pushed along +x
    kin, contact = w.truth()
    force_body = np.mean([w.read_wrench().wrench_body[:3] for _ in range(200)], axis=0)
    assert np.allclose(force_body, -(kin.R_spatial_body.T @ contact.fs_spatial), atol=5e-4)


def test_joint_velocity_loop_is_first_order_with_limits(model, config):
    cfg = config.sim.robot
    robot = SimRobot(model.limits, cfg, np.zeros(5))
    steps = int(round(cfg.velocity_time_constant_s / DT))
    for _ in range(steps):  # a small step: the first-order response, below the acceleration limit
        robot.command_joint_velocity(np.array([0.0005, 0, 0, 0, 0]))
        robot.advance(DT)
    assert robot.v[0] == pytest.approx(0.0005 * (1 - np.exp(-1)), rel=0.02)
    robot = SimRobot(model.limits, cfg, np.zeros(5))
    robot.command_joint_velocity(np.array([0.01, 0, 0, 0, 0]))
    robot.advance(DT)  # a large step: acceleration-limited
    assert robot.v[0] == pytest.approx(cfg.accel_limit_m_s2 * DT)
    applied = robot.command_joint_velocity(np.array([1.0, 0, 0, 0, 0]))
    assert applied[0] == model.limits.velocity[0]  # clipped to the velocity limit


def test_hard_stops_and_encoder_quantisation(model, config):
    cfg = config.sim.robot
    robot = SimRobot(model.limits, cfg, np.zeros(5))
    robot.q[0] = model.limits.upper[0] + cfg.hard_stop_margin_m - 1e-5
    for _ in range(200):
        robot.command_joint_velocity(np.array([0.01, 0, 0, 0, 0]))
        robot.advance(DT)
    assert robot.q[0] == pytest.approx(model.limits.upper[0] + cfg.hard_stop_margin_m)
    assert robot.v[0] == 0.0 and robot.hard_stop_hits > 0
    robot.q[1] = 1.23456789e-3
    reading = robot.read_joints()
    assert reading.q[1] / cfg.encoder_resolution_m == pytest.approx(round(reading.q[1] / cfg.encoder_resolution_m))
    assert abs(reading.q[1] - robot.q[1]) <= cfg.encoder_resolution_m / 2


def test_without_new_commands_the_loop_ramps_to_zero(model, config):
    robot = SimRobot(model.limits, config.sim.robot, np.zeros(5))
    robot.command_joint_velocity(np.array([0.01, 0, 0, 0, 0]))
    for _ in range(100):
        robot.advance(DT)
    assert abs(robot.v[0]) < 1e-6


def test_the_simulated_robot_is_not_the_controllers_urdf(model, config):
    """A calibration error of a lab's size: the true tip within 0.5 mm and the tool axis within 0.5 deg of
    the model's, never exactly on them; none when disabled."""
    from sim.calibration import true_model

    q = np.array([0.01, -0.02, 0.005, 0.3, -0.2])
    nominal = model.kinematics(q)
    for seed in range(5):
        true = true_model(model, config.sim.calibration, seed)
        k = true.kinematics(q)
        error = np.linalg.norm(k.p_spatial_tip - nominal.p_spatial_tip)
        tilt = np.degrees(np.arccos(np.clip(k.tool_axis_spatial @ nominal.tool_axis_spatial, -1, 1)))
        assert 1e-6 < error < 0.5e-3 and 1e-3 < tilt < 0.5
    off = true_model(model, load_config(["sim.calibration.enabled=false"]).sim.calibration, 0).kinematics(q)
    assert np.array_equal(off.p_spatial_tip, nominal.p_spatial_tip)


def test_the_eye_turns_slowly_within_its_bound_and_starts_at_rest(model, config):
    from sim.eye import EyeMotion

    motion = EyeMotion(config.sim.eye_motion, config.sim.seed)
    bound = np.radians(config.sim.eye_motion.amplitude_deg)
    times = np.arange(0.0, 120.0, 0.05)
    angles = np.array([motion.rotation_vector(t) for t in times])
    assert not angles[0].any()
    assert np.abs(angles).max() <= bound + 1e-12 and np.abs(angles).max() > 0.3 * bound
    assert np.abs(np.diff(angles, axis=0)).max() / 0.05 < 4 * np.pi / config.sim.eye_motion.period_s[0] * bound
    world = SimWorld(config.sim, model)
    world.advance(10.0)
    moved = world.eye_now().trocar_spatial - world.geometry.trocar_spatial
    assert 0 < np.linalg.norm(moved) <= np.sqrt(3) * bound * config.sim.eye.radius_m


def test_sclera_damping_and_trocar_friction(model, config):
    """Moving the shaft sideways adds b v to the sclera force; sliding it along the shaft drags the trocar."""
    cfg = load_config(["sim.eye_motion.amplitude_deg=0"]).sim
    world = SimWorld(cfg, model)
    world.truth()
    for _ in range(200):
        world.robot.command_joint_velocity(np.array([0.002, 0, 0, 0, 0]))
        world.advance(DT)
        kin, contact = world.truth()
    lateral = kin.R_spatial_body.T @ contact.fs_spatial
    offset = contact.sclera_point - world.geometry.trocar_spatial
    spring = cfg.eye.sclera_stiffness_N_m * offset
    extra = kin.R_spatial_body.T @ (contact.fs_spatial - spring)
    assert extra[0] == pytest.approx(cfg.eye.sclera_damping_N_s_m * (kin.R_spatial_body.T @ [0.002, 0, 0])[0], rel=0.05)
    assert abs(lateral[0]) > 0
    world = SimWorld(cfg, model)
    world.truth()
    kin, _ = world.truth()
    axis = kin.tool_axis_spatial
    for _ in range(100):  # the stages push the tool in along its axis at 1 mm/s
        world.robot.command_joint_velocity(np.concatenate([-1e-3 * axis, [0.0, 0.0]]))
        world.advance(DT)
        _, contact = world.truth()
    assert contact.f_axial_spatial @ axis == pytest.approx(-cfg.eye.trocar_friction_N, rel=0.01)  # inserting
    wrench = world.tissue_wrench()
    assert (kin.R_spatial_body @ wrench[:3]) @ axis == pytest.approx(cfg.eye.trocar_friction_N, rel=0.05)


def test_fbg_readings_arrive_late_and_drift(model):
    cfg = load_config(["sim.fbg.force_noise_N=0", "sim.fbg.latency_s=0.003", "sim.eye_motion.amplitude_deg=0"]).sim
    world = SimWorld(cfg, model)
    readings, truths = [], []
    world.robot.command_joint_velocity(np.array([0.002, 0, 0, 0, 0]))
    for _ in range(3000):
        kin, contact = world.truth()
        truths.append((world.t, (kin.R_spatial_body.T @ contact.fs_spatial)[:2]))
        readings.append(world.read_fbg())
        world.robot.command_joint_velocity(np.array([0.002 if world.t < 0.2 else 0.0, 0, 0, 0, 0]))
        world.advance(DT)
    by_time = dict((round(t, 6), f) for t, f in truths)
    late = readings[100]
    assert world.t - DT * 2900 - late.t == pytest.approx(cfg.fbg.latency_s, abs=1e-9)
    bias = late.fs_body - by_time[round(late.t, 6)]
    assert 0 < np.abs(bias).max() < 5 * cfg.fbg.bias_drift_N
    drift = readings[-1].fs_body - by_time[round(readings[-1].t, 6)]
    assert np.abs(drift - bias).max() > 0  # it wanders


def test_the_simulated_surgeon_takes_a_follower_sample_with_null_pose(config):
    """A refused joint reading makes q, tip and rot null on the wire (schema 2): the simulated
    hand on the Omni used rot for its roll and crashed the leader (seen as the emulated demo's
    leader exiting); it now waits for the next known pose."""
    from dataclasses import replace

    from sim.omni import OmniOperator
    from tests.test_leader_core import follower

    view = {"m": follower(rot=(0.0, 0.0, 0.0))}
    op = OmniOperator(config, vision=lambda: view["m"], scale=lambda: 0.2, seed=1)
    t = 0.0
    for k in range(3000):  # engaged and moving: then the pose goes null now and then
        t = k * 1e-3
        m = follower(seq=k + 1, rot=(0.0, 0.0, 0.0))
        view["m"] = replace(m, q=None, tip=None, rot=None) if k % 7 == 3 else m
        op.update(t)
    assert np.isfinite(op.R_hand).all() and np.isfinite(op.p_hand).all()
