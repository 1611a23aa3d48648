"""The compiled simulated world against the reference (``sim.world.SimWorld``), step by step.

Both worlds get the same commands, hands, faults, pushes on the eye, power cuts and reading
patterns; every reading and the truth must agree. Positions and kinematics agree to 1e-12. The
forces agree to 1e-12 where the physics is well conditioned; the trocar's friction is not: its
force is smoothed as tanh(depth rate / 0.1 mm/s) with the rate a 1 ms difference, so one ulp of
depth (1e-17 m, the last bit of a different but equally exact kinematics) moves it by 1e-11 N.
With friction on, forces are compared to that conditioning; with it off, to 1e-12.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.config import load_config
from common.kinematics import SherModel
from common.poe_kernel import packed_kinematics, poe_constants
from sim.calibration import true_model
from sim.world import SimWorld, make_world
from sim.world_compiled import CompiledWorld

SCALE = np.array([2e-3, 2e-3, 2e-3, 0.05, 0.05])  # m/s and rad/s: about the drives' limits


def _observe(world, reads: int) -> dict:
    out = {}
    if reads & 1:
        j = world.read_joints()
        out.update(t_joints=j.t, q=j.q, q_dot=j.q_dot)
    if reads & 2:
        f = world.read_fbg()
        out.update(t_fbg=f.t, fs=f.fs_body, ftip=f.ftip, depth=f.depth)
    if reads & 4:
        h = world.read_wrench()
        out.update(t_wrench=h.t, wrench=h.wrench_body)
    if reads & 8:
        kin, contact = world.truth()
        out.update(tip=kin.p_spatial_tip, R=kin.R_spatial_body, J=kin.J_body, J_tip=kin.J_tip_linear_spatial,
                   fs_true=contact.fs_spatial, sclera=contact.sclera_point, ftip_true=contact.ftip_spatial,
                   depth_true=contact.depth, axial=contact.f_axial_spatial, tissue=world.tissue_wrench())  # fmt: skip
    out.update(q_true=world.robot.q, v_true=world.robot.v, t=world.t, stops=world.robot.hard_stop_hits)
    return out


FORCES = ("fs", "ftip", "wrench", "fs_true", "ftip_true", "axial", "tissue")


def _run(config, seed: int, steps: int, hand: bool) -> float:
    """Both worlds through one seeded schedule; returns the largest force difference (N)."""
    model = SherModel()
    hands = []

    def make_hand():
        def wrench(t, world):  # a hand that feels the tissue, as the cooperative surgeon's does
            kin, _ = world.truth()
            felt = world.tissue_wrench()
            return np.concatenate([kin.R_spatial_body.T @ np.array([0.2, -0.1, 0.05]), 0.01 * felt[3:]])

        hands.append(wrench)
        return wrench if hand else None

    reference = SimWorld(config.sim, model, make_hand())
    compiled = CompiledWorld(config.sim, model, make_hand())
    rng = np.random.default_rng(seed)
    worst_force = 0.0
    command = np.zeros(5)
    for k in range(steps):
        event = rng.random()
        if event < 0.05:
            command = rng.normal(size=5) * SCALE * rng.choice([0.1, 1.0, 10.0])  # beyond the limits too
        elif event < 0.06:
            command = np.array([np.nan, 0, 0, 0, 0])  # refused by the drives: zero
        elif event < 0.065:
            command = np.full(5, 1.0)  # into the hard stops
        reads = int(rng.integers(1, 16))
        push = rng.normal(size=3) * 1e-4 if rng.random() < 0.01 else None
        power = bool(rng.random() > 0.01)
        silent = rng.random() < 0.02  # no command this cycle: the drives' timeout
        dts = [1e-3] if rng.random() < 0.8 else list(rng.uniform(1e-4, 2e-3, size=int(rng.integers(1, 4))))
        seen = []
        for world in (reference, compiled):
            if push is not None:
                world.shift_eye(push)
            seen.append(_observe(world, reads))
            world.power(power)
            seen[-1]["applied"] = None if silent else world.command_joint_velocity(command)
            for dt in dts:
                world.advance(dt)
        a, b = seen
        assert a.keys() == b.keys()
        for key in a:
            x, y = a[key], b[key]
            if x is None:
                assert y is None, key
                continue
            diff = float(np.max(np.abs(np.asarray(x, dtype=float) - np.asarray(y, dtype=float)), initial=0.0))
            assert np.array_equal(np.isnan(np.asarray(x, dtype=float)), np.isnan(np.asarray(y, dtype=float))), key
            if key in FORCES:
                worst_force = max(worst_force, float(np.nan_to_num(diff)))
            else:
                assert not diff > 1e-12, (k, key, x, y)
    return worst_force


@pytest.mark.slow  # (seconds of closed-loop runs: CI's full suite runs it, the quick loop does not)
@pytest.mark.parametrize("seed", range(3))
def test_the_compiled_world_reads_what_the_reference_reads(seed):
    worst = _run(load_config(), seed, 3000, hand=seed != 1)
    assert worst < 1e-9  # the friction's conditioning, above: 1e-11 N per ulp of depth


@pytest.mark.slow  # (seconds of closed-loop runs: CI's full suite runs it, the quick loop does not)
def test_without_friction_the_forces_agree_to_1e_12():
    config = load_config(["sim.eye.trocar_friction_N=0"])
    assert _run(config, 7, 3000, hand=True) < 1e-12


@pytest.mark.slow  # (seconds of closed-loop runs: CI's full suite runs it, the quick loop does not)
@pytest.mark.parametrize("fault", ["encoder-freeze", "encoder-jump", "drive-stall", "drive-runaway", "fbg-freeze",
                                   "fbg-nan", "fbg-drift", "handle-freeze", "handle-saturate"])  # fmt: skip
def test_the_compiled_world_injects_each_fault_as_the_reference(fault):
    config = load_config([f"sim.fault.kind={fault}", "sim.fault.at_s=0.3", "sim.fault.duration_s=0.4",
                          "sim.fault.every_s=1.0"])  # fmt: skip
    assert _run(config, 11, 1500, hand=True) < 1e-9


def test_a_long_fbg_latency_and_no_eye_motion_and_no_calibration_error():
    """The reading queue outgrows its first block (200 readings in flight), and the zero-amplitude and
    uncalibrated paths."""
    config = load_config(["sim.fbg.latency_s=0.2", "sim.eye_motion.amplitude_deg=0", "sim.calibration.enabled=false"])
    assert _run(config, 3, 1200, hand=False) < 1e-9


def test_the_calibrated_chain_in_the_kernel_is_pinocchio_s():
    """``poe_constants`` reads any chain Pinocchio holds, the simulated robot's miscalibrated one included."""
    nominal = SherModel()
    limits = nominal.limits
    rng = np.random.default_rng(5)
    for seed in range(5):
        model = true_model(nominal, load_config().sim.calibration, seed)
        constants = poe_constants(model)
        R, p, p_tip, J, J_tip = np.empty((3, 3)), np.empty(3), np.empty(3), np.empty((6, 5)), np.empty((3, 5))
        for _ in range(200):
            q = rng.uniform(limits.lower - 0.1, limits.upper + 0.1)
            packed_kinematics(constants, q, R, p, p_tip, J, J_tip, np.empty((2, 3, 4)))
            kin = model.kinematics(q)
            for ours, theirs in ((R, kin.R_spatial_body), (p, kin.p_spatial_body), (p_tip, kin.p_spatial_tip),
                                 (J, kin.J_body), (J_tip, kin.J_tip_linear_spatial)):  # fmt: skip
                np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)


