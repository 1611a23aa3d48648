"""The compiled optimizer against its references: the active set against Clarabel on 10^4 problems,
its KKT certificate, the fallback to Clarabel, and the compiled follower core against the numpy
core cycle by cycle over every mode, the scenarios, injected faults and an attack on the wire."""

from __future__ import annotations

import numpy as np
import pytest

from common.kinematics import JOINT_NAMES
from common.modes import Mode
from follower.drive_model import DriveModel
from follower.qp import compiled
from follower.qp.active_set import CERTIFIED, BoxSolver, kkt_certified
from follower.qp.compiled import CompiledQp
from follower.qp.reference import ClarabelQp, QpBuilder

DT = 1e-3


@pytest.fixture(scope="module")
def builder(model, config):
    return QpBuilder(model.limits, config.qp, DT, DriveModel.from_config(config.control.readings, model.limits))


def _problems(model, builder, n, seed=0):
    """The optimizer's own box problems: configurations across and just beyond the limits, joints at
    their limits, twists from zero to 100 mm/s; a fifth with a Jacobian column zeroed (rank
    deficient), a tenth at every joint's limit with a twist that breaks every bound."""
    rng = np.random.default_rng(seed)
    lim = model.limits
    mid, half = (lim.upper + lim.lower) / 2, (lim.upper - lim.lower) / 2
    for k in range(n):
        fraction = rng.uniform(-1.02, 1.02, 5)
        if k % 3 == 0:
            fraction[rng.integers(5)] = rng.choice([-1.0, 1.0])
        if k % 10 == 1:  # every joint at a limit
            fraction = rng.choice([-1.0, 1.0], 5)
        kin = model.kinematics(mid + fraction * half)
        if k % 5 == 2:
            J = kin.J_body.copy()
            J[:, rng.integers(5)] = 0.0
            kin = kin._replace(J_body=J)
        v = rng.normal(size=6) * 10.0 ** rng.uniform(-6, -1)
        if k % 10 == 1:  # asks every joint towards the limit it is at
            v = kin.J_body @ (np.sign(fraction) * lim.velocity * 10.0)
        if k % 11 == 0:
            v[:] = 0.0
        yield builder.build(kin, v)


@pytest.mark.slow
def test_the_active_set_agrees_with_clarabel_on_ten_thousand_problems(model, builder):
    """Against Clarabel as the reference optimizer runs it (its interior-point answer polished to the
    exact optimum of its active set), in the variables and objective Clarabel solves (joint rates
    over v_max, objective scaled to order one): objectives within 1e-9 and never worse, solutions
    within 1e-7. Where the polish misses the active set, Clarabel's own answer stands, a little
    inside a bound: then the objective is still within 1e-9, and the reference's answer fails the KKT
    conditions that ours passes (a zero twist, for one: Clarabel stops 3e-5 v_max from the optimum 0)."""
    v_max = model.limits.velocity
    solver = BoxSolver()
    checked = boxed = every_bound = uncertified_reference = 0
    clarabel_failed = []
    for problem in _problems(model, builder, 10_000):
        H, g, (lower, upper) = problem.H, problem.g, problem.box
        code, _ = solver.solve(H, g, lower, upper, problem.free)
        assert code == CERTIFIED, (code, problem)
        x_clarabel, status, _, _ = ClarabelQp(JOINT_NAMES, v_max)._box_least_squares(problem)
        if x_clarabel is None:  # Clarabel found no answer (ours is certified)
            clarabel_failed.append(status)
            continue
        scale = 1.0 / float(np.diag(H) @ v_max**2)

        def objective(x, H=H, g=g, scale=scale):
            return scale * (0.5 * x @ H @ x - g @ x)

        assert objective(solver.x) <= objective(x_clarabel) + 1e-12
        assert abs(objective(solver.x) - objective(x_clarabel)) <= 1e-9
        state = np.where(x_clarabel >= upper, 1, np.where(x_clarabel <= lower, -1, 0)).astype(np.int8)
        tolerance = 1e-10 * max(float(np.abs(g).max()), float(np.abs(H).max() * np.abs(x_clarabel).max()))
        if kkt_certified(H, g, lower, upper, x_clarabel, state, tolerance):
            assert np.abs(solver.x - x_clarabel).max() / v_max.min() <= 1e-7, (solver.x, x_clarabel)
        else:
            uncertified_reference += 1
        checked += 1
        boxed += bool((solver.state != 0).any())
        every_bound += bool((solver.state != 0).all())
    print(f"Clarabel failed {len(clarabel_failed)} ({set(clarabel_failed)}); its answer uncertified "
          f"{uncertified_reference}")  # fmt: skip
    assert checked + len(clarabel_failed) == 10_000 and len(clarabel_failed) < 20
    assert boxed > 2_000 and every_bound > 150
    assert uncertified_reference < 200


