"""Mid-level optimizer: joint rates from a desired body twist, limits that keep its direction.

The paper's J^+ = J^T (J J^T)^-1 (eq. 8) is the right inverse of a wide matrix; J_SB is 6x5
and J J^T is singular. Instead, every cycle:

1. The motion asked: x0 = argmin (J qd - V)^T W (J qd - V) + lambda |qd|^2, the damped
   weighted least squares (closed form), W = diag(w_lin x3, w_ang x2, w_roll) with
   w_roll = 0 (SHER cannot roll the tool).
2. Limits that scale motion shrink it along its own direction: the joint velocity limits
   and the tip speed limit give the largest s0 in [0, 1] with s0 x0 inside them, and the
   problem is built for s0 V (``prescale``). Least squares is linear, so that is s0 x0.
3. What is truly infeasible is least squares: the joint position limits over the next
   cycle (q + qd h within [q_min, q_max]) make a box; when s0 x0 leaves it, the box
   problem ``min 1/2 qd^T H qd - g^T qd, l <= qd <= u`` is solved with Clarabel
   (``follower.clarabel_box``) and polished to its exact active set.
4. The answer x is scaled once more, by the largest s1 in [0, 1] that keeps it within the
   velocity and tip speed limits (a box answer can be faster than s0 x0 on another joint).
5. The robot's velocity loop limits each joint's acceleration on its own, which bends a
   command that changes faster (a relief started at once moves along the shaft while its
   joints catch up). Given the measured joint velocities, the answer is scaled once more so
   that no joint's command leads its velocity, in the direction it is to move, by more than
   ``accel_limit * lag_allowance`` (a step the loop makes without clipping): from rest the
   command ramps up along its own direction; braking is not delayed, unless the drive model
   predicts that a joint braking at its own limit would bend the motion into the eye: then the
   command moves from the measured velocities towards the answer along a straight line, and so
   does the motion.

So J qd = s J x with s in [0, 1]: a limit never turns the motion (towards the retina, or
along the shaft), it only shortens it; only a joint at a position limit changes the
direction, and then by dropping what that joint cannot do. What the other joints do
instead may not push the tip further into the eye than the asked motion does: the box
answer's speed along -z_B (insertion) is bounded by max(0, the asked motion's); where it
would exceed that, the answer is moved back towards the asked motion shortened into the box
(s x0, which keeps the direction exactly), as far as needed and no further (``insertion``
among the active limits). Building the problem
(``QpBuilder.build``, an inspectable ``QpProblem``) is separate from solving it
(``ClarabelQp.solve``), so the QP of any cycle can be logged and replayed; the
``QpResult`` can check itself against the problem (``QpResult.violations``).
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
from scipy.linalg.lapack import dposv

from common.config import QpConfig
from common.kinematics import JointLimits, Kinematics
from common.vec import all_finite, norm
from follower.drive_model import DriveModel
from follower.qp.clarabel_box import ClarabelData, new_clarabel_solver, polish

N = 5
BOX_CAP = 100.0  # position-limit rates beyond 100 v_max are clipped there (they never bind after the prescale)
AT_BOUND = 1e-4  # a joint rate within this fraction of v_max of a bound is at that bound
AT_LIMIT = 1e-5  # a speed within this fraction of its limit is at that limit
BLEND_STEPS = 12  # bisection steps for the share of the straight line a bending command needs (1/4096)
INSERTION_SLACK = 1e-9  # m/s: a predicted speed into the eye within this of the allowed one is not a bend
INSERTION_ROUNDING = 1e-15  # m/s: an answer's speed into the eye this little above the allowed one is rounding
CLOSED_FORM = ("Unconstrained", "ActiveSet")  # statuses of answers found without Clarabel


class QpProblem(NamedTuple):
    """One cycle's problem: the asked motion, its limits, and the box least squares."""

    H: np.ndarray  # 5x5, J^T W J + lambda I
    g: np.ndarray  # (5,), J^T W V times ``prescale``
    box: np.ndarray  # 2x5: row 0 lower, row 1 upper bound of qd from the position limits (each contains 0)
    free: np.ndarray  # (5,) H^-1 g: the asked motion after the prescale (NaN when not finite)
    v_max: np.ndarray  # (5,) joint velocity limits
    J_tip: np.ndarray  # 3x5, tip linear velocity in {S}
    tip_speed_max: float  # m/s
    prescale: float  # s0: the share of V kept by the velocity and tip speed limits
    insertion: np.ndarray  # (5,) tip speed along -z_B (into the eye) per joint rate
    previous: np.ndarray | None = None  # (5,) joint velocities measured now (None: no acceleration shaping)
    step_max: np.ndarray | None = None  # (5,) how far the command may lead them, accel_limit * lag_allowance
    drive: DriveModel | None = None  # the velocity loop's model (None: a command is taken as it is)
    dt: float = 0.0  # s, one cycle

    @property
    def insertion_allowed(self) -> float:
        """The largest speed into the eye an answer may have: the asked motion's, or 0 if it retracts."""
        return max(0.0, float(self.insertion @ self.free)) if all_finite(self.free) else 0.0

    @property
    def lower(self) -> np.ndarray:
        return self.box[0]

    @property
    def upper(self) -> np.ndarray:
        return self.box[1]

    def unconstrained_solution(self) -> np.ndarray:
        """(J^T W J + lambda I)^-1 J^T W (s0 V): the answer when no position limit binds."""
        return self.free


