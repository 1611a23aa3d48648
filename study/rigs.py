"""The cores on the simulated world, in one process, on a virtual clock (the in-process rigs).

Used by the study, the tests, the ``simulate`` command and the benchmarks. ``InProcessRig``:
the follower core on the simulated SHER; each ``cycle`` samples the
simulated sensors, runs one ``FollowerCore.step``, sends its command to the simulated robot
and advances the world by one control period. The receiver side of the link keeps only the
newest leader sample (ring of one), as the Zenoh node does. ``TeleopRig``: the leader core
and the simulated Omni and surgeon added, joined by simulated links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bridge.intake import StreamOrder
from common.config import Config
from common.events import CoreEvent
from common.kinematics import SherModel
from common.messages import FollowerMeasured, ServoCr
from common.modes import Mode
from follower.core import CycleInput, CycleOutput, FollowerCore
from follower.node import measured_sample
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
    events: list[tuple[float, CoreEvent]] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items() if k != "events"}


class InProcessRig:
    def __init__(
        self,
        config: Config,
        mode: Mode,
        hand: HandInput | None = None,
        model: SherModel | None = None,
        trace: bool = True,
    ) -> None:
        """``trace=False`` keeps no ``Trace`` (the study, which records the bus samples instead)."""
        self.config = config
        self.model = model if model is not None else SherModel()
        self.world = SimWorld(config.sim, self.model, hand)
        self.core = FollowerCore(self.model, config, mode)
        self.dt = config.control.dt
        self.trace = Trace()
        self._tracing = trace
        self._newest: dict[str, tuple[ServoCr, float]] = {}  # ring of one per leader
        self.order = StreamOrder()  # every sample of the followed stream, as the link orders them

    def receive(self, servo: ServoCr) -> None:
        """A leader sample arrives now: it replaces the one held for its leader (a ring of one, as
        in the Zenoh link; the core refuses an older one)."""
        self._newest[servo.leader] = (servo, self.world.t)
        self.order.add(servo)

    def held(self) -> tuple[ServoCr, ...]:
        """The leader samples held now (newest per leader)."""
        return tuple(s for s, _ in self._newest.values())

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
            out_of_order=self.order.report(),
        )
        out = self.core.step(inp)
        self.order.follow(self.core.followed)
        world.power(out.state != "fault")  # as the node does: drives off in fault
        world.command_joint_velocity(out.q_dot)
        if self._tracing:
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


def ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


class TeleopRig:
    """Leader core + simulated Omni and surgeon, and follower core + simulated SHER, in one
    process on a virtual clock, joined by ``SimLink``s in both directions.

    The follower runs every control period; the leader at its own rate and publishes its
    ``leader/measured`` at ``measured_rate_hz``. Samples cross the links as objects (the codec
    is tested on its own); the receivers keep the newest. After each ``step``, ``measured``,
    ``servo`` (the newest leader sample the follower holds) and ``leader_measured`` are the
    samples a recorder on the bus would have seen.
    """

    def __init__(
        self,
        config: Config,
        mode: Mode,
        delay_s: float = 0.0005,
        jitter_s: float = 0.0,
        loss: float = 0.0,
        device=None,
        leader_id: str = "sim-leader",
        operator: dict | None = None,
        trace: bool = True,
    ) -> None:
        from bridge.simlink import SimLink
        from leader.core import LeaderCore
        from sim.omni import OmniOperator, SimOmni

        self.follower = InProcessRig(config, mode, trace=trace)
        self.leader = LeaderCore(config.leader, leader_id, epoch_base=0, security=config.security)
        if device is None:
            self.operator = OmniOperator(
                config, vision=lambda: self.leader.follower, scale=lambda: self.leader.scale, **(operator or {})
            )
            device = SimOmni(config, self.operator)
        self.device = device
        self.uplink: SimLink = SimLink(delay_s, jitter_s, loss, seed=config.sim.seed)
        self.downlink: SimLink = SimLink(delay_s, jitter_s, loss, seed=config.sim.seed + 1)
        self.leader_period = 1.0 / config.leader.rate_hz
        self._measured_every = max(int(round(config.leader.rate_hz / config.leader.measured_rate_hz)), 1)
        self._t_leader = 0.0
        self._leader_cycles = 0
        self._seq = 0
        self.measured: FollowerMeasured | None = None
        self.servo: ServoCr | None = None
        self.leader_measured = None

    @property
    def t(self) -> float:
        return self.follower.world.t

    def step(self) -> CycleOutput:
        """One follower period (and the leader cycles that fall in it)."""
        t = self.t
        for arrival, m in self.downlink.deliver(t):
            self.leader.take_follower(m, ns(arrival))
        while self._t_leader <= t + 1e-12:
            sample = self.device.read(self._t_leader)
            out = self.leader.step(ns(self._t_leader), sample)
            self.device.render_force(out.haptic_device)
            self.uplink.send(self._t_leader, out.servo)
            self._leader_cycles += 1
            if self._leader_cycles % self._measured_every == 0:
                self.leader_measured = self.leader.measured(ns(self._t_leader), self._leader_cycles)
            self._t_leader += self.leader_period
        for _, servo in self.uplink.deliver(t):
            self.follower.receive(servo)
        out = self.follower.cycle()
        self._seq += 1
        held = self.follower.held()
        self.servo = held[0] if held else None
        self.measured = measured_sample(out, self.follower.core, self._seq, ns(t))
        self.downlink.send(t, self.measured)
        return out


class FollowerNodeRig:
    """The live follower node (``FollowerNode``, the class ``sher-teleop follower`` runs) on the
    simulated SHER, on a virtual clock, its link a ``SimWire`` (the real codec and intake
    rules, delay, jitter and loss). With ``surgeon`` (``sim.live.SyncedSurgeon``), a simulated
    hand on its handle and foot on its pedal: the cooperative modes. ``step`` runs the cycles
    due, in time order, until the follower's next one has run; ``measured`` is then the sample
    it published. The node's own statistics (latency, phase lock, wire rejections) fill as live."""

    def __init__(
        self, config: Config, mode: Mode, surgeon=None, robot_id: str = "sher21", delay_s: float = 0.0005,
        jitter_s: float = 0.0, loss: float = 0.0,
    ) -> None:  # fmt: skip
        from bridge.simlink import SimWire
        from common.clock import LoopScheduler, VirtualClock
        from common.keys import Keys
        from follower.node import FollowerNode
        from sim.live import LiveSimBackend

        self.config, self.model = config, SherModel()
        self.clock = VirtualClock()
        self.keys = Keys(robot_id)
        hand = None if surgeon is None else surgeon.wrench
        self.backend = LiveSimBackend(config.sim, self.model, self.clock.now(), hand=hand, surgeon=surgeon)
        self.world = self.backend.world
        timeout = self.backend.command_timeout_s
        core = FollowerCore(self.model, config, mode, drive_timeout_s=timeout, timer=self.clock.perf_counter)
        self.follower = FollowerNode(core, self.backend, config.control.rate_hz, self.keys.robot, clock=self.clock)
        self.wire = SimWire(self.clock, self.keys, delay_s, jitter_s, loss, seed=config.sim.seed)
        self.follower.attach(self.wire.follower)
        self.loops = LoopScheduler([(self.follower.loop, self.follower.cycle)], self.clock)
        self.measured: FollowerMeasured | None = None

    @property
    def t(self) -> float:
        return self.world.t

    def step(self) -> CycleOutput | None:
        """Cycles in time order up to and including the follower's next."""
        out = self.loops.run_cycle_of(0)
        self.measured = self.follower.last_measured
        return out


