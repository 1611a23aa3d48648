"""A steady lateral push loads the sclera; the adaptive controller brings it back under the
120 mN safety threshold within 1 s of activation and learns the tissue's compliance."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.config import load_config
from common.modes import Mode
from sim.scripted import ScriptedLeader, constant_push
from tests.helpers import on_both_cores, rig, sclera_force_norm

SECONDS = 3.5
SAFE_N = 0.120


def push(mode: Mode, stiffness: float):
    """Cooperative: 1 N on the handle along body x. Teleoperation: the tip (and the shaft at
    the trocar) driven along spatial x at 2 mm/s."""
    overrides = [f"sim.eye.sclera_stiffness_N_m={stiffness}"]
    if mode.is_teleoperation:
        r = rig(mode, *overrides)
        leader = ScriptedLeader(lambda t: np.array([2e-3 * t, 0.0, 0.0]), engage_at=0.01)
        for _ in range(int(SECONDS / r.dt)):
            r.cycle(leader.sample(r.world.t))
    else:
        r = rig(mode, *overrides, hand=constant_push([1.0, 0, 0, 0, 0, 0], start=0.01))
        for _ in range(int(SECONDS / r.dt)):
            r.cycle(pedal=r.world.t >= 0.005)
    a = r.trace.arrays()
    return r, a, np.linalg.norm(a["fs_body"], axis=1)


STIFFNESS = [100.0, 200.0, 400.0]
KINDS = ["cooperative", "teleoperation"]


def _push(mode: str, stiffness: float):
    _, a, fs = push(Mode(mode), stiffness)
    return a, fs


@pytest.fixture(scope="module")
def pushes() -> dict:
    modes = [m for kind in KINDS for m in (kind, f"adaptive-{kind}")]
    return on_both_cores(_push, [(m, k) for m in modes for k in STIFFNESS])


@pytest.mark.slow
@pytest.mark.parametrize("stiffness", STIFFNESS)
@pytest.mark.parametrize("kind", KINDS)
def test_adaptive_control_keeps_the_sclera_force_safe(kind, stiffness, pushes):
    _, fs_plain = pushes[(kind, stiffness)]
    assert fs_plain.max() > 2.5 * SAFE_N, "without adaptation the push must load the sclera far above 120 mN"

    a, fs = pushes[(f"adaptive-{kind}", stiffness)]
    config = load_config()  # the rig's (only the stiffness differs, and it is not read below)
    active = np.array([x or y for x, y in a["adaptive_active"]])
    assert active.any()
    t_on = a["t"][active.argmax()]
    late = a["t"] > t_on + 1.0
    assert late.sum() > 1000, "the run must go on well beyond one second of activation"
    # Per axis (the paper's activation) each component is held at T_s at most: the push goes on, and
    # without chase a component below f_d is handed back to it. The norm is bounded with activation
    # "norm" (test_adaptive, and the diagonal-load scenario).
    per_axis = np.abs(a["fs_body"][late]).max(axis=0)
    assert per_axis.max() < config.control.adaptive.activation_N + 0.005, per_axis
    assert fs.max() < 0.5 * fs_plain.max()

    true = 1.0 / stiffness
    initial = config.control.adaptive.compliance_initial_m_per_N
    used = np.array(a["adaptive_active"]).any(axis=0)
    final = a["compliance"][-1]
    for axis in np.flatnonzero(used):
        assert abs(final[axis] - true) < abs(initial - true) or abs(final[axis] - true) < 0.1 * true, (
            axis,
            final,
            true,
        )


def test_desired_force_falls_from_the_threshold_to_half_never_up(config):
    from follower.adaptive import desired_force

    cfg = config.control.adaptive
    times = np.linspace(0.0, 10 * cfg.tau_s, 500)
    for sign in (1.0, -1.0):
        values = np.array([desired_force(t, sign, cfg)[0] for t in times])
        rates = np.array([desired_force(t, sign, cfg)[1] for t in times])
        assert values[0] == pytest.approx(sign * cfg.activation_N)
        assert values[-1] == pytest.approx(sign * cfg.activation_N / 2, rel=1e-3)
        assert (np.diff(np.abs(values)) <= 0).all()
        assert (sign * rates <= 0).all()
        # the rate is the derivative of the trajectory
        numeric = np.gradient(values, times)
        assert np.allclose(numeric[1:-1], rates[1:-1], atol=1e-3 * cfg.activation_N / cfg.tau_s)


def sclera_velocity_into_tissue(r, out) -> float:
    """Lateral velocity (m/s) of the shaft point at the trocar that the command gives, along the
    true sclera force (> 0: into the tissue)."""
    kin, contact = r.world.truth()
    twist = kin.J_body @ out.q_dot
    c = r.model.tool_length - contact.depth
    v_sclera = twist[:2] + np.array([-c * twist[4], c * twist[3]])
    fs = (kin.R_spatial_body.T @ contact.fs_spatial)[:2]
    size = np.linalg.norm(fs)
    return float(v_sclera @ fs / size) if size > 0 else 0.0


def loaded_then_released(mode=Mode.ADAPTIVE_TELEOPERATION, *overrides):
    """Push the sclera above T_s, then release: hold with a relief under way."""
    r = rig(mode, *overrides)
    leader = ScriptedLeader(lambda t: np.array([2e-3 * t, 0.0, 0.0]), engage_at=0.01, release_at=1.5)
    for _ in range(1500):
        r.cycle(leader.sample(r.world.t))
    return r, leader


def test_in_hold_the_relief_never_follows_the_eye_into_the_sclera():
    """The eye moves 0.04 mm away from the tool in hold: the force drops, and the law must not push
    the shaft after it (it drove 0.8 mm/s into the tissue and brought the force back to f_d)."""
    r, leader = loaded_then_released()
    outs = [r.cycle(leader.sample(r.world.t)) for _ in range(1000)]
    assert outs[-1].state.value == "hold"
    kin, _ = r.world.truth()
    g = r.world.geometry
    fs = kin.R_spatial_body.T @ r.world.truth()[1].fs_spatial
    away = kin.R_spatial_body[:, 0] * np.sign(fs[0])
    r.world.geometry = replace(g, trocar_spatial=g.trocar_spatial + 0.04e-3 * away)
    r.world._cache = None
    before = sclera_force_norm(r)
    into = []
    for _ in range(2000):
        out = r.cycle(leader.sample(r.world.t))
        assert out.state.value == "hold"
        into.append(sclera_velocity_into_tissue(r, out))
    assert max(into) <= 1e-9
    assert sclera_force_norm(r) <= before + 1e-3


def test_a_mode_change_in_hold_keeps_a_relief_under_way():
    """Hold with the sclera still loaded, then a switch to the other adaptive mode: the relief goes
    on (the mode change used to stop it in idle, the force left where it was)."""
    r = rig(Mode.ADAPTIVE_TELEOPERATION)
    leader = ScriptedLeader(lambda t: np.array([4e-3 * t, 0.0, 0.0]), engage_at=0.0)
    for _ in range(250):
        r.cycle(leader.sample(r.world.t))
    for _ in range(60):  # the leader vanishes: the watchdog holds
        out = r.cycle(None)
    assert out.state.value == "hold" and out.adaptive.active[0]
    loaded = body_force(r)[0]
    assert loaded > 0.075
    ok, _ = r.core.request_mode(Mode.ADAPTIVE_COOPERATIVE)
    assert ok and r.core.state.value == "idle"
    outs = []
    for _ in range(1500):
        outs.append(r.cycle(pedal=False))
        assert sclera_velocity_into_tissue(r, outs[-1]) <= 1e-9
    assert all(o.state.value == "idle" for o in outs) and any(o.q_dot.any() for o in outs)
    assert body_force(r)[0] < loaded - 0.015  # brought down towards f_d -> T_s / 2


def body_force(r) -> np.ndarray:
    kin, contact = r.world.truth()
    return (kin.R_spatial_body.T @ contact.fs_spatial)[:2]


def test_the_core_integrates_the_compliance_estimate_with_the_measured_step():
    """Cycles 1 ms and 5 ms apart: each step of alpha is -Gamma f_d_dot (F - f_d) times the time that
    passed since the previous cycle, not the nominal period."""
    cfg = load_config().control.adaptive
    r = rig(Mode.ADAPTIVE_COOPERATIVE)
    r.world.robot.q[0] += 0.6e-3  # shaft pushed sideways: about 120 mN
    r.world._cache = None
    outs = []
    for k in range(200):
        outs.append(r.cycle(pedal=True))
        if k % 2:
            r.world.advance(0.004)
    checked = 0
    for prev, out in zip(outs, outs[1:]):
        if not (prev.adaptive and out.adaptive and prev.adaptive.active[0] and out.adaptive.active[0]):
            continue
        step = out.adaptive.compliance[0] - prev.adaptive.compliance[0]
        expected = -cfg.adaptation_gain * out.adaptive.f_des_dot[0] * (out.fbg.fs_body[0] - out.adaptive.f_des[0])
        expected *= out.t - prev.t
        assert step == pytest.approx(expected, rel=1e-6, abs=1e-15)
        checked += out.t - prev.t > 0.002
    assert checked > 20
