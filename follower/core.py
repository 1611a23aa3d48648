"""The follower's pure control core: one ``step`` per cycle, no I/O, no clock, no sleeping.

Per cycle: check the sensor readings, compute the kinematics, turn the operator's input
(leader samples in the teleoperation modes, the pedal and handle wrench in the cooperative
modes) into state-machine events, compute the user's twist, let the adaptive sclera force
controller take x and y of the body frame where it is active, and solve the QP. The joint
velocity command in the returned ``CycleOutput`` is the only thing that goes to the robot;
it is zero unless the core is following (or relieving the sclera in an adaptive mode), and it
is always within the joint, velocity and tip speed limits.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from common import events as ev
from common.clock import stalled_for_the_watchdog
from common.config import Config
from common.errors import InvalidInput, SensorFault
from common.events import CoreEvent, Kind
from common.keys import LEADER, Sender
from common.kinematics import JOINT_NAMES, Kinematics, SherModel
from common.lru import LruDict
from common.messages import OutOfOrder, ServoCr
from common.modes import Mode
from common.poe_kernel import PoeKinematics
from common.vec import any_nonzero
from follower.adaptive import AdaptiveOutput, AdaptiveScleraForce
from follower.adaptive_compiled import CompiledAdaptive
from follower.admittance import Admittance
from follower.core_compiled import INFO, control_step
from follower.drive_model import DriveModel
from follower.interfaces import FbgReading, JointReading, ReadingChecks, WrenchReading
from follower.qp import QpResult
from follower.qp.compiled import FALLBACK, NON_FINITE, STATUS, CompiledQp
from follower.qp.reference import ReferenceQp
from follower.reading_health import ReadingHealth
from follower.reading_health_compiled import (
    C_FBG,
    C_FBG_HANDLE,
    C_HANDLE,
    C_JOINT,
    C_JOINTS,
    OK,
    SLOW,
    CompiledReadingHealth,
)  # fmt: skip
from follower.state_machine import Event, State, accepts_mode_change, transition
from follower.teleoperation import TeleopTracker
from follower.teleoperation_compiled import CompiledTeleopTracker

ZERO5 = np.zeros(5)
ZERO5.setflags(write=False)


@dataclass(frozen=True, slots=True)
class CycleInput:
    """Everything one cycle sees.

    ``servo`` holds, per leader, the newest sample received and the follower time (s) it was
    received at: a ring of one per leader, so that another leader's stream can never push
    the engaged leader's samples out.
    """

    t: float  # s, follower monotonic clock
    joints: JointReading
    fbg: FbgReading
    handle: WrenchReading
    servo: tuple[tuple[ServoCr, float], ...] = ()
    pedal: bool = False  # operator-present pedal of the cooperative modes
    backend_fault: str | None = None  # a device's own fault (drive, limit switch, lost stream): faults the core
    # requests taken before the cycle, in this order (``follower/reset`` notes, a fault found outside the
    # cycle such as the loop guard's, ``follower/mode``): with them the inputs replay the cycle exactly
    reset_requests: tuple[str, ...] = ()
    fault: str | None = None
    mode_requests: tuple[Mode, ...] = ()
    # who put each request, by index (the key's: ``Keys.sender_of``); None, or none given: the node's own
    reset_senders: tuple[Sender | None, ...] = ()
    mode_senders: tuple[Sender | None, ...] = ()
    out_of_order: OutOfOrder | None = None  # the link's count for the followed stream (every sample, not the newest)


class CycleOutput(NamedTuple):
    """What the cycle decided: the command, and everything worth publishing about it."""

    t: float
    q_dot: np.ndarray  # (5,) joint velocity command sent to the robot
    state: State
    mode: Mode
    v_user_body: np.ndarray  # (6,) the operator's twist of {B}
    v_des_body: np.ndarray  # (6,) after the adaptive controller took x/y
    kin: Kinematics | None  # None when the joint reading was rejected
    fbg: FbgReading | None  # None when rejected
    handle: WrenchReading | None
    adaptive: AdaptiveOutput | None  # None in the non-adaptive modes
    qp: QpResult | None  # None when nothing was asked (zero twist)
    events: tuple[CoreEvent, ...] = ()
    # (note, accepted, the fault it cleared, the fault the same cycle then found: None if none, why its
    # sender may not reset now: None if it may)
    reset_replies: tuple[tuple[str, bool, str | None, str | None, str | None], ...] = ()
    mode_replies: tuple[tuple[Mode, bool, str], ...] = ()  # (mode, accepted, reason)

    @classmethod
    def still(cls, t: float, state: State, mode: Mode, fbg=None, handle=None, events=()) -> CycleOutput:
        """A cycle that commands nothing: zero joint rates and twists, no kinematics, adaptive law or QP."""
        zero6 = np.zeros(6)
        return cls(t=t, q_dot=np.zeros(5), state=state, mode=mode, v_user_body=zero6, v_des_body=zero6, kin=None,
                   fbg=fbg, handle=handle, adaptive=None, qp=None, events=tuple(events))  # fmt: skip


def _senders(senders: tuple, n: int) -> tuple:
    """The senders of ``n`` requests: those given, by index, then None (the node's own) for the rest."""
    return (*senders[:n], *(None,) * (n - len(senders)))


class FollowerCore:
    """State of the follower controller between cycles, and its step function."""

    def __init__(
        self, model: SherModel, config: Config, mode: Mode = Mode.TELEOPERATION, drive_timeout_s: float | None = None,
        timer=None, reference: bool = False,
    ) -> None:  # fmt: skip
        """``timer``: what the QP's solve time is measured with (default the host's perf_counter; a
        virtual clock's holds still, so a run's outputs depend on its inputs alone). ``reference``:
        the numpy and Clarabel implementations instead of the compiled kernels (the tests compare
        the two)."""
        self.model = model
        self.config = config
        self.dt = config.control.dt
        self.mode = mode
        self.state = State.IDLE
        self.rejected: Counter[str] = Counter()
        self.fault_reason: str | None = None
        self.leader: str | None = None  # leader holding the engagement
        # the leader whose session it is, from its engage until the follower is idle again (through a hold
        # and a fault): while there is one, only it or an operator may change the mode or reset
        self.session_leader: str | None = None
        self.watchdog_trips = 0
        self.last_trip_age_s: float | None = None  # age of the newest sample when the watchdog tripped
        self.last_trip_gap_s: float | None = None  # time since the previous cycle at that trip
        self._t_prev_cycle = -math.inf
        self._cycle_gap_s = math.inf  # time since the previous cycle (its readings taken or not)
        self._tracker = (TeleopTracker if reference else CompiledTeleopTracker)(config.control.teleoperation)
        self._admittance = Admittance(config.control.admittance, self.dt)
        self._adaptive = (AdaptiveScleraForce if reference else CompiledAdaptive)(config.control.adaptive)
        drive = DriveModel.from_config(config.control.readings, model.limits)
        if reference:
            self._qp = ReferenceQp(JOINT_NAMES, model.limits, config.qp, self.dt, drive, timer)
        else:
            self._qp = CompiledQp(JOINT_NAMES, model.limits, config.qp, self.dt, drive, timer)
        self._checks = ReadingChecks(model.limits)
        # the drive's own command timeout (the backend's ``command_timeout_s``): the simulated drive's by default
        timeout = config.sim.robot.command_timeout_s if drive_timeout_s is None else drive_timeout_s
        self._kinematics = model.kinematics if reference else PoeKinematics(model)
        health = ReadingHealth if reference else CompiledReadingHealth
        self._health = health(config.control.readings, model.limits, timeout)
        self._fused_checks = not reference  # the three readings' checks in one compiled call
        self._compiled_control = not reference  # and the twist, the adaptive law and the QP in another
        self._q_dot_sent = ZERO5  # the command of the previous cycle (what the drive applied since)
        self._moving = 1e-3 * model.limits.velocity  # joints slower than this are at rest (for the stop's shaping)
        self._moving_l = self._moving.tolist()
        self._reported: set[str] = set()  # rejection kinds reported as events until that sensor is good again
        self._bad_reason: str | None = None  # the newest rejection of a reading the cycle needed
        self._v_max_tol = (model.limits.velocity * (1 + 1e-9)).tolist()
        control = config.control
        self._watchdog_s = control.watchdog_ms * 1e-3
        self._engage_window_s = control.teleoperation.engage_window_ms * 1e-3
        self._fbg_stale_s = control.fbg_stale_ms * 1e-3
        security = config.security
        self._max_rate_hz, self._clock_slack_s = security.max_sample_rate_hz, security.clock_slack_ms * 1e-3
        self._tip_speed_max, self._cp_jump_margin = config.qp.tip_speed_max_m_s, security.cp_jump_margin_m
        senders = security.max_senders
        # per leader (bounded, the engaged one never dropped): (epoch, follower time of its last
        # accepted sample) of the epoch it last engaged; and (epoch, seq) of its newest sample
        self._engaged_epochs: LruDict[str, tuple[int, float]] = LruDict(senders, lambda: self.leader)
        self._last_seen: LruDict[str, tuple[int, int]] = LruDict(senders, lambda: self.leader)
        self._engaged_t0 = 0  # sender time at which the followed epoch began
        self._min_offset_s = 0.0  # smallest arrival minus send time of the followed stream (s)
        self._ooo_count = 0  # samples of the followed stream the link found no one sender can have put
        self._refused: str | None = None  # the leader last told it is refused
        self._ignored_epoch: tuple[str, int] | None = None  # an epoch refused as already running
        self._pedal = False
        self._bad_cycles = 0
        self._qp_failures = 0
        self.qp_failures_total = 0  # cycles whose QP gave no (certified) answer, since start
        if self._compiled_control:
            # what the control kernel takes besides its parts' own state: copies of the readings (one type
            # each, whatever a backend hands in), the cooperative twist, what ran
            self._q_in, self._q_dot_in, self._v_in = np.zeros(5), np.zeros(5), np.zeros(6)
            self._moving_in = np.array(self._moving, dtype=float)
            self._info = np.zeros(INFO, dtype=np.int64)
            self._warm_up_control()

    @property
    def qp_fallbacks(self) -> int:
        """Cycles whose active-set answer was not certified, so that Clarabel solved them."""
        return self._qp.fallbacks

    @property
    def followed(self) -> tuple[str, int] | None:
        """The stream the core follows (leader id, epoch), or None."""
        if self.state != State.FOLLOWING or self.leader is None or self._tracker.epoch is None:
            return None
        return self.leader, self._tracker.epoch

    @property
    def compliance(self) -> tuple[float, float]:
        """The adaptive controller's current estimate of the sclera's compliance (m/N, x and y of {B})."""
        return tuple(self._adaptive.compliance)

    # ----------------------------------------------------------------- requests
    def refusal_of(self, sender: Sender | None) -> str | None:
        """Why ``sender`` may not change the mode or reset now (None: it may). While a leader's session
        lasts (engaged, in hold, or faulted during it; another leader taking over in its hold does not
        end it), only that leader or an operator may; before one began and once the follower is idle
        again, any leader or operator. ``None`` is the node's own request (a rig, a test)."""
        holder = self.session_leader
        if sender is None or holder is None or sender.role != LEADER or sender.name == holder:
            return None
        return (f"refused: this is leader {holder!r}'s session ({self.state}); only that leader or an operator "
                f"may change the mode or reset, not {sender}")  # fmt: skip

    def request_mode(
        self, mode: Mode, events: list[CoreEvent] | None = None, sender: Sender | None = None
    ) -> tuple[bool, str]:
        """Switch the control mode; refused (with the reason) while engaged or faulted, or when ``sender``
        may not (``refusal_of``). The change of state it makes is added to ``events``."""
        why = self.refusal_of(sender)
        if why is not None:
            return False, why
        if mode == self.mode:
            return True, f"already in {mode}"
        if not accepts_mode_change(self.state):
            if self.state == State.FAULT:
                return False, f"refused: the follower is in fault ({self.fault_reason}); reset it first"
            return False, "refused: the operator is engaged; release (clutch) before changing mode"
        self._apply(Event.MODE_CHANGE, [] if events is None else events, f"mode {self.mode} -> {mode}", ev.REQUEST)
        if not (self.mode.is_adaptive and mode.is_adaptive):  # between adaptive modes a relief carries on
            self._adaptive.deactivate()
        self.mode = mode
        self._admittance.filtered[:] = 0.0
        self.leader = None
        return True, f"mode is now {mode}"

    def stop(self, reason: str) -> tuple[CoreEvent, ...]:
        """Stop following (node shutting down): to hold, as a clutch would. Returns the events."""
        events: list[CoreEvent] = []
        if self.state == State.FOLLOWING:
            self._apply(Event.RELEASE, events, reason, ev.STOPPING)
        return tuple(events)

    def reset_fault(self, events: list[CoreEvent] | None = None) -> bool:
        """Clear a fault: back to idle, a new engage is needed. The change of state is added to ``events``."""
        if self.state != State.FAULT:
            return False
        self._apply(Event.RESET, [] if events is None else events, f"fault cleared ({self.fault_reason})", ev.REQUEST)
        self.fault_reason = None
        self._bad_cycles = self._qp_failures = 0
        self._adaptive.deactivate()
        self._health.reset()
        self._reported.clear()
        return True

    def fault(self, reason: str, cause: str = ev.OUTSIDE) -> tuple[CoreEvent, ...]:
        """Fault from outside the cycle (an exception in the node's cycle, a stalled loop):
        nothing moves until ``reset_fault``. Returns the events."""
        events: list[CoreEvent] = []
        self._fault(reason, events, cause)
        self._q_dot_sent = ZERO5
        return tuple(events)

    # ----------------------------------------------------------------- the cycle
    def step(self, inp: CycleInput) -> CycleOutput:
        """One cycle: the requests it carries first (resets, an outside fault, mode changes), then
        the control step on its readings. Deterministic: the same inputs from the same state give
        the same outputs."""
        if not (inp.reset_requests or inp.fault is not None or inp.mode_requests):
            return self._step(inp)
        events: list[CoreEvent] = []
        resets = []
        cleared = None  # the fault a reset of this cycle cleared: a second one (two operators, a repeated put) is
        # (who may reset is judged by the fault's session, before any reset clears it)
        senders = _senders(inp.reset_senders, len(inp.reset_requests))
        whys = [self.refusal_of(sender) if self.state == State.FAULT else None for sender in senders]
        for note, why in zip(inp.reset_requests, whys):  # answered the same, not "not in fault" over the reply
            was = self.fault_reason  # that cleared it
            ok = why is None and self.reset_fault(events)
            if ok:
                cleared = was
            elif cleared is not None and why is None:
                ok, was = True, cleared
            resets.append((note, ok, was, why))
        if inp.fault is not None:
            events.extend(self.fault(inp.fault, ev.LOOP_STALL))
        senders = _senders(inp.mode_senders, len(inp.mode_requests))
        modes = tuple((mode, *self.request_mode(mode, events, sender))
                      for mode, sender in zip(inp.mode_requests, senders, strict=True))  # fmt: skip
        out = self._step(inp)
        again = self.fault_reason if self.state == State.FAULT else None  # a reset taken, then a new fault
        replies = tuple((note, ok, was, again if ok else None, why) for note, ok, was, why in resets)
        return out._replace(events=(*events, *out.events), reset_replies=replies, mode_replies=modes)

    def _step(self, inp: CycleInput) -> CycleOutput:
        events: list[CoreEvent] = []
        mode = self.mode
        tele = mode.is_teleoperation
        t = inp.t
        self._cycle_gap_s, self._t_prev_cycle = t - self._t_prev_cycle, t

        if inp.backend_fault is not None:
            self._fault(inp.backend_fault, events, ev.BACKEND)
        joints, fbg, handle, bad = self._checked_readings(inp, events)
        if bad:
            self._bad_cycles += 1
            if self._bad_cycles >= self.config.control.sensor_fault_cycles:
                self._fault(
                    f"{self._bad_reason} ({self._bad_cycles} consecutive cycles refused)", events, ev.READINGS_REFUSED
                )
            return self._idle_output(inp, joints, fbg, handle, events)
        self._bad_cycles = 0

        kin = self._kinematics(joints.q)
        if handle is not None and not tele:
            self._admittance.update(handle.wrench_body)
        if tele:
            self._leader_events(inp, kin, events)
            self._pedal = inp.pedal  # a pedal held into a cooperative mode is no press: release it first
        else:
            self._pedal_events(inp, handle, events)

        if self._compiled_control:
            v_user, v_des, adaptive, qp = self._control_compiled(t, kin, joints, fbg, tele, mode, events)
        else:
            v_user, v_des, adaptive, qp = self._control_reference(t, kin, joints, fbg, tele, mode, events)
        q_dot = ZERO5
        if qp is not None:
            if qp.ok:
                self._qp_failures = 0
                q_dot = qp.q_dot
            else:
                self._qp_failures += 1
                self.qp_failures_total += 1
                events.append(
                    CoreEvent(Kind.QP_FAILED, qp.status, f"QP failed ({qp.status}); commanding zero joint velocity")
                )
                if self._qp_failures >= self.config.control.qp_fault_cycles:
                    self._fault(f"{self._qp_failures} consecutive QP failures ({qp.status})", events, ev.QP_FAILURES)
        if not self._command_is_safe(q_dot):
            self._fault(f"computed joint velocity {q_dot} is not within the limits", events, ev.LIMITS)
            q_dot = ZERO5
        if self.state == State.FAULT:
            q_dot = ZERO5
        self._q_dot_sent = q_dot
        return CycleOutput(
            t=t,
            q_dot=q_dot,
            state=self.state,
            mode=mode,
            v_user_body=v_user,
            v_des_body=v_des,
            kin=kin,
            fbg=fbg,
            handle=handle,
            adaptive=adaptive,
            qp=qp,
            events=tuple(events),
        )

    # ----------------------------------------------------------------- the control part of a cycle
    def _control_reference(self, t, kin, joints, fbg, tele, mode, events):
        """The user's twist, the adaptive law, the QP: (v_user, v_des, adaptive output, QP result)."""
        v_user = np.zeros(6)
        if self.state == State.FOLLOWING:
            v_user = self._tracker.twist(kin, t) if tele else self._admittance.twist()
        v_des = v_user
        adaptive = None
        engaged_or_held = self.state in (State.FOLLOWING, State.HOLD)
        if mode.is_adaptive and (engaged_or_held or (self.state == State.IDLE and self._adaptive.relieving)):
            # The adaptive law acts on the lateral velocity of the shaft where it meets the
            # sclera, which is what changes F_s; the user's rotation is kept. With the shaft
            # point at (0, 0, -c) in {B}: v_sclera = v + w x (0, 0, -c), whose x, y parts are
            # (v_x - c w_y, v_y + c w_x).
            length = self.model.tool_length
            c = length - min(max(fbg.depth, 0.0), length)
            vx, vy, _, wx, wy, _ = v_user.tolist()
            user_sclera_xy = (vx - c * wy, vy + c * wx)
            was_active = tuple(self._adaptive.active)
            # Outside following it only relieves; in idle (a relief carried over a mode change) it
            # only finishes that relief.
            following = self.state == State.FOLLOWING
            adaptive = self._adaptive.step(t, fbg.fs_body, user_sclera_xy, following, engaged_or_held)
            _adaptive_events(was_active, adaptive.active, fbg, events)
            if adaptive.active[0] or adaptive.active[1]:
                v_des = v_user.copy()
                if adaptive.active[0]:
                    v_des[0] = adaptive.velocity_body_xy[0] + c * wy
                if adaptive.active[1]:
                    v_des[1] = adaptive.velocity_body_xy[1] - c * wx
                if tele and self.state == State.FOLLOWING:
                    self._tracker.reanchor_body_axes(kin, adaptive.active)
        # Nothing asked while the joints still move (a release, a hold, the deadband): the stop goes
        # through the QP's shaping too, which commands zero unless the drive, braking each joint at its
        # own limit, would bend the motion into the eye (then it brakes along the motion's line).
        asked = any_nonzero(v_des)
        braking = not asked and self.state != State.FAULT and any(
            abs(v) > m for v, m in zip(joints.q_dot.tolist(), self._moving_l, strict=True))  # fmt: skip
        qp = self._qp.step(kin, v_des, joints.q_dot) if asked or braking else None
        return v_user, v_des, adaptive, qp

    def _control_compiled(self, t, kin, joints, fbg, tele, mode, events):
        """``_control_reference`` in one kernel call (``follower.core_compiled``)."""
        state = self.state
        following = state == State.FOLLOWING
        engaged_or_held = following or state == State.HOLD
        track = following and tele
        tracker, law, qp, info = self._tracker, self._adaptive, self._qp, self._info
        if following and not tele:
            self._v_in[:] = self._admittance.twist()
        else:
            self._v_in[:] = 0.0
        run_adaptive = mode.is_adaptive and (engaged_or_held or (state == State.IDLE and law.relieving))
        fx = fy = depth = 0.0
        if run_adaptive:
            fx, fy = fbg.fs_body.tolist()
            depth = float(fbg.depth)
        self._q_in[:], self._q_dot_in[:] = joints.q, joints.q_dot
        v_user, v_des = np.empty(6), np.empty(6)
        t0 = qp._timer()  # (the QP's time then includes the twist's and the law's: under a microsecond)
        control_step(tracker._state, tracker._params, track, t - tracker.last_rx <= tracker._ff_timeout_s, self._v_in,
                     kin.p_spatial_tip, kin.R_spatial_body, kin.p_spatial_body, kin.J_body, kin.J_tip_linear_spatial,
                     self._q_in, self._q_dot_in, self._moving_in, law._state, law._params, law._out, run_adaptive,
                     float(t), fx, fy, depth, self.model.tool_length, following, engaged_or_held, track,
                     state != State.FAULT, qp.P, qp.S, qp._L, qp.x, qp._state, qp._work, qp._index, qp.q_dot,
                     qp.result, v_user, v_des, info)  # fmt: skip
        ran, was_x, was_y, _, _, qp_ran, code, mask, iterations = info.tolist()  # (core_compiled's layout)
        adaptive = None
        if ran:
            adaptive = law.output()
            _adaptive_events((bool(was_x), bool(was_y)), adaptive.active, fbg, events)
        if not qp_ran:
            return v_user, v_des, adaptive, None
        if code == FALLBACK:
            return v_user, v_des, adaptive, qp._fallback(t0, iterations)
        return v_user, v_des, adaptive, qp._result(code != NON_FINITE, STATUS[code], mask, iterations, t0)

    def _warm_up_control(self) -> None:
        """Compile (or load from numba's cache) the control kernel, on copies of its parts' state."""
        tracker, law, qp = self._tracker, self._adaptive, self._qp
        kin = self._kinematics(np.zeros(5))
        control_step(tracker._state.copy(), tracker._params, True, True, self._v_in, kin.p_spatial_tip,
                     kin.R_spatial_body, kin.p_spatial_body, kin.J_body, kin.J_tip_linear_spatial, self._q_in,
                     self._q_dot_in, self._moving_in, law._state.copy(), law._params, law._out.copy(), True, 0.0,
                     0.0, 0.0, 0.0, self.model.tool_length, True, True, True, True, qp.P.copy(), qp.S.copy(),
                     qp._L.copy(), qp.x.copy(), qp._state.copy(), qp._work.copy(), qp._index.copy(), qp.q_dot.copy(),
                     qp.result.copy(), np.empty(6), np.empty(6), self._info.copy())  # fmt: skip

    # ----------------------------------------------------------------- helpers
    def _checked_readings(
        self, inp: CycleInput, events: list[CoreEvent]
    ) -> tuple[JointReading | None, FbgReading | None, WrenchReading | None, bool]:
        """Validated readings (None where rejected) and whether a needed one was rejected.

        Every reading is checked in every mode (alone, then over time: ``ReadingHealth``);
        the joints are needed in every mode, the FBG in the adaptive modes, the handle wrench
        in the cooperative modes. A sensor fault of a needed reading faults the core at once;
        of another, the reading is only refused (published as null) and counted."""
        mode = self.mode
        tele, adaptive = mode.is_teleoperation, mode.is_adaptive
        checks, health, t = self._checks, self._health, inp.t
        joints, fbg, handle = inp.joints, inp.fbg, inp.handle
        codes = None  # per reading, what the compiled checks found (None: the reference checks all)
        if self._fused_checks:
            if not health.readings(t, joints, fbg, handle, self._q_dot_sent, tele, self._fbg_stale_s):
                if self._reported:
                    self._good("joints"), self._good("fbg"), self._good("handle")
                return joints, fbg, handle, False
            codes = health.codes
        bad = False
        try:
            if codes is None or codes[C_JOINTS] == SLOW:
                checks.joints(joints)
                health.joints(t, joints, self._q_dot_sent)
            elif codes[C_JOINTS] != OK:
                health.joint_fault(codes[C_JOINTS], codes[C_JOINT], joints)
            self._good("joints")
        except InvalidInput as exc:
            joints, bad = None, self._reject("joints", exc, events, True)
        try:
            if codes is None or codes[C_FBG] == SLOW:
                checks.fbg(fbg)
                health.fbg(t, fbg, self._fbg_stale_s)
            self._good("fbg")
        except InvalidInput as exc:
            fbg, bad = None, self._reject("fbg", exc, events, adaptive) or bad
        try:
            if codes is None or codes[C_HANDLE] == SLOW:
                checks.wrench(handle)
                health.handle(t, handle)
            self._good("handle")
        except InvalidInput as exc:
            handle, bad = None, self._reject("handle", exc, events, not tele) or bad
        if tele and fbg is not None and handle is not None:  # the hand is off the handle
            try:
                if codes is None or codes[C_FBG_HANDLE] == SLOW:
                    health.fbg_against_handle(t, fbg, handle)
                elif codes[C_FBG_HANDLE] != OK:
                    health.fbg_mismatch()
            except SensorFault as exc:
                fbg, bad = None, self._reject("fbg", exc, events, adaptive) or bad
        return joints, fbg, handle, bad

    def _reject(self, sensor: str, exc: InvalidInput, events: list[CoreEvent], needed: bool) -> bool:
        """Count a rejected reading and report it (once until that sensor is good again); a
        sensor fault of a needed reading faults the core. Returns whether the cycle needed it."""
        self.rejected[exc.kind] += 1
        key = f"{sensor}:{exc.kind}"
        if key not in self._reported:
            self._reported.add(key)
            events.append(CoreEvent(Kind.READING_REJECTED, exc.kind, str(exc)))
        if needed:
            self._bad_reason = f"{exc.kind}: {exc.reason}"
            if isinstance(exc, SensorFault):
                self._fault(self._bad_reason, events, exc.kind)
        return needed

    def _good(self, sensor: str) -> None:
        if self._reported:
            self._reported -= {k for k in self._reported if k.startswith(sensor + ":")}

    def _apply(self, event: Event, events: list[CoreEvent], note: str, cause: str) -> None:
        before = self.state
        self.state = transition(self.state, event)
        if self.state == State.IDLE:
            self.session_leader = None  # a session ends when the follower is idle again
        text = f"{event}: {note} ({before} -> {self.state})"
        events.append(CoreEvent(Kind(event.value), cause, text, before.value, self.state.value))
        if self.state != State.FOLLOWING:
            if self.leader is not None:  # the epoch it followed ended with its last accepted sample
                self._engaged_epochs[self.leader] = (self._tracker.epoch, self._tracker.last_rx)
            self.leader = None

    def _fault(self, reason: str, events: list[CoreEvent], cause: str) -> None:
        if self.state != State.FAULT:
            self.fault_reason = reason
            self._apply(Event.FAULT, events, reason, cause)
            self._adaptive.deactivate()

    def _leader_events(self, inp: CycleInput, kin: Kinematics, events: list[CoreEvent]) -> None:
        """Engage / release / refuse / watchdog from the newest sample of each leader."""
        for sample, t_rx in inp.servo:
            self._leader_sample(sample, t_rx, kin, events)
        if self.state == State.FOLLOWING:
            self._out_of_order(inp, events)
        if self.state == State.FOLLOWING:
            age = inp.t - self._tracker.last_rx
            if age > self._watchdog_s:
                self.watchdog_trips += 1
                self.last_trip_age_s = age
                gap = self._cycle_gap_s
                self.last_trip_gap_s = gap if gap < math.inf else None  # None: on the first cycle
                note = f"no valid leader sample for {age * 1e3:.1f} ms"
                if stalled_for_the_watchdog(gap, self._watchdog_s):
                    note += (f"; this loop itself had not run for {gap * 1e3:.1f} ms (its computer overloaded, "
                             "or the process stopped: docs/performance.md, 'A full machine')")  # fmt: skip
                self._apply(Event.TIMEOUT, events, note, ev.WATCHDOG)

    def _leader_sample(self, s: ServoCr, t_rx: float, kin: Kinematics, events: list[CoreEvent]) -> None:
        """One leader's newest sample. Its id is the one its key carries (the link drops a
        sample whose payload id differs; under TLS the access control lets only that
        leader's certificate put there). Rules (docs/protocol.md, "Rules the follower applies";
        docs/security.md): nothing a sender claims outlives the watchdog window unless it is
        followed, and a stream that cannot be the engaged one puts the follower in hold."""
        key = (s.epoch, s.seq)
        if self._last_seen.swap(s.leader, key) == key:
            return  # the same sample as last cycle (a ring of one is read every cycle)
        if self.state == State.FOLLOWING and s.leader != self.leader:
            self.rejected["foreign_leader"] += 1
            if self._refused != s.leader:
                self._refused = s.leader
                text = f"refused leader {s.leader!r}: leader {self.leader!r} holds the engagement"
                events.append(CoreEvent(Kind.LEADER_REFUSED, "foreign_leader", text))
            return
        if self.state == State.FOLLOWING:
            self._engaged_sample(s, t_rx, kin, events)
        elif s.engaged and self.state != State.FAULT:
            self._try_engage(s, t_rx, kin, events)

    def _engaged_sample(self, s: ServoCr, t_rx: float, kin: Kinematics, events: list[CoreEvent]) -> None:
        """A sample carrying the engaged leader's id: its stream, a new epoch of it, or another
        stream under the same id (then hold, naming both)."""
        tr = self._tracker
        t_last, seq_last = tr.last_t_ns, tr.last_seq
        if s.epoch == tr.epoch and s.t0 == self._engaged_t0:
            if s.seq <= seq_last:
                if s.t > t_last:  # older seq but a later send time: not this stream
                    self._conflict(s, "an older seq with a later send time", events)
                else:
                    self.rejected["stale_seq"] += 1  # reordered or replayed: takes no effect anyway
                return
            reason = self._implausible(s, t_rx)
            if reason is not None:
                self._conflict(s, reason, events)
                return
            if not self._cp_plausible(s.cp, tr.cp, (s.t - t_last) * 1e-9):
                self.rejected["cp_jump"] += 1
                return
            tr.update(s, t_rx)
            self._min_offset_s = min(self._min_offset_s, t_rx - s.t * 1e-9)
            if not s.engaged:
                self._apply(Event.RELEASE, events, f"leader {s.leader!r} released", ev.LEADER_RELEASED)
            return
        if s.epoch > tr.epoch and s.engaged:
            if s.t0 < t_last:  # a new epoch begins after the current one's last sample, in its clock
                self._conflict(s, f"a new epoch that began {(t_last - s.t0) * 1e-6:.1f} ms before "
                               "the followed stream's last sample", events)  # fmt: skip
                return
            ahead_s = self._runs_ahead(s, t_rx)  # the same sender's new epoch: the same clock
            if ahead_s is not None:
                self._conflict(s, f"a new epoch whose send time runs {ahead_s * 1e3:.1f} ms ahead of what the "
                               "followed stream's arrivals allow", events)  # fmt: skip
                return
            self._try_engage(s, t_rx, kin, events)
            return
        if s.epoch == tr.epoch:
            self._conflict(s, f"the followed epoch with another start time (t0 {s.t0}, not {self._engaged_t0})", events)
        elif s.epoch < tr.epoch and s.t > t_last:
            self._conflict(s, "an older epoch with a later send time", events)
        elif s.epoch < tr.epoch:
            self.rejected["old_epoch"] += 1
        # a newer epoch that is not engaged: nothing to follow, nothing recorded

    def _out_of_order(self, inp: CycleInput, events: list[CoreEvent]) -> None:
        """Another sender under the followed id that stays ahead of it in seq: the link sees
        every sample of the followed stream and counts those one sender cannot have put
        (``bridge.intake.StreamOrder``), which the core would see only as stale ones."""
        report = inp.out_of_order
        if report is None or report.leader != self.leader or report.epoch != self._tracker.epoch:
            return
        if report.count > self._ooo_count:
            self._ooo_count = report.count
            why = f"{report.why} (one sender never reuses a seq, and its samples arrive in order)"
            self._conflict_with(report.leader, report.epoch, report.seq, report.t, why, events)

    def _implausible(self, s: ServoCr, t_rx: float) -> str | None:
        """Why ``s`` cannot be the next sample of the followed stream (None if it can): its
        send time must not go back, nor run ahead of the arrival times by more than the
        clock slack, and its seq cannot advance faster than ``max_sample_rate_hz``."""
        tr = self._tracker
        dt_sender_s = (s.t - tr.last_t_ns) * 1e-9
        if dt_sender_s < 0.0:
            return f"its send time is {-dt_sender_s * 1e3:.3f} ms before the followed stream's last"
        ahead_s = self._runs_ahead(s, t_rx)
        if ahead_s is not None:
            return f"its send time runs {ahead_s * 1e3:.1f} ms ahead of what the stream's arrivals allow"
        if s.seq - tr.last_seq > 1 + dt_sender_s * self._max_rate_hz:
            return f"seq advanced by {s.seq - tr.last_seq} in {dt_sender_s * 1e3:.3f} ms of its clock"
        return None

    def _runs_ahead(self, s: ServoCr, t_rx: float) -> float | None:
        """How far (s) ``s``'s send time runs ahead of what the followed stream's arrivals allow,
        if that is more than the clock slack (else None). Arrival minus send time is the clock
        offset plus the delay, so it is never below the smallest value the stream has shown
        (tracked downwards, which follows clock drift); a late arrival only raises it."""
        ahead_s = self._min_offset_s - (t_rx - s.t * 1e-9)
        return ahead_s if ahead_s > self._clock_slack_s else None

    def _cp_plausible(self, cp, cp_last, dt_s: float) -> bool:
        """``cp`` moved from ``cp_last`` by at most the tip speed limit over ``dt_s`` plus the margin."""
        bound = self._tip_speed_max * max(dt_s, 0.0) + self._cp_jump_margin
        dx, dy, dz = cp[0] - cp_last[0], cp[1] - cp_last[1], cp[2] - cp_last[2]
        return dx * dx + dy * dy + dz * dz <= bound * bound

    def _conflict(self, s: ServoCr, reason: str, events: list[CoreEvent]) -> None:
        self._conflict_with(s.leader, s.epoch, s.seq, s.t, reason, events)

    def _conflict_with(self, leader: str, epoch: int, seq: int, t: int, reason: str, events: list[CoreEvent]) -> None:
        """Two streams claim the engaged leader's id: hold, and say which two."""
        tr = self._tracker
        self.rejected["conflicting_stream"] += 1
        self._apply(
            Event.RELEASE,
            events,
            f"two streams claim leader {leader!r}: the followed one (epoch {tr.epoch}, seq {tr.last_seq}, "
            f"t {tr.last_t_ns}) and another (epoch {epoch}, seq {seq}, t {t}): {reason}; holding, "
            "re-engage to resume",
            ev.CONFLICTING_STREAM,
        )

    def _try_engage(self, s: ServoCr, t_rx: float, kin: Kinematics, events: list[CoreEvent]) -> None:
        """Engage ``s``'s epoch if it is new: newer than the epoch this leader last engaged, or
        any other one once that epoch has had no accepted sample for the watchdog window (so
        no packet, whatever epoch it claims, keeps a leader out for longer than that)."""
        held = self._engaged_epochs.get(s.leader)
        if held is not None:
            epoch, rx_last = held
            if self.leader == s.leader:
                rx_last = self._tracker.last_rx
            if not (s.epoch > epoch or (s.epoch != epoch and t_rx - rx_last > self._watchdog_s)):
                if s.epoch < epoch:
                    self.rejected["old_epoch"] += 1
                return
        if (s.t - s.t0) * 1e-9 > self._engage_window_s:
            if (s.leader, s.epoch) != self._ignored_epoch:
                self._ignored_epoch = (s.leader, s.epoch)
                self.rejected["stale_engage"] += 1
                text = (f"ignored epoch {s.epoch} of leader {s.leader!r}: it began "
                        f"{(s.t - s.t0) * 1e-6:.0f} ms before its first sample seen here; re-engage")  # fmt: skip
                events.append(CoreEvent(Kind.EPOCH_IGNORED, "stale_engage", text))
            return
        if not self._cp_plausible(s.cp, (0.0, 0.0, 0.0), (s.t - s.t0) * 1e-9):
            self.rejected["cp_jump"] += 1  # an epoch begins at zero motion
            return
        offset = t_rx - s.t * 1e-9
        if self.state == State.FOLLOWING and self.leader == s.leader:  # its new epoch: its clock goes on
            offset = min(offset, self._min_offset_s)
        self._tracker.engage(s, kin, t_rx)
        self._engaged_t0 = s.t0
        self._min_offset_s = offset
        self._ooo_count = 0
        self._engaged_epochs[s.leader] = (s.epoch, t_rx)
        self._apply(Event.ENGAGE, events, f"epoch {s.epoch} from leader {s.leader!r}", ev.LEADER_EPOCH)
        self.leader = s.leader
        if self.session_leader is None:  # a session is its first leader's until the follower is idle again:
            self.session_leader = s.leader  # another leader engaging in its hold drives, but gets no say on its
            # mode or resets (found by review: engaging for 20 ms, then releasing, made it the session's)
        self._refused = None

    def _pedal_events(self, inp: CycleInput, handle: WrenchReading | None, events: list[CoreEvent]) -> None:
        """Cooperative modes: the pedal engages and releases; a stale wrench is a timeout."""
        if inp.pedal and not self._pedal and self.state != State.FAULT:
            self._apply(Event.ENGAGE, events, "pedal pressed", ev.PEDAL)
            self.session_leader = None  # the hand at the robot: no leader's session
        elif not inp.pedal and self._pedal:
            self._apply(Event.RELEASE, events, "pedal released", ev.PEDAL)
        self._pedal = inp.pedal
        if self.state == State.FOLLOWING:
            age = math.inf if handle is None else inp.t - handle.t
            if age > self._watchdog_s:
                self._apply(Event.TIMEOUT, events, "no valid handle wrench within the watchdog timeout", ev.WATCHDOG)

    def _command_is_safe(self, q_dot: np.ndarray) -> bool:
        """Last line of defence: one finite rate per joint, each within its velocity limit (NaN fails
        the test, and so does a command of another length)."""
        values = q_dot.tolist()
        if len(values) != len(self._v_max_tol):
            return False
        for x, v in zip(values, self._v_max_tol):  # (a plain loop: a generator costs more than these five tests)
            if not abs(x) <= v:
                return False
        return True

    def _idle_output(self, inp, joints, fbg, handle, events) -> CycleOutput:
        self._q_dot_sent = ZERO5
        return CycleOutput.still(inp.t, self.state, self.mode, fbg, handle, events)


def _adaptive_events(was: tuple[bool, bool], now, fbg: FbgReading, events: list[CoreEvent]) -> None:
    """The adaptive law's activations and releases of this cycle, as events."""
    for i, axis in enumerate("xy"):
        if now[i] != was[i]:
            word = "on" if now[i] else "off"
            kind = Kind.ADAPTIVE_ON if now[i] else Kind.ADAPTIVE_OFF
            text = f"adaptive {axis} {word} at F_s{axis} = {1e3 * fbg.fs_body[i]:.1f} mN"
            events.append(CoreEvent(kind, axis, text))
