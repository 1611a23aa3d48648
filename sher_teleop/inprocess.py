"""The follower core on the simulated world, in one process, on a virtual clock.

Used by the tests, the ``simulate`` command and the benchmarks: each ``cycle`` samples the
simulated sensors, runs one ``FollowerCore.step``, sends its command to the simulated robot
and advances the world by one control period. The receiver side of the link keeps only the
newest leader sample (ring of one), as the Zenoh node does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.config import Config
from common.kinematics import SherModel
from common.messages import ServoCr
from common.modes import Mode
from follower.core import CycleInput, CycleOutput, FollowerCore
from sim.world import HandInput, SimWorld


@dataclass
class Trace:
    """Per-cycle record of a run: what the core did and what the world truly did."""

    t: list[float] = field(default_factory=list)
    tip: list[np.ndarray] = field(default_factory=list)  # true tip position in {S}, m
    fs_body: list[np.ndarray] = field(default_factory=list)  # true sclera force x, y in {B}, N
    fs_measured: list[np.ndarray] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    q_dot_cmd: list[np.ndarray] = field(default_factory=list)
    state: list[str] = field(default_factory=list)
    adaptive_active: list[tuple[bool, bool]] = field(default_factory=list)
    compliance: list[np.ndarray] = field(default_factory=list)
    qp_solve_s: list[float] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items() if k != "events"}


class InProcessRig:
    def __init__(
        self, config: Config, mode: Mode, hand: HandInput | None = None, model: SherModel | None = None
    ) -> None:
        self.config = config
        self.model = model if model is not None else SherModel()
        self.world = SimWorld(config.sim, self.model, hand)
        self.core = FollowerCore(self.model, config, mode)
        self.dt = config.control.dt
        self.trace = Trace()
        self._newest: dict[str, tuple[ServoCr, float]] = {}  # ring of one per leader

    def receive(self, servo: ServoCr) -> None:
        """A leader sample arrives now: it replaces the one held for its leader (ring of one)."""
        self._newest[servo.leader] = (servo, self.world.t)

    def cycle(self, servo: ServoCr | None = None, pedal: bool = False) -> CycleOutput:
        """One control period; ``servo`` is a sample arriving now (or None)."""
        world = self.world
        t = world.t
        if servo is not None:
            self.receive(servo)
        inp = CycleInput(
            t=t,
            joints=world.read_joints(),
            fbg=world.read_fbg(),
            handle=world.read_wrench(),
            servo=tuple(self._newest.values()),
            pedal=pedal,
        )
        out = self.core.step(inp)
        world.command_joint_velocity(out.q_dot)
        self._record(out)
        world.advance(self.dt)
        return out

    def _record(self, out: CycleOutput) -> None:
        kin, contact = self.world.truth()
        tr = self.trace
        tr.t.append(out.t)
        tr.tip.append(kin.p_spatial_tip)
        tr.fs_body.append((kin.R_spatial_body.T @ contact.fs_spatial)[:2])
        tr.fs_measured.append(out.fbg.fs_body if out.fbg is not None else np.full(2, np.nan))
        tr.q.append(self.world.robot.q.copy())
        tr.q_dot_cmd.append(out.q_dot)
        tr.state.append(out.state.value)
        tr.adaptive_active.append(out.adaptive.active if out.adaptive else (False, False))
        tr.compliance.append(np.array(self.core._adaptive.compliance))
        tr.qp_solve_s.append(out.qp.solve_time_s if out.qp else math.nan)
        tr.events.extend((out.t, e) for e in out.events)