class NodeRig(FollowerNodeRig):
    """``FollowerNodeRig`` with the live leader node (``LeaderNode``) on the simulated Omni and
    surgeon, on the same clock and wire: the teleoperation modes. After each ``step``,
    ``measured``, ``servo`` and ``leader_measured`` are the samples a recorder on the bus would
    have seen."""

    def __init__(
        self, config: Config, mode: Mode, delay_s: float = 0.0005, jitter_s: float = 0.0, loss: float = 0.0,
        leader_id: str = "sim-leader", operator: dict | None = None, robot_id: str = "sher21",
    ) -> None:  # fmt: skip
        from common.clock import LoopScheduler
        from leader.core import LeaderCore
        from leader.node import LeaderNode
        from sim.omni import OmniOperator, SimOmni

        super().__init__(config, mode, None, robot_id, delay_s, jitter_s, loss)
        lcore = LeaderCore(config.leader, leader_id, epoch_base=0, security=config.security)
        self.operator = OmniOperator(
            config, vision=lambda: self.leader.follower(), scale=lambda: self.leader.core.scale, **(operator or {})
        )
        self.leader = LeaderNode(lcore, SimOmni(config, self.operator), config.leader.rate_hz, self.keys.robot,
                                 self.clock)  # fmt: skip
        self.leader.attach(self.wire.leader(leader_id))
        loops = [(self.follower.loop, self.follower.cycle), (self.leader.loop, self.leader.cycle)]
        self.loops = LoopScheduler(loops, self.clock)
        self.servo: ServoCr | None = None
        self.leader_measured = None

    def step(self) -> CycleOutput | None:
        out = super().step()
        held = self.follower.last_input.servo if self.follower.last_input is not None else ()
        self.servo = held[0][0] if held else None
        self.leader_measured = self.leader.last_measured
        return out
