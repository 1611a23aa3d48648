"""The simulated world on a virtual clock, with the follower core alone or the live nodes.

``FollowerNodeRig`` and ``NodeRig`` (the study, ``bench record``, most end-to-end tests): the
live ``FollowerNode`` (and ``LeaderNode``, with the simulated Omni and surgeon) on the
simulated SHER, joined by ``bridge.simlink.SimWire`` (the real codec and intake rules, with
delay, jitter and loss); the code that runs live, phase lock and latency accounting included.

``InProcessRig`` (the core's own tests, ``simulate``, the scenarios, ``bench cycle``): the
follower core alone on the simulated SHER, without a node or a wire, for tests that hand the
core one exact sample at a time; each ``cycle`` samples the simulated sensors, runs one
``FollowerCore.step``, sends its command to the simulated robot and advances the world by one
control period. It holds the newest sample per leader (ring of one) and orders the followed
stream with the intake's ``StreamOrder``, as the node's link does.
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
from sim.world import HandInput, SimWorld, make_world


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

    def record(self, out: CycleOutput, world: SimWorld, compliance: tuple[float, float]) -> None:
        """The cycle ``out`` (its command sent, the world not yet advanced) and the world's truth."""
        kin, contact = world.truth()
        self.t.append(out.t)
        self.tip.append(kin.p_spatial_tip)
        self.fs_body.append((kin.R_spatial_body.T @ contact.fs_spatial)[:2])
        self.fs_measured.append(out.fbg.fs_body if out.fbg is not None else np.full(2, np.nan))
        self.q.append(world.robot.q.copy())
        self.q_dot_cmd.append(out.q_dot)
        self.state.append(out.state.value)
        self.adaptive_active.append(out.adaptive.active if out.adaptive else (False, False))
        self.compliance.append(np.array(compliance))
        self.qp_solve_s.append(out.qp.solve_time_s if out.qp else math.nan)
        self.events.extend((out.t, e) for e in out.events)


class InProcessRig:
    def __init__(
        self,
        config: Config,
        mode: Mode,
        hand: HandInput | None = None,
        model: SherModel | None = None,
        trace: bool = True,
        reference: bool = False,
    ) -> None:
        """``trace=False`` keeps no ``Trace`` (the study, which records the bus samples instead);
        ``reference``: the numpy core and world the compiled ones are checked against."""
        self.config = config
        self.model = model if model is not None else SherModel()
        self.world = make_world(config.sim, self.model, hand, reference)
        self.core = FollowerCore(self.model, config, mode, reference=reference)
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
            self.trace.record(out, world, self.core.compliance)
        world.advance(self.dt)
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
        jitter_s: float = 0.0, loss: float = 0.0, hand: HandInput | None = None, timer=None,
    ) -> None:  # fmt: skip
        """``hand``: a scripted wrench on the handle (with no ``surgeon``; its foot then stays on
        the pedal). ``timer``: what the QP's solve time is measured with (default the virtual
        clock's, which holds still: a run's outputs then depend on its inputs alone)."""
        from bridge.simlink import SimWire
        from common.clock import LoopScheduler, VirtualClock
        from common.keys import Keys
        from follower.node import FollowerNode
        from sim.live import LiveSimBackend

        self.config, self.model = config, SherModel()
        self.clock = VirtualClock()
        self.keys = Keys(robot_id)
        hand = hand if surgeon is None else surgeon.wrench
        self.backend = LiveSimBackend(config.sim, self.model, self.clock.now(), hand=hand, surgeon=surgeon)
        self.world = self.backend.world
        timeout = self.backend.command_timeout_s
        timer = self.clock.perf_counter if timer is None else timer
        core = FollowerCore(self.model, config, mode, drive_timeout_s=timeout, timer=timer)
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
        from leader.core import make_leader_core
        from leader.node import LeaderNode
        from sim.omni import make_sim_omni

        super().__init__(config, mode, None, robot_id, delay_s, jitter_s, loss)
        lcore = make_leader_core(config.leader, leader_id, epoch_base=0, security=config.security)
        omni = make_sim_omni(config, vision=lambda: self.leader.follower(), scale=lambda: self.leader.core.scale,
                             **(operator or {}))  # fmt: skip
        self.operator = omni.operator
        self.leader = LeaderNode(lcore, omni, config.leader.rate_hz, self.keys.robot, self.clock)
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
