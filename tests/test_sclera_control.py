"""A steady lateral push loads the sclera; the adaptive controller brings it back under the
120 mN safety threshold within 1 s of activation and learns the tissue's compliance."""

from __future__ import annotations

import numpy as np
import pytest

from common.modes import Mode
from sim.scripted import ScriptedLeader, constant_push
from tests.helpers import rig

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


@pytest.mark.slow
@pytest.mark.parametrize("stiffness", [100.0, 200.0, 400.0])
@pytest.mark.parametrize("kind", ["cooperative", "teleoperation"])
def test_adaptive_control_keeps_the_sclera_force_safe(kind, stiffness):
    plain, adaptive = Mode(kind), Mode(f"adaptive-{kind}")
    _, _, fs_plain = push(plain, stiffness)
    assert fs_plain.max() > 2.5 * SAFE_N, "without adaptation the push must load the sclera far above 120 mN"

    r, a, fs = push(adaptive, stiffness)
    active = np.array([x or y for x, y in a["adaptive_active"]])
    assert active.any()
    t_on = a["t"][active.argmax()]
    late = a["t"] > t_on + 1.0
    assert late.sum() > 1000, "the run must go on well beyond one second of activation"
    assert fs[late].max() < SAFE_N
    assert fs.max() < 0.5 * fs_plain.max()

    true = 1.0 / stiffness
    initial = r.config.control.adaptive.compliance_initial_m_per_N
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