def test_the_certificate_refuses_what_is_not_the_optimum():
    H = np.diag([2.0, 1.0, 1.0, 1.0, 1.0])
    g = np.array([4.0, -1.0, 0.5, 0.0, 0.0])  # unconstrained optimum (2, -1, 0.5, 0, 0)
    lower, upper = -np.ones(5), np.ones(5)
    solver = BoxSolver()
    code, _ = solver.solve(H, g, lower, upper, np.linalg.solve(H, g))
    assert code == CERTIFIED
    assert np.array_equal(solver.x, [1.0, -1.0, 0.5, 0.0, 0.0]) and list(solver.state) == [1, -1, 0, 0, 0]
    x, state = solver.x.copy(), solver.state.copy()
    assert kkt_certified(H, g, lower, upper, x, state, 1e-12)
    off = x.copy()
    off[2] += 1e-6  # not stationary in a free joint
    assert not kkt_certified(H, g, lower, upper, off, state, 1e-12)
    wrong = state.copy()
    wrong[2] = 1  # claims a bound it is not at
    assert not kkt_certified(H, g, lower, upper, x, wrong, 1e-12)
    g_pull_in = g.copy()
    g_pull_in[0] = 1.0  # the optimum of x0 is 0.5: the upper bound's multiplier has the wrong sign
    assert not kkt_certified(H, g_pull_in, lower, upper, x, state, 1e-12)
    outside = x.copy()
    outside[0] = 1.0 + 1e-12
    assert not kkt_certified(H, g, lower, upper, outside, state, 1e-3)
    assert not kkt_certified(H, np.full(5, np.nan), lower, upper, x, state, 1e-3)


@pytest.fixture
def compiled_qp(model, config):
    return CompiledQp(JOINT_NAMES, model.limits, config.qp, DT, DriveModel.from_config(config.control.readings,
                                                                                       model.limits))  # fmt: skip


def _boxed_problem(model, builder):
    q = model.limits.upper.copy()
    q[3:] = 0.0
    return model.kinematics(q), np.array([1e-3, 2e-4, 0.0, 0.0, 0.0, 0.0])


def test_an_uncertified_active_set_falls_back_to_clarabel_and_is_counted(model, builder, compiled_qp, monkeypatch):
    kin, v = _boxed_problem(model, builder)
    expected = ClarabelQp(JOINT_NAMES, model.limits.velocity).solve(builder.build(kin, v, np.zeros(5)))
    solve = compiled.qp_step

    def uncertified(*args):
        code, mask, iterations = solve(*args)
        return (compiled.FALLBACK, 0, iterations) if code == compiled.ACTIVE_SET else (code, mask, iterations)

    monkeypatch.setattr(compiled, "qp_step", uncertified)
    result = compiled_qp.step(kin, v, np.zeros(5))
    assert compiled_qp.fallbacks == 1 and "Clarabel" in result.status and result.ok
    assert np.abs(result.q_dot - expected.q_dot).max() <= 1e-12 and result.active == expected.active


