"""Safety invariants over a long run in virtual time: 60,000 follower cycles in 12 random scenarios,
with random and adversarial (but valid) leader commands, engage/clutch storms, mode switches, the
stiffest and softest tissue and extra sensor noise. Joint position, joint velocity and tip
speed limits are checked on every cycle, not sampled."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common.config import load_config
from common.messages import MAX_CUMULATIVE_M, ServoCr
from common.modes import Mode
from study.rigs import InProcessRig
from tests.helpers import on_both_cores

CYCLES = 60_000
SEGMENT = 5_000  # cycles per random scenario (a new rig, mode and tissue each time)
HAND_MAX = np.array([10.0] * 3 + [0.1] * 3)  # N, Nm: inside the Nano17's 12 N / 0.12 Nm


class Adversary:
    """A leader that engages, releases and commands whatever a valid sample allows."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.epoch = 0
        self.seq = 0
        self.engaged = False
        self.t0 = 0
        self.cp = np.zeros(3)
        self.R = np.eye(3)
        self.way = np.array([1.0, 0.0, 0.0])

    def sample(self, t_ns: int) -> ServoCr:
        rng = self.rng
        if rng.random() < 0.002:  # engage / release storms
            self.engaged = not self.engaged
            if self.engaged:
                self.epoch += 1
                self.t0 = t_ns
                self.cp = np.zeros(3)
                self.R = np.eye(3)
                way = rng.normal(size=3)
                self.way = way / np.linalg.norm(way)
        kind = rng.random()
        if kind < 0.002:  # a jump of the target anywhere in the valid range (the follower refuses it)
            step = rng.normal(size=3)
            self.cp = step / np.linalg.norm(step) * rng.uniform(0, MAX_CUMULATIVE_M)
            self.R = pin.exp3(rng.normal(size=3) * 0.8)
        elif kind < 0.05:  # a step as large as the follower takes (1 mm) along the epoch's way out
            self.cp = np.clip(self.cp + self.way * rng.uniform(0, 9e-4), -0.28, 0.28)
            self.R = pin.exp3(rng.normal(size=3) * 0.05) @ self.R
        elif kind < 0.5:  # fast but plausible motion
            self.cp = np.clip(self.cp + rng.normal(size=3) * 2e-4, -0.28, 0.28)
            self.R = pin.exp3(rng.normal(size=3) * 5e-3) @ self.R
        self.seq += 1
        cr = pin.log3(self.R)
        return ServoCr("adversary", self.epoch, self.seq, t_ns, self.t0, self.engaged, 1.0,
                       (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), tuple(self.cp), tuple(cr))  # fmt: skip


def _segment(segment: int) -> tuple[int, int]:
    """One random scenario of SEGMENT cycles, its own seeded stream: (cycles checked, cycles with a
    joint at a position limit). Limits are asserted on every cycle."""
    rng = np.random.default_rng([2024, segment])
    checked = 0
    at_position_limit = 0
    stiffness = rng.choice([100.0, 200.0, 400.0])
    mode = Mode(rng.choice([m.value for m in Mode]))
    # every other scenario starts with the stages 1-3 mm from their limits
    stages = rng.choice([-1.0, 1.0], size=3) * rng.uniform(0.047, 0.049, size=3) if segment % 2 else np.zeros(3)
    cfg = load_config([
        f"sim.eye.sclera_stiffness_N_m={stiffness}", f"sim.seed={segment}",
        "sim.fbg.force_noise_N=0.002", "sim.handle.force_noise_N=0.005",
        f"sim.start.stages_m=[{stages[0]}, {stages[1]}, {stages[2]}]",
    ])  # fmt: skip
    holder = {}

    def hand(t, w):
        # a random push within the handle sensor's range (a saturated reading is refused), and only
        # in the cooperative modes: in teleoperation a force on the handle that the FBG does not see
        # faults the follower (a drifting FBG, or a hand on the robot)
        if holder["rig"].core.mode.is_teleoperation:
            return np.zeros(6)
        return np.clip(np.concatenate([rng.normal(size=3) * 2.0, rng.normal(size=3) * 0.05]), -HAND_MAX, HAND_MAX)

    rig = holder["rig"] = InProcessRig(cfg, mode, hand=hand)
    lim, horizon = rig.model.limits, rig.dt + cfg.qp.lag_allowance_s
    lo_hard = lim.lower - np.where(lim.prismatic, cfg.sim.robot.hard_stop_margin_m, cfg.sim.robot.hard_stop_margin_rad)
    hi_hard = lim.upper + np.where(lim.prismatic, cfg.sim.robot.hard_stop_margin_m, cfg.sim.robot.hard_stop_margin_rad)
    adversary = Adversary(rng)
    for k in range(SEGMENT):
        if k % 1000 == 999:  # mode switches (taken only when not engaged)
            rig.core.request_mode(Mode(rng.choice([m.value for m in Mode])))
        q_before = rig.world.robot.q.copy()
        pedal = bool(rng.random() < 0.9)
        out = rig.cycle(adversary.sample(int(rig.world.t * 1e9)), pedal=pedal)
        qd = out.q_dot
        assert np.isfinite(qd).all()
        assert (np.abs(qd) <= lim.velocity * (1 + 1e-9)).all(), (segment, k, qd)
        if out.kin is not None:
            tip_speed = np.linalg.norm(out.kin.J_tip_linear_spatial @ qd)
            assert tip_speed <= cfg.qp.tip_speed_max_m_s * (1 + 1e-9), (segment, k, tip_speed)
            q = out.kin.q
            inside = (q >= lim.lower) & (q <= lim.upper)
            after = q + qd * horizon
            assert (after[inside] >= lim.lower[inside] - 1e-9).all() and (
                after[inside] <= lim.upper[inside] + 1e-9
            ).all()
            assert (qd[q > lim.upper] <= 0).all() and (qd[q < lim.lower] >= 0).all()
        q_now = rig.world.robot.q
        assert (q_now >= lo_hard).all() and (q_now <= hi_hard).all()
        # the robot never ends up further than one step of slack beyond a soft limit
        assert (q_now >= lim.lower - 1e-4).all() and (q_now <= lim.upper + 1e-4).all(), (
            segment,
            k,
            q_now,
            q_before,
        )
        checked += 1
        at_position_limit += out.qp is not None and any(a.endswith(".position") for a in out.qp.active)
    assert rig.world.robot.hard_stop_hits == 0
    return checked, at_position_limit


@pytest.mark.slow
def test_limits_hold_on_every_cycle_whatever_valid_commands_arrive():
    # the scenarios are independent: two worker processes (the machine's two cores) run them
    results = list(on_both_cores(_segment, [(k,) for k in range(CYCLES // SEGMENT)]).values())
    assert sum(c for c, _ in results) == CYCLES
    assert sum(a for _, a in results) > 1000, "the run must drive joints against their position limits"