def test_the_reference_is_there_on_request_and_the_compiled_world_is_the_default():
    cfg = load_config().sim
    assert type(make_world(cfg)) is CompiledWorld
    assert type(make_world(cfg, reference=True)) is SimWorld


@pytest.mark.slow  # (seconds of closed-loop runs: CI's full suite runs it, the quick loop does not)
def test_a_seeded_trial_of_the_live_nodes_is_the_same_on_either_world(monkeypatch):
    """The study's rig (live follower and leader nodes, the real codec, the simulated surgeon) gives the
    same bus samples for a seeded 1.5 s whichever world it runs on."""
    import sim.live
    from common.modes import Mode
    from study.rigs import NodeRig

    def run():
        rig = NodeRig(load_config(), Mode.ADAPTIVE_TELEOPERATION)
        samples = []
        while rig.t < 1.5:
            rig.step()
            m = rig.measured
            samples.append((m.state, m.tip, m.fs, m.q) if m is not None else None)
        return samples

    compiled = run()
    monkeypatch.setattr(sim.live, "make_world", lambda *a, **k: SimWorld(*a, **k))
    reference = run()
    assert len(compiled) == len(reference) > 1000
    assert sum(1 for s in compiled if s is not None and s[0] == "following") > 500  # the surgeon engaged
    for c, r in zip(compiled, reference):
        assert (c is None) == (r is None)
        if c is not None:
            assert c[0] == r[0]
            for x, y in zip(c[1:], r[1:]):
                if x is not None or y is not None:
                    np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol=0, atol=1e-9)


def test_a_world_with_the_defaults_changed_compiles_nothing_new():
    """The kernels take the configuration as data: another world, another configuration, same types."""
    import sim.world_compiled as wc

    before = {name: len(getattr(wc, name).signatures) for name in
              ("robot_step", "world_truth", "fbg_measure", "handle_measure", "quantize", "clip_command")}  # fmt: skip
    cfg = load_config(["sim.eye_motion.amplitude_deg=0", "sim.fbg.bias_drift_N=0"]).sim
    world = CompiledWorld(replace(cfg, seed=99))
    for _ in range(10):
        world.read_joints(), world.read_fbg(), world.read_wrench()
        world.command_joint_velocity(np.zeros(5, dtype=np.float32))
        world.advance(1e-3)
    assert {name: len(getattr(wc, name).signatures) for name in before} == before


def test_a_world_changed_by_hand_is_seen_at_once_as_by_the_reference():
    """Scenarios and tests move the eye by assigning ``geometry`` and push the shaft by editing
    ``robot.q`` in place (found by review: the compiled world kept its packed copies, so a safety test
    of the hold ran with an eye that never moved)."""
    from dataclasses import replace

    cfg = load_config().sim
    model = SherModel()
    worlds = SimWorld(cfg, model), CompiledWorld(cfg, model)
    forces = []
    for w in worlds:
        seen = [float(np.linalg.norm(w.truth()[1].fs_spatial))]
        w.robot.q[0] += 8e-4  # pushed sideways, in place
        w._cache = None  # (the reference's way to say it)
        seen.append(float(np.linalg.norm(w.truth()[1].fs_spatial)))
        seen.append(float(np.linalg.norm(w.read_fbg().fs_body)))
        g = w.geometry
        w.geometry = replace(g, trocar_spatial=g.trocar_spatial + np.array([0.0, 4e-5, 0.0]))
        w._cache = None
        seen.append(float(np.linalg.norm(w.truth()[1].fs_spatial)))
        seen.append(float(np.linalg.norm(w.tissue_wrench())))
        forces.append(seen)
    reference, compiled = forces
    assert reference[1] > 0.1 and reference[3] != reference[1]  # the push and the moved eye both change it
    np.testing.assert_allclose(compiled, reference, rtol=0, atol=1e-9)