def test_a_fallback_answer_that_fails_the_kkt_conditions_is_never_sent(model, builder, compiled_qp, monkeypatch):
    kin, v = _boxed_problem(model, builder)
    monkeypatch.setattr(compiled, "qp_step", lambda *args: (compiled.FALLBACK, 0, 50))
    reference = compiled_qp._reference
    box_least_squares = reference._box_least_squares

    def off_optimum(problem):
        x, status, iterations, at_bound = box_least_squares(problem)
        return x * 0.5, status, iterations, at_bound  # inside the box, but not the optimum

    monkeypatch.setattr(reference, "_box_least_squares", off_optimum)
    result = compiled_qp.step(kin, v, np.zeros(5))
    assert not result.ok and not result.q_dot.any() and "KKT" in result.status
    monkeypatch.setattr(reference, "_box_least_squares", lambda problem: (None, "MaxIterations", 50, None))
    result = compiled_qp.step(kin, v, np.zeros(5))
    assert not result.ok and not result.q_dot.any() and "MaxIterations" in result.status


def test_non_finite_inputs_command_nothing(model, compiled_qp):
    kin = model.kinematics(np.zeros(5))
    for v in (np.full(6, np.nan), np.array([np.inf, 0, 0, 0, 0, 0])):
        result = compiled_qp.step(kin, v, np.zeros(5))
        assert not result.ok and np.array_equal(result.q_dot, np.zeros(5))
    J = kin.J_body.copy()
    J[0, 0] = np.nan
    result = compiled_qp.step(kin._replace(J_body=J), np.ones(6) * 1e-3, np.zeros(5))
    assert not result.ok and not result.q_dot.any()


# ----------------------------------------------------------------- the compiled core against the numpy core
class Twin:
    """Every ``FollowerCore`` made while it is installed runs a reference twin on the same inputs; each
    cycle's outputs are compared. ``counts`` has how many cycles agreed, and the cycles whose answers
    differ beyond rounding, each explained (the reference's box answer was not the exact optimum)."""

    def __init__(self, monkeypatch):
        from follower import core as core_module

        self.cycles = self.moved = 0
        self.explained = []
        cls = core_module.FollowerCore
        init, step, fault = cls.__init__, cls.step, cls.fault
        twin = self

        def __init__(core, *args, reference=False, **kwargs):
            init(core, *args, reference=reference, **kwargs)
            core._twin = None if reference else cls(*args, reference=True, **kwargs)

        def twin_step(core, inp):
            out = step(core, inp)
            if core._twin is not None:
                twin.compare(core, out, step(core._twin, inp))
            return out

        def twin_fault(core, reason, cause="outside"):
            if core._twin is not None:
                fault(core._twin, reason, cause)
            return fault(core, reason, cause)

        monkeypatch.setattr(cls, "__init__", __init__)
        monkeypatch.setattr(cls, "step", twin_step)
        monkeypatch.setattr(cls, "fault", twin_fault)

    def compare(self, core, out, ref):
        self.cycles += 1
        assert (out.state, out.mode, core.fault_reason) == (ref.state, ref.mode, core._twin.fault_reason)
        assert [(e.kind, e.cause) for e in out.events] == [(e.kind, e.cause) for e in ref.events]
        assert (out.qp is None) == (ref.qp is None)
        self.moved += bool(out.q_dot.any())
        difference = float(np.abs(out.q_dot - ref.q_dot).max())
        if difference <= 1e-12 * float(core.model.limits.velocity.max()):
            if out.qp is not None:
                assert set(out.qp.active) ^ set(ref.qp.active) <= {"insertion"}  # a tie at rounding
            return
        # the reference's polish can miss the active set and keep Clarabel's interior answer: then the
        # compiled answer must be the better one, by the reference's own objective
        problem = core._qp.problem()
        x_ref = core._twin._qp.solver._box_least_squares(problem)[0]
        H, g = problem.H, problem.g
        ours, theirs = 0.5 * core._qp.x @ H @ core._qp.x - g @ core._qp.x, 0.5 * x_ref @ H @ x_ref - g @ x_ref
        assert ours <= theirs, (difference, out.qp, ref.qp)
        self.explained.append((out.t, difference))
        # and the outputs agree to the reference's own accuracy
        assert difference <= 1e-4 * float(core.model.limits.velocity.max()), (difference, out.qp, ref.qp)


