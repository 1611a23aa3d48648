"""The mid-level optimizer: limits hold for any desired twist; without active limits it is
the damped weighted least-squares solution."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.kinematics import JOINT_NAMES
from follower.drive_model import DriveModel
from follower.qp import ClarabelQp, QpBuilder, twist_weights
from follower.qp.compiled import CompiledQp

DT = 1e-3


@pytest.fixture(scope="module", params=["reference", "compiled"])
def qp(request, model, config):
    """Every test of the optimizer runs on the reference (numpy and Clarabel) and on the kernels."""
    if request.param == "reference":
        return ClarabelQp(JOINT_NAMES, model.limits.velocity)
    drive = DriveModel.from_config(config.control.readings, model.limits)
    return CompiledQp(JOINT_NAMES, model.limits, config.qp, DT, drive)


@pytest.fixture(scope="module")
def builder(model, config):
    return QpBuilder(model.limits, config.qp, DT, DriveModel.from_config(config.control.readings, model.limits))


def magnitude():
    """Anything from 1e-12 to 1e6, either sign, or exactly zero."""
    return st.one_of(
        st.just(0.0),
        st.builds(lambda s, e: s * 10.0**e, st.sampled_from([-1.0, 1.0]), st.floats(-12, 6)),
    )


twists = st.lists(magnitude(), min_size=6, max_size=6).map(np.array)
fractions = st.lists(st.floats(-1.02, 1.02), min_size=5, max_size=5).map(np.array)


def configuration(model, fraction):
    """Joint positions across the range; |fraction| > 1 is slightly beyond a soft limit."""
    mid = (model.limits.upper + model.limits.lower) / 2
    half = (model.limits.upper - model.limits.lower) / 2
    return mid + fraction * half


@given(v=twists, fraction=fractions)
def test_applied_joint_rates_respect_every_limit(model, config, qp, builder, v, fraction):
    q = configuration(model, fraction)
    kin = model.kinematics(q)
    problem = builder.build(kin, v)
    result = qp.solve(problem)
    assert result.ok, result.status
    lim = model.limits
    qd = result.q_dot
    assert np.isfinite(qd).all()
    assert (np.abs(qd) <= lim.velocity * (1 + 1e-12)).all()
    assert np.linalg.norm(kin.J_tip_linear_spatial @ qd) <= config.qp.tip_speed_max_m_s * (1 + 1e-9)
    horizon = DT + config.qp.lag_allowance_s
    after = q + qd * horizon
    inside = (q >= lim.lower) & (q <= lim.upper)
    # a joint inside its limits stays inside over the horizon ...
    assert (after[inside] >= lim.lower[inside] - 1e-12).all() and (after[inside] <= lim.upper[inside] + 1e-12).all()
    # ... and one beyond a limit never moves further out
    assert (qd[q > lim.upper] <= 0).all() and (qd[q < lim.lower] >= 0).all()


@given(v=twists, fraction=fractions)
def test_without_active_limits_the_solution_is_damped_weighted_least_squares(model, config, qp, builder, v, fraction):
    q = configuration(model, fraction)
    kin = model.kinematics(q)
    result = qp.solve(builder.build(kin, v))
    if result.active:
        return
    J, w = kin.J_body, twist_weights(config.qp)
    closed = np.linalg.solve(J.T @ np.diag(w) @ J + config.qp.damping * np.eye(5), J.T @ np.diag(w) @ v)
    assert np.abs(result.q_dot - closed).max() <= 1e-6


@given(v=twists, fraction=fractions)
def test_skipping_clarabel_when_no_position_limit_binds_changes_nothing(model, builder, v, fraction):
    """The shortcut (the speed-scaled unconstrained optimum, when strictly inside the position box)
    gives Clarabel's answer. Both optimizers are new for each example, so that neither carries a
    solver built for another problem."""
    problem = builder.build(model.kinematics(configuration(model, fraction)), v)
    qp, clarabel_always = ClarabelQp(JOINT_NAMES, model.limits.velocity), ClarabelQp(JOINT_NAMES, model.limits.velocity)
    clarabel_always.use_shortcut = False
    fast, reference = qp.solve(problem), clarabel_always.solve(problem)
    assert fast.ok and reference.ok
    scale = max(float(np.abs(reference.q_dot).max()), 1e-9)
    assert np.abs(fast.q_dot - reference.q_dot).max() <= 1e-6 * scale + 1e-12
    if fast.status == "Unconstrained":
        assert not any(a.endswith(".position") for a in reference.active)


def test_roll_alone_asks_for_nothing(model, qp, builder):
    kin = model.kinematics(np.zeros(5))
    result = qp.solve(builder.build(kin, np.array([0, 0, 0, 0, 0, 1e3])))
    assert np.abs(result.q_dot).max() < 1e-9 and result.active == ()


def test_active_limits_are_reported_by_name(model, config, qp, builder):
    kin = model.kinematics(np.zeros(5))
    fast = qp.solve(builder.build(kin, np.array([1.0, 0, 0, 0, 0, 0])))  # 1 m/s along x_B
    assert "tip_speed" in fast.active
    assert fast.tip_speed == pytest.approx(config.qp.tip_speed_max_m_s)
    q = model.limits.upper.copy()
    q[3:] = 0.0  # stages at their upper limits
    at_limit = qp.solve(builder.build(model.kinematics(q), np.array([1e-3, 0, 0, 0, 0, 0])))
    assert "x.upper.position" in at_limit.active
    assert at_limit.q_dot[0] <= 0.0


def test_the_problem_of_a_cycle_can_be_inspected_and_replayed(model, qp, builder):
    kin = model.kinematics(np.array([0.01, -0.02, 0.0, 0.3, -0.2]))
    problem = builder.build(kin, np.array([1e-3, -5e-4, 2e-4, 0.01, 0.0, 0.0]))
    first = qp.solve(problem)
    again = ClarabelQp(JOINT_NAMES, model.limits.velocity).solve(problem)
    assert np.allclose(first.q_dot, again.q_dot, atol=1e-10)
    if not first.active:
        assert np.allclose(first.q_dot, problem.unconstrained_solution(), atol=1e-6)


def tip_and_twist(kin, q_dot):
    return kin.J_tip_linear_spatial @ q_dot, kin.J_body @ q_dot


@given(
    q_dot=st.lists(st.floats(-1, 1), min_size=5, max_size=5).map(np.array).filter(lambda x: np.abs(x).max() > 1e-3),
    size=st.floats(-3, 3),
    fraction=st.lists(st.floats(-0.9, 0.9), min_size=5, max_size=5).map(np.array),
)
def test_speed_limits_shorten_the_motion_along_its_own_direction(model, config, qp, builder, q_dot, size, fraction):
    """Any reachable twist, from 1e-3 to 1e3 times the limits, away from the position limits: the
    applied motion is the asked one times s in [0, 1] (tip velocity and twist within 0.5 deg, in
    fact to rounding), and s is the largest the limits allow (one of them is at its bound)."""
    kin = model.kinematics(configuration(model, fraction))
    wanted = q_dot * model.limits.velocity * 10.0**size
    v = kin.J_body @ wanted
    problem = builder.build(kin, v)
    result = qp.solve(problem)
    assert result.ok and not any(a.endswith(".position") for a in result.active)
    assert 0.0 < result.scale <= 1.0
    tip, twist = tip_and_twist(kin, result.q_dot)
    tip_asked, _ = tip_and_twist(kin, wanted)
    least_squares = problem.free / problem.prescale  # the damped least squares of v, unscaled
    assert np.allclose(result.q_dot, result.scale * least_squares, rtol=1e-9, atol=1e-12 * np.abs(wanted).max())
    cosine = tip @ tip_asked / (np.linalg.norm(tip) * np.linalg.norm(tip_asked))
    assert np.degrees(np.arccos(min(cosine, 1.0))) <= 0.5
    if result.scale < 1.0 - 1e-6:
        assert result.active, "shortened, so some speed limit is at its bound"
    assert not result.violations(problem)


@pytest.mark.parametrize("speed_mm_s", [10.0, 20.0, 50.0])
def test_a_fast_lateral_relief_never_moves_the_tip_along_the_shaft(model, config, qp, builder, speed_mm_s):
    """A pure lateral velocity of the shaft (the adaptive relief) of 20 or 50 mm/s: with the tip speed
    limit binding it gave -0.75 / -1.21 mm/s along the tool axis (deeper insertion); now ~0."""
    from common.phantom import place_eye

    _, q0 = place_eye(model, config.sim.eye, config.sim.start)
    kin = model.kinematics(q0)
    result = qp.solve(builder.build(kin, np.array([-speed_mm_s * 1e-3, 0, 0, 0, 0, 0])))
    assert "tip_speed" in result.active
    tip = kin.R_spatial_body.T @ kin.J_tip_linear_spatial @ result.q_dot  # in {B}
    assert abs(tip[2]) < 1e-7 and abs(tip[1]) < 1e-7
    assert tip[0] == pytest.approx(-config.qp.tip_speed_max_m_s, rel=1e-6)


@pytest.mark.parametrize("speed_mm_s", [6.0, 8.0, 10.0])
def test_a_fast_spatial_move_never_turns_towards_the_retina(model, config, qp, builder, speed_mm_s):
    """8 mm/s of tip motion along x_S asked: the tip went -0.55 mm/s along z_S (towards the retina)."""
    from common.phantom import place_eye

    _, q0 = place_eye(model, config.sim.eye, config.sim.start)
    kin = model.kinematics(q0)
    R = kin.R_spatial_body
    v_tip = np.array([speed_mm_s * 1e-3, 0, 0])
    v = np.concatenate([R.T @ v_tip, np.zeros(3)])  # no rotation: the handle moves as the tip
    result = qp.solve(builder.build(kin, v))
    tip = kin.J_tip_linear_spatial @ result.q_dot
    assert np.abs(tip[1:]).max() < 1e-7  # 0.1 um/s: the damping's bias, against 0.55 mm/s
    assert tip[0] == pytest.approx(config.qp.tip_speed_max_m_s, rel=1e-6)


def test_a_binding_bound_that_clarabel_stops_short_of_is_still_found(model, builder):
    """The x stage at its upper position limit and a small tilt asked: the optimum holds x at 0 m/s.
    Clarabel stopped 1.2e-6 m/s inside that bound (outside the at-bound tolerance), with the tilt
    rate 10x off; the bound the unconstrained optimum breaks is now tried as active."""
    q = configuration(model, np.array([1.0, 0.0, 0.0, 0.0, 0.5]))
    problem = builder.build(model.kinematics(q), np.array([0, 0, 0, 0, 1e-6, 0.0]))
    result = ClarabelQp(JOINT_NAMES, model.limits.velocity).solve(problem)
    assert "x.upper.position" in result.active and result.q_dot[0] == problem.upper[0] == 0.0
    H, g = problem.H, problem.g
    exact = np.linalg.solve(H[1:, 1:], g[1:])  # the reduced KKT system with x fixed at 0
    assert np.abs(result.q_dot[1:] - exact).max() <= 1e-12
    assert (H @ result.q_dot - g)[0] <= 1e-12  # the bound's multiplier has the right sign


def _one_joint_at_a_limit(model, rng):
    lim = model.limits
    q = lim.lower + (lim.upper - lim.lower) * rng.uniform(0.1, 0.9, 5)
    j = rng.integers(5)
    q[j] = lim.upper[j] if rng.random() < 0.5 else lim.lower[j]
    return q


def test_a_joint_at_its_limit_never_turns_lateral_motion_into_insertion(model, qp, builder):
    """With a stage at its position limit, a lateral motion of the shaft (the relief in hold,
    or an operator's) went up to 1.2 mm/s into the eye: the other joints' least-squares answer
    bought lateral motion with insertion. Now no answer goes further into the eye than the asked
    motion does, across 4000 configurations (the review's search)."""
    rng = np.random.default_rng(1)
    worst, held_back = 0.0, 0
    for _ in range(4000):
        kin = model.kinematics(_one_joint_at_a_limit(model, rng))
        a, speed = rng.uniform(0, 2 * np.pi), 10 ** rng.uniform(-4, -2)
        problem = builder.build(kin, np.array([speed * np.cos(a), speed * np.sin(a), 0, 0, 0, 0]))
        result = qp.solve(problem)
        assert result.ok and not result.violations(problem), result.violations(problem)
        inserting = -kin.R_spatial_body[:, 2] @ (kin.J_tip_linear_spatial @ result.q_dot)
        worst = max(worst, inserting - problem.insertion_allowed)
        held_back += "insertion" in result.active
    assert worst <= 1e-12, f"{1e3 * worst:.4f} mm/s into the eye beyond the asked motion"
    assert held_back > 0  # the search does reach the cases (without the bound: 1.2 mm/s)


def test_held_back_answers_keep_what_lateral_motion_they_can(model, qp, builder):
    """The bound moves the box answer only as far as needed towards the direction-keeping one:
    the result is on the insertion bound, in the box, and no slower laterally than s x0."""
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(4000):
        kin = model.kinematics(_one_joint_at_a_limit(model, rng))
        a = rng.uniform(0, 2 * np.pi)
        problem = builder.build(kin, np.array([3e-3 * np.cos(a), 3e-3 * np.sin(a), 0, 0, 0, 0]))
        result = qp.solve(problem)
        if "insertion" not in result.active:
            continue
        checked += 1
        assert float(problem.insertion @ result.q_dot) == pytest.approx(problem.insertion_allowed, abs=1e-12)
        assert (result.q_dot >= problem.lower - 1e-15).all() and (result.q_dot <= problem.upper + 1e-15).all()
    assert checked > 10


def test_in_hold_the_relief_at_a_stage_limit_does_not_push_the_tip_into_the_eye(model, config):
    """Adaptive cooperative, pedal released (hold), the z stage at its upper limit, a 150 mN
    sclera load: the relief asks pure lateral motion; the tip went 1.2 mm/s (0.42 mm over
    0.35 s) towards the retina."""
    from common.modes import Mode
    from common.readings import FbgReading, JointReading, WrenchReading
    from follower.core import CycleInput, FollowerCore

    dt = config.control.dt
    core = FollowerCore(model, config, Mode.ADAPTIVE_COOPERATIVE)
    rng = np.random.default_rng(0)
    q = np.array([-0.02646, 0.02429, model.limits.upper[2], -0.16088, 0.45279])
    qd = np.zeros(5)
    u = -np.array([0.5574, 0.8302])  # the load's direction
    worst, travelled, relieved = 0.0, 0.0, 0.0
    for k in range(400):
        t = k * dt
        fs = (0.0 if k < 50 else 0.15) * u + rng.normal(0, 5e-4, 2)
        out = core.step(CycleInput(
            t=t, joints=JointReading(t=t, q=q.copy(), q_dot=qd.copy()),
            fbg=FbgReading(t=t, fs_body=fs, ftip=0.0, depth=0.015),
            handle=WrenchReading(t=t, wrench_body=rng.normal(0, 1e-3, 6)), pedal=k < 20,
        ))  # fmt: skip
        qd = out.q_dot
        if out.kin is not None and qd.any():
            v = out.kin.J_tip_linear_spatial @ qd
            inserting = -out.kin.R_spatial_body[:, 2] @ v
            worst = max(worst, inserting)
            travelled += inserting * dt
            relieved += float(-(out.kin.R_spatial_body[:, :2] @ u) @ v) * dt  # along -u: away from the load
        q = q + qd * dt
    assert out.state.value == "hold"
    assert worst <= 1e-9, f"{1e3 * worst:.3f} mm/s into the eye"
    assert travelled <= 1e-9
    assert relieved > 0.0  # the relief still moves the shaft away from the load


def test_from_rest_the_command_ramps_up_along_its_own_direction(model, config, qp, builder):
    """The robot's loop limits each joint's acceleration on its own; a relief commanded at once bent
    into the shaft while x and z caught up (0.44 mm/s of insertion at a 0.5 N load). The command now
    leads the measured joint velocities by no more than the loop takes without clipping, always along
    the answer; braking that does not bend the motion is not delayed. (Here the robot follows the
    command exactly.)"""
    from common.phantom import place_eye

    _, q0 = place_eye(model, config.sim.eye, config.sim.start)
    kin = model.kinematics(q0)
    v = np.array([-0.05, 0, 0, 0, 0, 0])
    full = qp.solve(builder.build(kin, v))
    previous = np.zeros(5)
    step = (
        np.where(model.limits.prismatic, config.qp.accel_limit_m_s2, config.qp.accel_limit_rad_s2)
        * config.qp.lag_allowance_s
    )
    for _ in range(30):
        result = qp.solve(builder.build(kin, v, previous))
        q_dot = result.q_dot
        assert np.all(np.abs(q_dot) - np.abs(previous) <= step * (1 + 1e-9))
        assert abs(q_dot @ full.q_dot - np.linalg.norm(q_dot) * np.linalg.norm(full.q_dot)) <= 1e-12
        previous = q_dot
    assert np.allclose(previous, full.q_dot) and "acceleration" not in result.active
    back = qp.solve(builder.build(kin, -v, previous))  # reversing straight back: braking is not delayed
    assert np.allclose(back.q_dot, -full.q_dot)


TURNS = {  # (motion before, motion after): body twists, both lateral or pivoting (asking no insertion)
    "reverse x_B": ([0.005, 0, 0, 0, 0, 0], [-0.005, 0, 0, 0, 0, 0]),
    "x_B to y_B": ([0.005, 0, 0, 0, 0, 0], [0, 0.005, 0, 0, 0, 0]),
    "pivot reverse": ([0.004, 0, 0, 0, 0.04, 0], [-0.004, 0, 0, 0, -0.04, 0]),
    "y_B to -x_B": ([0, 0.005, 0, 0, 0, 0], [-0.005, 0, 0, 0, 0, 0]),
    # a stop (nothing asked; the core sends it through the QP while the joints move): found by review,
    # zero sent straight to the drive braked each joint at its own limit, 0.6 mm/s and 3.9 um into the eye
    "y_B stop": ([0, 0.005, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]),
    "pivot stop": ([0.004, 0, 0, 0, 0.04, 0], [0, 0, 0, 0, 0, 0]),
}
CONFIGURATIONS = [(0, 0, 0, 0, 0), (0, 0, 0, 0.6, 0.6), (0, 0, 0, 0.8, -0.6), (0.01, -0.01, 0.005, -0.7, 0.5)]


@pytest.mark.parametrize("turn", sorted(TURNS))
@pytest.mark.parametrize("q", CONFIGURATIONS)
def test_a_turn_or_reversal_never_bends_the_real_motion_into_the_eye(model, config, qp, builder, turn, q):
    """Found by review: a joint that reversed was left to the drive's own acceleration limit while the
    others followed the new answer at once, and the motion in between pointed into the eye (0.9 mm/s,
    4.5 um at tilt 0.6 rad, roll 0.6 rad; 0.5 mm/s, 7.3 um in a pivot reversal). Driven here through
    the simulated velocity loop (first order, per-joint acceleration limits), the tip's real speed into
    the eye stays at what the asked motions allow (none), and the turn still completes."""
    from sim.robot import SimRobot

    before, after = (np.array(v, dtype=float) for v in TURNS[turn])
    robot = SimRobot(model.limits, config.sim.robot, np.array(q, dtype=float))
    worst = depth = 0.0
    for k in range(1500):
        kin = model.kinematics(robot.q.copy())
        problem = builder.build(kin, before if k < 1000 else after, robot.v.copy())
        robot.command_joint_velocity(qp.solve(problem).q_dot)
        if k >= 1000:
            inserting = float(problem.insertion @ robot.v) - problem.insertion_allowed
            worst = max(worst, inserting)
            depth += max(inserting, 0.0) * DT
        robot.advance(DT)
    assert worst <= 1e-8, f"{1e3 * worst:.3f} mm/s into the eye"  # (rounding: measured at most 1e-11)
    assert depth <= 1e-10, f"{1e6 * depth:.3f} um into the eye"
    kin = model.kinematics(robot.q.copy())
    reached = kin.J_body @ robot.v
    assert np.linalg.norm(reached[:3] - after[:3] * qp.solve(builder.build(kin, after)).scale) < 1e-4