def speed_scale(x: np.ndarray, v_max: np.ndarray, J_tip: np.ndarray, tip_speed_max: float) -> float:
    """The largest s in [0, 1] with |s x_j| <= v_max_j and |J_tip s x| <= tip_speed_max."""
    s = 1.0
    for xj, vj in zip(x.tolist(), v_max.tolist()):
        if abs(xj) * s > vj:
            s = vj / abs(xj)
    tip = norm(J_tip @ x) * s
    if tip > tip_speed_max:
        s *= tip_speed_max / tip
    return s


def twist_weights(cfg: QpConfig) -> np.ndarray:
    return np.array([cfg.weight_linear] * 3 + [cfg.weight_angular] * 2 + [cfg.weight_roll])


def _cholesky_solve(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """H^-1 g for H symmetric positive definite (LAPACK directly: a fifth of ``np.linalg.solve``'s
    cost on 5x5); NaN when H or g is not finite."""
    if not (math.isfinite(float(H.sum())) and math.isfinite(float(g.sum()))):
        return np.full(N, math.nan)
    _, x, info = dposv(H, g)
    return x if info == 0 else np.linalg.solve(H, g)


class QpBuilder:
    """Builds each cycle's ``QpProblem``; the constant parts are computed once."""

    def __init__(self, limits: JointLimits, cfg: QpConfig, dt: float, drive: DriveModel | None = None) -> None:
        self.limits = limits
        self.cfg = cfg
        self._dt = dt
        self._drive = drive
        self._w = twist_weights(cfg)[:, None]
        self._damping = cfg.damping * np.eye(N)
        self._inv_horizon = 1.0 / (dt + cfg.lag_allowance_s)
        self._v_max = limits.velocity
        self._limits = np.vstack([limits.lower, limits.upper])
        cap = BOX_CAP * limits.velocity
        zero = np.zeros(N)
        self._box_low = np.vstack([-cap, zero])  # lower in [-cap, 0], upper in [0, cap]
        self._box_high = np.vstack([zero, cap])
        self._tip_speed_max = cfg.tip_speed_max_m_s
        # the robot's loop takes a step of command of a * lag (its time constant) without clipping it
        self._step_max = np.where(limits.prismatic, cfg.accel_limit_m_s2, cfg.accel_limit_rad_s2) * cfg.lag_allowance_s

    def bounds(self, q: np.ndarray) -> np.ndarray:
        """Joint-rate bounds from the position limits over dt + lag (2x5: lower, upper).

        A joint at or beyond a position limit may stop or move back inside, never further
        out: zero is always inside the box, so the problem is always feasible.
        """
        reach = (self._limits - q) * self._inv_horizon
        return np.minimum(np.maximum(reach, self._box_low), self._box_high)

    def build(self, kin: Kinematics, v_des_body: np.ndarray, previous: np.ndarray | None = None) -> QpProblem:
        """The problem at configuration ``kin.q`` for the desired body twist of {B}; ``previous``: the
        joint velocities measured now, for the acceleration shaping (None: none)."""
        J = kin.J_body
        WJ = self._w * J
        H = J.T @ WJ + self._damping
        g = WJ.T @ v_des_body
        free = _cholesky_solve(H, g)
        J_tip = kin.J_tip_linear_spatial
        prescale = speed_scale(free, self._v_max, J_tip, self._tip_speed_max) if all_finite(free) else 1.0
        return QpProblem(
            H=H,
            g=g * prescale,
            box=self.bounds(kin.q),
            free=free * prescale,
            v_max=self._v_max,
            J_tip=J_tip,
            tip_speed_max=self._tip_speed_max,
            prescale=prescale,
            insertion=-(kin.R_spatial_body[:, 2] @ J_tip),
            previous=previous,
            step_max=self._step_max,
            drive=self._drive,
            dt=self._dt,
        )


def build_problem(kin: Kinematics, v_des_body: np.ndarray, limits: JointLimits, cfg: QpConfig, dt: float) -> QpProblem:
    """One-off ``QpBuilder(limits, cfg, dt).build(kin, v_des_body)``."""
    return QpBuilder(limits, cfg, dt).build(kin, v_des_body)


class QpResult(NamedTuple):
    """What the optimizer applied, and why."""

    q_dot: np.ndarray  # (5,) applied joint rates
    ok: bool  # an answer was found (else q_dot is zero)
    status: str  # "Unconstrained" (no position limit binds), else Clarabel's status
    active: tuple[str, ...]  # e.g. ("rotation.upper.position", "x.velocity", "tip_speed")
    iterations: int
    solve_time_s: float
    tip_speed: float  # m/s of the applied joint rates
    scale: float  # s0 s1: the share of the asked motion applied (1: all of it)

    def violations(self, problem: QpProblem, rel: float = 1e-9) -> list[str]:
        """The limits this answer breaks (empty when it keeps them all), as sentences."""
        qd = self.q_dot
        out = []
        if not np.isfinite(qd).all():
            return ["joint rates are not finite"]
        if qd.any() and not (np.isfinite(problem.J_tip).all() and np.isfinite(problem.insertion).all()):
            return ["motion on a problem whose tip Jacobian is not finite (its speeds cannot be checked)"]
        tol = rel * problem.v_max
        for j in np.flatnonzero(np.abs(qd) > problem.v_max + tol):
            out.append(f"joint {j}: |{qd[j]:.6g}| exceeds its velocity limit {problem.v_max[j]:.6g}")
        for j in np.flatnonzero((qd < problem.lower - tol) | (qd > problem.upper + tol)):
            out.append(
                f"joint {j}: {qd[j]:.6g} leaves its position-limit box [{problem.lower[j]:.6g}, {problem.upper[j]:.6g}]"
            )
        speed = norm(problem.J_tip @ qd)
        if speed > problem.tip_speed_max * (1 + rel):
            out.append(f"tip speed {speed:.6g} m/s exceeds {problem.tip_speed_max:.6g}")
        inserting, allowed = float(problem.insertion @ qd), problem.insertion_allowed
        if problem.previous is not None and problem.drive is not None:  # shaped: on the way from the motion now
            allowed = max(allowed, float(problem.insertion @ problem.previous))
        if inserting > allowed + rel * problem.tip_speed_max:
            out.append(f"tip speed into the eye {inserting:.6g} m/s exceeds the asked motion's {allowed:.6g}")
        return out


class ClarabelQp:
    """The follower's optimizer: closed forms where exact, one Clarabel solver (built once, its data
    updated per cycle) for the box least squares when a position limit binds."""

    _OK = ("Solved", "AlmostSolved")

    def __init__(self, joint_names: tuple[str, ...], v_max: np.ndarray, timer=None) -> None:
        """``timer``: what ``solve_time_s`` is measured with (default ``time.perf_counter``; a node on a
        virtual clock hands its own)."""
        self.joint_names = joint_names
        self._timer = time.perf_counter if timer is None else timer
        self._solver = None
        self._v_max = np.asarray(v_max, dtype=float)
        self._v_max_list = self._v_max.tolist()
        self._data: ClarabelData | None = None
        self._at_bound = AT_BOUND * self._v_max
        self._at_bound_l = self._at_bound.tolist()
        self.use_shortcut = True  # False: Clarabel on every cycle (the tests' reference)

    def solve(self, problem: QpProblem) -> QpResult:
        t0 = self._timer()
        free = problem.free
        if not all_finite(free):
            return self._result(np.zeros(N), False, "NonFinite (the asked twist or the Jacobian)", problem, 0, t0)
        if self.use_shortcut and self._clear_of_box(problem.box, free):
            # convex problem, minimiser strictly inside the box: it is the optimum, exactly
            return self._result(free, True, "Unconstrained", problem, 0, t0)
        x, status, iterations, at_bound = self._box_least_squares(problem)
        if x is None:
            return self._result(np.zeros(N), False, status, problem, iterations, t0)
        x, held_back = self._no_unasked_insertion(problem, x)
        return self._result(x, True, status, problem, iterations, t0, at_bound, held_back)

    @staticmethod
    def _no_unasked_insertion(problem: QpProblem, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """``x`` (in the box), or the point nearest to it on the segment towards s x0 (the asked
        motion shortened into the box) whose speed into the eye is at most the asked motion's.
        Both ends are in the box, so every point between is; insertion is linear along it.
        (A safety projection in closed form: with this one constraint in the QP Clarabel would
        keep more of the lateral motion, at the price of a second active-set polish.)"""
        allowed = problem.insertion_allowed
        inserting = float(problem.insertion @ x)
        if inserting <= allowed + INSERTION_ROUNDING:  # (a rounding-level excess is no insertion: it flipped
            return x, False  # a lateral motion at a joint limit between the whole motion and a stop)
        free, (lower, upper) = problem.free, problem.box
        s = 1.0
        for fj, lj, uj in zip(free.tolist(), lower.tolist(), upper.tolist()):
            if fj > uj:
                s = min(s, uj / fj)
            elif fj < lj:
                s = min(s, lj / fj)
        x_dir = s * free  # insertion s * allowed-or-less: within the allowance
        base = float(problem.insertion @ x_dir)
        # inserting > allowed >= base: lam in [0, 1), but for rounding (base may reach inserting: then x_dir)
        span = inserting - base
        lam = (allowed - base) / span if span > 0.0 else 0.0
        return x_dir + max(0.0, min(1.0, lam)) * (x - x_dir), True

    def _box_least_squares(self, problem: QpProblem):
        """(x, status, iterations, at-bound mask) of min 1/2 x^T H x - g^T x in the position box."""
        if self._data is None:  # the first problem sets the objective's scale for good
            self._data = ClarabelData(self._v_max, ClarabelData.nominal_scale(problem.H, self._v_max))
        P_values, q, A_values, b = self._data.fill(problem.H, problem.g, problem.box)
        if self._solver is None:
            self._solver = new_clarabel_solver(P_values, q, A_values, b)
        else:
            self._solver.update(P=P_values, q=q, A=A_values, b=b)
        solution = self._solver.solve()
        status = str(solution.status)
        if status not in self._OK:
            # A solver built for a very different problem and updated to this one can stop at its
            # iteration limit where one built for this problem converges (its data scaling is set
            # when it is built). Build one for this problem and try once more.
            self._solver = new_clarabel_solver(P_values, q, A_values, b)
            solution = self._solver.solve()
            status = str(solution.status)
        y = solution.x
        if status not in self._OK or not math.isfinite(sum(y)):
            return (
                None,
                status if status not in self._OK else f"{status} (non-finite solution)",
                solution.iterations,
                None,
            )
        box = problem.box
        x = np.clip(np.array(self._data.joint_rates(y)), box[0], box[1])  # the solver's tolerance-sized violations
        # Guesses of the active set: the bounds the answer sits on, then those together with the
        # bounds the unconstrained optimum breaks (Clarabel can stop just outside the at-bound
        # tolerance of a bound that binds).
        sits = np.abs(box - x) <= self._at_bound
        broken = np.vstack([problem.free < box[0], problem.free > box[1]])
        candidates = [sits, sits | broken] if broken.any() else [sits]
        x = polish(problem.H, problem.g, box, x, candidates, problem.free)
        return x, status, solution.iterations, np.abs(box - x) <= self._at_bound

    def _clear_of_box(self, box: np.ndarray, x: np.ndarray) -> bool:
        """Strictly inside the box, clear of each bound by the at-bound tolerance."""
        lower, upper = box[0].tolist(), box[1].tolist()
        return all(xj - lj > aj and uj - xj > aj
                   for xj, lj, uj, aj in zip(x.tolist(), lower, upper, self._at_bound_l, strict=True))  # fmt: skip

    def _result(self, x, ok, status, problem, iterations, t0, at_bound=None, held_back=False) -> QpResult:
        s1 = speed_scale(x, problem.v_max, problem.J_tip, problem.tip_speed_max) if ok else 0.0
        q_dot = x * s1 if s1 < 1.0 else x
        shaped = False
        if ok and problem.previous is not None and problem.step_max is not None:
            q_dot, shaped = _shaped(q_dot, problem)
        # a product rounded one unit up must not pass a limit: clip (by at most an ulp)
        q_dot = np.minimum(np.maximum(q_dot, -problem.v_max), problem.v_max)
        tip_speed = norm(problem.J_tip @ q_dot)
        if tip_speed > problem.tip_speed_max:
            q_dot = q_dot * (problem.tip_speed_max / tip_speed)
            tip_speed = problem.tip_speed_max
        active = []
        if at_bound is not None and at_bound.any():
            for i, name in enumerate(self.joint_names):
                if at_bound[1, i] and problem.upper[i] < problem.v_max[i]:
                    active.append(f"{name}.upper.position")
                elif at_bound[0, i] and problem.lower[i] > -problem.v_max[i]:
                    active.append(f"{name}.lower.position")
        for name, qj, vj in zip(self.joint_names, q_dot.tolist(), self._v_max_list):
            if abs(qj) >= vj * (1.0 - AT_LIMIT):
                active.append(f"{name}.velocity")
        if tip_speed >= problem.tip_speed_max * (1.0 - AT_LIMIT):
            active.append("tip_speed")
        if held_back:
            active.append("insertion")
        if shaped:
            active.append("acceleration")
        return QpResult(
            q_dot=q_dot,
            ok=ok,
            status=status,
            active=tuple(active),
            iterations=iterations,
            solve_time_s=self._timer() - t0,
            tip_speed=tip_speed,
            scale=problem.prescale * s1,
        )


def _shaped(q_dot: np.ndarray, problem: QpProblem) -> tuple[np.ndarray, bool]:
    """(command, shaped?) for the answer ``q_dot`` given the measured joint velocities.

    First ``s q_dot``, with s the largest in [0, 1] for which no joint speeds up, in the direction
    it is to move, by more than ``step_max_j`` (a step the velocity loop makes without clipping):
    from rest the motion ramps up along its own direction, and braking is not delayed. But a
    joint that brakes or reverses does so at its own acceleration limit while the others follow
    the new command, which can bend the motion (a turn went 0.9 mm/s into the eye). So that
    command's next step is predicted through the drive model; if it would go into the eye faster
    than both the motion now and the answer, the command moves towards the "line": the point of
    the segment from the measured velocities to the answer that leads none of them by more than
    ``step_max``, towards which the loop moves every joint straight, so that the motion stays on
    that segment. It moves as little of the way as keeps the predicted step out of the eye, so
    braking is delayed no more than that. The line is clipped into the position-limit box (the
    limits come first)."""
    previous, step_max = problem.previous, problem.step_max
    s = 1.0
    for t, p, m in zip(q_dot.tolist(), previous.tolist(), step_max.tolist()):
        ahead = p if t > 0.0 else -p  # the previous command's speed in the direction the joint is to move
        if t != 0.0 and ahead >= 0.0:  # (a joint that reverses is braking: not counted here)
            reach = (ahead + m) / abs(t)  # s |t| <= ahead + m
            if reach < s:
                s = reach
    command, shaped = (q_dot * s, True) if s < 1.0 else (q_dot, False)
    if problem.drive is None:
        return command, shaped
    insertion, drive, dt = problem.insertion, problem.drive, problem.dt
    allowed = max(problem.insertion_allowed, float(insertion @ previous)) + INSERTION_SLACK

    def into_eye(c: np.ndarray) -> float:
        """The predicted speed into the eye one cycle after commanding ``c``."""
        return float(insertion @ drive.step(previous, c, dt))

    def bends(c: np.ndarray) -> bool:
        return into_eye(c) > allowed

    command_into_eye = into_eye(command)
    if command_into_eye <= allowed:
        return command, shaped
    change = q_dot - previous
    lead = float(np.max(np.abs(change) / step_max))
    line = q_dot if lead <= 1.0 else previous + change * (1.0 / lead)
    line = np.minimum(np.maximum(line, problem.box[0]), problem.box[1])
    line_into_eye = into_eye(line)
    if line_into_eye > allowed:  # clipped into the box (the joints run towards a position limit): off the
        # segment, so the line may bend too; then whichever of the two goes into the eye least (both keep the limits)
        return (command if command_into_eye <= line_into_eye else line), True
    # as little of the line as keeps the next step out of the eye: braking is delayed no more than that
    # (bisection: the predicted step is piecewise linear in the mix, through the acceleration clips)
    low, high = 0.0, 1.0
    for _ in range(BLEND_STEPS):
        mid = 0.5 * (low + high)
        if bends(command + mid * (line - command)):
            low = mid
        else:
            high = mid
    return command + high * (line - command), True


class ReferenceQp:
    """``QpBuilder`` and ``ClarabelQp`` behind the cycle's one call (what ``CompiledQp`` computes)."""

    def __init__(
        self, joint_names: tuple[str, ...], limits: JointLimits, cfg: QpConfig, dt: float,
        drive: DriveModel | None = None, timer=None,
    ) -> None:  # fmt: skip
        self.builder = QpBuilder(limits, cfg, dt, drive)
        self.solver = ClarabelQp(joint_names, limits.velocity, timer)
        self.fallbacks = 0  # (never: the reference is Clarabel)

    def step(self, kin: Kinematics, v_des_body: np.ndarray, previous: np.ndarray | None = None) -> QpResult:
        return self.solver.solve(self.builder.build(kin, v_des_body, previous))