@pytest.mark.slow
def test_the_compiled_core_matches_the_numpy_core_in_every_scenario_mode_fault_and_attack(config, monkeypatch):
    from common.config import load_config
    from sher_teleop.scenarios import SCENARIOS, run_scenario
    from study.rigs import FollowerNodeRig, NodeRig

    twin = Twin(monkeypatch)
    for name in SCENARIOS:
        run_scenario(config, name)
    for mode in (Mode.TELEOPERATION, Mode.ADAPTIVE_TELEOPERATION):
        rig = NodeRig(config, mode)
        while rig.t < 1.5:
            rig.step()
    for mode in (Mode.COOPERATIVE, Mode.ADAPTIVE_COOPERATIVE):
        rig = FollowerNodeRig(config, mode, hand=lambda t: np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.0]))
        while rig.t < 1.0:
            rig.step()
    faults = ("encoder-freeze", "encoder-jump", "drive-stall", "drive-runaway", "fbg-freeze", "fbg-nan", "loop-stall")
    for fault in faults:
        rig = NodeRig(load_config([f"sim.fault.kind={fault}", "sim.fault.at_s=0.8"]), Mode.ADAPTIVE_TELEOPERATION)
        while rig.t < 1.5:
            rig.step()
    assert twin.cycles > 10_000 and twin.moved > 5_000
    assert len(twin.explained) <= twin.cycles // 1000, twin.explained


@pytest.fixture
def both_qps(model, config):
    from follower.qp.reference import ReferenceQp

    drive = DriveModel.from_config(config.control.readings, model.limits)
    args = (JOINT_NAMES, model.limits, config.qp, DT, drive)
    return CompiledQp(*args), ReferenceQp(*args)


def test_a_pure_rotation_near_two_joint_limits_does_not_divide_by_zero(model, both_qps):
    """Found by review: the insertion bound's share of the way, (allowed - base) / (inserting - base),
    divided by zero when rounding made both ends insert alike (rotation near its upper limit, tilt near
    its lower one, a pure rotation asked): the cycle raised and the follower faulted, in both
    implementations (20 of 40,000 cycles near that configuration)."""
    from common.poe_kernel import PoeKinematics

    q = np.array([0.04999006290486476, -0.04997548804175186, 0.04998548595626638, 0.8724993033434822,
                  -0.6980246538513549])  # fmt: skip
    v = np.array([0.0, 0.0, 0.0, -0.04813721254841005, 0.0, 0.0])
    poe, rng = PoeKinematics(model), np.random.default_rng(0)
    for k in range(4000):
        qq = q if k == 0 else np.clip(q + rng.normal(0, 1e-4, 5), model.limits.lower, model.limits.upper)
        vv = v if k == 0 else np.concatenate([np.zeros(3), rng.normal(size=2) * 0.05, [0.0]])
        for qp in both_qps:
            result = qp.step(poe(qq), vv, None if k % 2 else np.zeros(5))
            assert result.ok and np.isfinite(result.q_dot).all()


def test_a_lateral_motion_at_a_joint_limit_neither_stops_dead_nor_depends_on_rounding(model, both_qps):
    """Found by review: with rotation or tilt exactly at a limit and a few mm/s across the shaft (no
    insertion asked), the insertion bound was decided on speeds of 1e-19 m/s: the command flipped
    between the whole motion and a dead stop (the compiled stopped on 5 % of such cycles, the reference
    on 9 %, and they disagreed on 16 %, by up to 0.3 v_max)."""
    from common.poe_kernel import PoeKinematics

    compiled, reference = both_qps
    poe, rng, lim = PoeKinematics(model), np.random.default_rng(5), model.limits
    for _ in range(3000):
        q = rng.uniform(-0.9, 0.9, 5) * lim.upper
        j = rng.choice([3, 4])
        q[j] = rng.choice([-1, 1]) * lim.upper[j]
        kin = poe(q)
        v = np.zeros(6)
        v[:2] = rng.normal(size=2) * 3e-3
        previous = rng.uniform(-0.3, 0.3, 5) * lim.velocity if rng.random() < 0.5 else np.zeros(5)
        ours, theirs = compiled.step(kin, v, previous), reference.step(kin, v, previous)
        assert ours.q_dot.any() and theirs.q_dot.any()
        assert np.abs(ours.q_dot - theirs.q_dot).max() <= 1e-9 * lim.velocity.max()
