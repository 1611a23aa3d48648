"""The optimizer of ``follower.qp.reference``, compiled: build, solve and shape in two kernel calls.

The same mathematics, step for step (the module docstring of ``follower.qp.reference`` says
what each step is for), on arrays allocated once: ``qp_build`` fills the packed problem from
the cycle's kinematics and desired twist, ``qp_solve`` finds the answer (closed form when no
position limit binds, else the exact active set of ``follower.qp.active_set``) and shapes it
(speed limits, insertion bound, acceleration shaping, last clip). Only when the active set
cannot certify its answer by the KKT conditions does Python take over for that cycle: Clarabel
solves the box problem (``ClarabelQp``, the reference), its answer is checked by the same KKT
conditions at Clarabel's own accuracy, and ``qp_finish`` shapes it; an answer that fails that
check is a QP failure (zero command), never sent. Such fallbacks are counted (``fallbacks``).

``CompiledQp.solve(problem)`` takes a reference ``QpProblem`` too, so that every QP test runs
against both, and the tests compare the two cycle by cycle (``tests/test_qp_compiled.py``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from common.config import QpConfig
from common.kernel_cache import njit
from common.kinematics import JointLimits, Kinematics
from follower.drive_model import DriveModel, step_into
from follower.qp import active_set
from follower.qp.active_set import CERTIFIED, kkt_certified, kkt_scale
from follower.qp.reference import (
    AT_BOUND,
    AT_LIMIT,
    BLEND_STEPS,
    BOX_CAP,
    INSERTION_ROUNDING,
    INSERTION_SLACK,
    ClarabelQp,
    N,
    QpProblem,
    QpResult,
    twist_weights,
)

# rows of the packed problem P (ROWS x 5)
H0 = 0  # rows 0-4: H
G, LOWER, UPPER, FREE, VMAX = 5, 6, 7, 8, 9
JTIP = 10  # rows 10-12: J_tip
INSERTION, PREVIOUS, STEP_MAX, ACCEL, AT_BOUND_ROW, LIM_LOWER, LIM_UPPER, CAP = 13, 14, 15, 16, 17, 18, 19, 20
DRIVEN = 21  # scratch: the joint velocities the drive model predicts for a command
ROWS = 22
# the scalars S
TIP_MAX, PRESCALE, DT, LAG, HAS_PREVIOUS, HAS_DRIVE, DAMPING, INV_HORIZON, W0 = 0, 1, 2, 3, 4, 5, 6, 7, 8
SCALARS = W0 + 6

# qp_solve's codes
UNCONSTRAINED, ACTIVE_SET, NON_FINITE, FALLBACK = 0, 1, 2, 3
STATUS = {UNCONSTRAINED: "Unconstrained", ACTIVE_SET: "ActiveSet",
          NON_FINITE: "NonFinite (the asked twist or the Jacobian)"}  # fmt: skip
FALLBACK_KKT_TOLERANCE = 1e-6  # Clarabel's answers, polished or not, are certified at its own accuracy

# bits of the active-limit mask (``active_names``)
UPPER_BIT, LOWER_BIT, VELOCITY_BIT = 0, N, 2 * N  # + joint
TIP_SPEED_BIT, INSERTION_BIT, ACCELERATION_BIT = 3 * N, 3 * N + 1, 3 * N + 2


@njit(cache=True, nogil=True)
def _dot(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@njit(cache=True, nogil=True)
def _all_finite(v):
    for i in range(v.shape[0]):
        if not np.isfinite(v[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _tip_speed(P, x):
    s = 0.0
    for r in range(3):
        v = _dot(P[JTIP + r], x)
        s += v * v
    return math.sqrt(s)


@njit(cache=True, nogil=True)
def _speed_scale(P, S, x):
    """The largest s in [0, 1] with |s x_j| <= v_max_j and |J_tip s x| <= tip_speed_max."""
    s = 1.0
    v_max = P[VMAX]
    for j in range(N):
        if abs(x[j]) * s > v_max[j]:
            s = v_max[j] / abs(x[j])
    tip = _tip_speed(P, x) * s
    if tip > S[TIP_MAX]:
        s *= S[TIP_MAX] / tip
    return s


ALL_JOINTS = np.arange(N)


@njit(cache=True, nogil=True)
def _cholesky_solve(H, g, L, y, out):
    """out = H^-1 g (H 5x5 positive definite); NaN if H or g is not finite or H not positive definite."""
    finite = True
    for i in range(N):
        finite = finite and np.isfinite(g[i])
        for j in range(N):
            finite = finite and np.isfinite(H[i, j])
    if not (finite and active_set.solve_block(H, g, ALL_JOINTS, N, L, y, out)):
        for i in range(N):
            out[i] = np.nan


@njit(cache=True, nogil=True)
def qp_build(J_body, J_tip, R_spatial_body, q, v_des_body, previous, has_previous, P, S, L, y):
    """The problem of ``QpBuilder.build`` into P and S (``L``, ``y``: scratch)."""
    for i in range(N):
        for j in range(i, N):
            s = 0.0
            for k in range(6):
                s += J_body[k, i] * S[W0 + k] * J_body[k, j]
            if i == j:
                s += S[DAMPING]
            P[H0 + i, j] = s
            P[H0 + j, i] = s
        s = 0.0
        for k in range(6):
            s += S[W0 + k] * J_body[k, i] * v_des_body[k]
        P[G, i] = s
        for r in range(3):
            P[JTIP + r, i] = J_tip[r, i]
        s = 0.0
        for k in range(3):
            s += R_spatial_body[k, 2] * J_tip[k, i]
        P[INSERTION, i] = -s
        reach = (P[LIM_LOWER, i] - q[i]) * S[INV_HORIZON]
        if reach < -P[CAP, i]:
            reach = -P[CAP, i]
        if reach > 0.0:
            reach = 0.0
        P[LOWER, i] = reach
        reach = (P[LIM_UPPER, i] - q[i]) * S[INV_HORIZON]
        if reach < 0.0:
            reach = 0.0
        if reach > P[CAP, i]:
            reach = P[CAP, i]
        P[UPPER, i] = reach
        P[PREVIOUS, i] = previous[i] if has_previous else 0.0
    S[HAS_PREVIOUS] = 1.0 if has_previous else 0.0
    free = P[FREE]
    _cholesky_solve(P[H0:H0 + N], P[G], L, y, free)
    # the tip's Jacobian, the tool axis and the measured velocities must be finite too, or no limit can be
    # checked (ReadingChecks keeps them so in the core; found by review, for the kernel on its own)
    finite = _all_finite(P[INSERTION]) and _all_finite(P[PREVIOUS])
    for r in range(3):
        finite = finite and _all_finite(P[JTIP + r])
    if not finite:
        for i in range(N):
            free[i] = np.nan
    prescale = _speed_scale(P, S, free) if _all_finite(free) else 1.0
    S[PRESCALE] = prescale
    for i in range(N):
        P[G, i] *= prescale
        free[i] *= prescale


@njit(cache=True, nogil=True)
def _drive_into_eye(P, S, c):
    """The speed into the eye one cycle after commanding ``c``, through the drive model."""
    driven = P[DRIVEN]
    step_into(P[PREVIOUS], c, S[DT], P[ACCEL], S[LAG], driven)
    return _dot(P[INSERTION], driven)


@njit(cache=True, nogil=True)
def _insertion_allowed(P):
    free = P[FREE]
    return max(0.0, _dot(P[INSERTION], free)) if _all_finite(free) else 0.0


@njit(cache=True, nogil=True)
def _shape(P, S, q_dot, work):
    """``follower.qp.reference._shaped`` in place on ``q_dot``; returns whether it shaped."""
    previous, step_max = P[PREVIOUS], P[STEP_MAX]
    s = 1.0
    for j in range(N):
        t = q_dot[j]
        ahead = previous[j] if t > 0.0 else -previous[j]
        if t != 0.0 and ahead >= 0.0:
            reach = (ahead + step_max[j]) / abs(t)
            if reach < s:
                s = reach
    shaped = s < 1.0
    command = work[0]
    for j in range(N):
        command[j] = q_dot[j] * s if shaped else q_dot[j]
    if S[HAS_DRIVE] == 0.0:
        for j in range(N):
            q_dot[j] = command[j]
        return shaped
    allowed = max(_insertion_allowed(P), _dot(P[INSERTION], previous)) + INSERTION_SLACK
    command_into_eye = _drive_into_eye(P, S, command)
    if command_into_eye <= allowed:
        for j in range(N):
            q_dot[j] = command[j]
        return shaped
    lead = -np.inf
    for j in range(N):
        lead = max(lead, abs(q_dot[j] - previous[j]) / step_max[j])
    line = work[1]
    for j in range(N):
        value = q_dot[j] if lead <= 1.0 else previous[j] + (q_dot[j] - previous[j]) * (1.0 / lead)
        line[j] = min(max(value, P[LOWER, j]), P[UPPER, j])
    line_into_eye = _drive_into_eye(P, S, line)
    if line_into_eye > allowed:
        keep = command if command_into_eye <= line_into_eye else line
        for j in range(N):
            q_dot[j] = keep[j]
        return True
    mix = work[2]
    low, high = 0.0, 1.0
    for _ in range(BLEND_STEPS):
        mid = 0.5 * (low + high)
        for j in range(N):
            mix[j] = command[j] + mid * (line[j] - command[j])
        if _drive_into_eye(P, S, mix) > allowed:
            low = mid
        else:
            high = mid
    for j in range(N):
        q_dot[j] = command[j] + high * (line[j] - command[j])
    return True


@njit(cache=True, nogil=True)
def qp_finish(P, S, x, ok, boxed, q_dot, result, work):
    """The answer ``x`` (of the box problem if ``boxed``) to the command in ``q_dot``: the insertion
    bound, the speed scale, the shaping, the last clip. ``result`` gets (tip speed, scale).
    Returns the active-limit mask."""
    mask = 0
    if boxed:  # the bounds the answer sits on, then no speed into the eye beyond the asked motion's
        for j in range(N):
            tol = P[AT_BOUND_ROW, j]
            if abs(P[UPPER, j] - x[j]) <= tol and P[UPPER, j] < P[VMAX, j]:
                mask |= 1 << (UPPER_BIT + j)
            elif abs(P[LOWER, j] - x[j]) <= tol and P[LOWER, j] > -P[VMAX, j]:
                mask |= 1 << (LOWER_BIT + j)
        allowed = _insertion_allowed(P)
        inserting = _dot(P[INSERTION], x)
        if inserting > allowed + INSERTION_ROUNDING:
            free = P[FREE]
            s = 1.0
            for j in range(N):
                if free[j] > P[UPPER, j]:
                    s = min(s, P[UPPER, j] / free[j])
                elif free[j] < P[LOWER, j]:
                    s = min(s, P[LOWER, j] / free[j])
            x_dir = work[0]
            for j in range(N):
                x_dir[j] = s * free[j]
            base = _dot(P[INSERTION], x_dir)
            span = inserting - base  # > 0 but for rounding (then x_dir: numba raises on a division by zero)
            lam = min(1.0, max(0.0, (allowed - base) / span)) if span > 0.0 else 0.0
            for j in range(N):
                x[j] = x_dir[j] + lam * (x[j] - x_dir[j])
            mask |= 1 << INSERTION_BIT
    s1 = _speed_scale(P, S, x) if ok else 0.0
    for j in range(N):
        q_dot[j] = x[j] * s1 if s1 < 1.0 else x[j]
    if ok and S[HAS_PREVIOUS] != 0.0 and _shape(P, S, q_dot, work):
        mask |= 1 << ACCELERATION_BIT
    for j in range(N):
        q_dot[j] = min(max(q_dot[j], -P[VMAX, j]), P[VMAX, j])
    tip_speed = _tip_speed(P, q_dot)
    if tip_speed > S[TIP_MAX]:
        f = S[TIP_MAX] / tip_speed
        for j in range(N):
            q_dot[j] = q_dot[j] * f
        tip_speed = S[TIP_MAX]
    for j in range(N):
        if abs(q_dot[j]) >= P[VMAX, j] * (1.0 - AT_LIMIT):
            mask |= 1 << (VELOCITY_BIT + j)
    if tip_speed >= S[TIP_MAX] * (1.0 - AT_LIMIT):
        mask |= 1 << TIP_SPEED_BIT
    result[0] = tip_speed
    result[1] = S[PRESCALE] * s1
    return mask


@njit(cache=True, nogil=True)
def qp_solve(P, S, x, state, work, L, index, q_dot, result):
    """Solve and shape the packed problem: (code, active mask, iterations). ``FALLBACK``: the active
    set could not certify its answer (nothing written to ``q_dot``): the caller solves with Clarabel
    and calls ``qp_finish``."""
    free = P[FREE]
    lower, upper, tol = P[LOWER], P[UPPER], P[AT_BOUND_ROW]
    if not _all_finite(free):
        for j in range(N):
            x[j] = 0.0
        return NON_FINITE, qp_finish(P, S, x, False, False, q_dot, result, work), 0
    clear = True
    inside = True
    for j in range(N):
        clear = clear and free[j] - lower[j] > tol[j] and upper[j] - free[j] > tol[j]
        inside = inside and lower[j] <= free[j] <= upper[j]
    if clear:  # convex problem, minimiser strictly inside the box: it is the optimum, exactly
        for j in range(N):
            x[j] = free[j]
        return UNCONSTRAINED, qp_finish(P, S, x, True, False, q_dot, result, work), 0
    iterations = 0
    if inside:  # the unconstrained optimum in the box (at a bound's tolerance): still the optimum
        for j in range(N):
            x[j] = free[j]
    else:
        code, iterations = active_set.box_least_squares(P[H0:H0 + N], P[G], lower, upper, free, x, state, work, L,
                                                        index)  # fmt: skip
        if code != CERTIFIED:
            return FALLBACK, 0, iterations
    return ACTIVE_SET, qp_finish(P, S, x, True, True, q_dot, result, work), iterations


@njit(cache=True, nogil=True)
def qp_step(J_body, J_tip, R_spatial_body, q, v_des_body, previous, has_previous, P, S, L, x, state, work, index,
            q_dot, result):  # fmt: skip
    """``qp_build`` then ``qp_solve``: a cycle's problem built and solved in one call."""
    qp_build(J_body, J_tip, R_spatial_body, q, v_des_body, previous, has_previous, P, S, L, work[0])
    return qp_solve(P, S, x, state, work, L, index, q_dot, result)


class CompiledQp:
    """The cycle's optimizer: ``QpBuilder`` and ``ClarabelQp`` in two compiled calls (same results)."""

    def __init__(
        self, joint_names: tuple[str, ...], limits: JointLimits, cfg: QpConfig, dt: float,
        drive: DriveModel | None = None, timer=None,
    ) -> None:  # fmt: skip
        self.joint_names = joint_names
        self._timer = time.perf_counter if timer is None else timer
        self.fallbacks = 0  # cycles whose active set was not certified (then Clarabel solved them)
        self._reference = ClarabelQp(joint_names, limits.velocity, timer)
        self.P = np.zeros((ROWS, N))
        self.S = np.zeros(SCALARS)
        P, S = self.P, self.S
        P[VMAX] = limits.velocity
        P[AT_BOUND_ROW] = AT_BOUND * limits.velocity
        P[LIM_LOWER], P[LIM_UPPER] = limits.lower, limits.upper
        P[CAP] = BOX_CAP * limits.velocity
        P[STEP_MAX] = np.where(limits.prismatic, cfg.accel_limit_m_s2, cfg.accel_limit_rad_s2) * cfg.lag_allowance_s
        S[TIP_MAX], S[DT], S[DAMPING] = cfg.tip_speed_max_m_s, dt, cfg.damping
        S[INV_HORIZON] = 1.0 / (dt + cfg.lag_allowance_s)
        S[W0:W0 + 6] = twist_weights(cfg)
        if drive is not None:
            P[ACCEL], S[LAG], S[HAS_DRIVE] = drive.accel, drive.lag_s, 1.0
        self.x = np.zeros(N)
        self.q_dot = np.zeros(N)
        self.result = np.zeros(2)
        self._state = np.zeros(N, dtype=np.int8)
        self._work = np.zeros((3, N))
        self._L = np.zeros((N, N))
        self._index = np.zeros(N, dtype=np.int64)
        # every input copied into these first, so that the kernels always see one type each (a caller's
        # arrays may be read-only, strided or of another float type: a new signature would compile in the loop)
        self._in_J, self._in_J_tip, self._in_R = np.zeros((6, N)), np.zeros((3, N)), np.zeros((3, 3))
        self._in_q, self._in_v, self._in_previous = np.zeros(N), np.zeros(6), np.zeros(N)
        self._names: dict[int, tuple[str, ...]] = {}
        self.warm_up()

    def warm_up(self) -> None:
        """Run each kernel once (compiled, or loaded from numba's disk cache, before the loop)."""
        J = np.vstack([np.eye(5), np.zeros((1, 5))])
        self._build(J, J[:3], np.eye(3), np.zeros(N), np.ones(6), None)
        self._solve()
        kin = Kinematics(q=np.zeros(N), R_spatial_body=np.eye(3), p_spatial_body=np.zeros(3),
                         p_spatial_tip=np.zeros(3), J_body=J, J_tip_linear_spatial=J[:3])  # fmt: skip
        self.step(kin, np.ones(6), np.zeros(N))  # (qp_step, with and without the previous command)
        self.step(kin, np.ones(6), None)
        box_guess = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
        self.P[FREE] = 1e3 * box_guess  # out of the box: through the active set
        self._solve()
        # and the fallback's kernels, which Python calls with types of their own (found by review: the first
        # fallback compiled them in the loop, 0.5 s), with the types the fallback gives them
        problem = self.problem()
        x, state = problem.free.copy(), np.zeros(N, dtype=np.int8)
        tolerance = FALLBACK_KKT_TOLERANCE * kkt_scale(problem.H, problem.g, x)
        kkt_certified(problem.H, problem.g, problem.lower, problem.upper, x, state, tolerance)
        self.x[:] = 0.0
        qp_finish(self.P, self.S, self.x, True, True, self.q_dot, self.result, self._work)

    # ----------------------------------------------------------------- the cycle
    def step(self, kin: Kinematics, v_des_body: np.ndarray, previous: np.ndarray | None = None) -> QpResult:
        """``ClarabelQp.solve(QpBuilder.build(kin, v_des_body, previous))``, compiled."""
        t0 = self._timer()
        has_previous = previous is not None
        self._in_J[:], self._in_J_tip[:], self._in_R[:] = kin.J_body, kin.J_tip_linear_spatial, kin.R_spatial_body
        self._in_q[:], self._in_v[:] = kin.q, v_des_body
        if has_previous:
            self._in_previous[:] = previous
        code, mask, iterations = qp_step(self._in_J, self._in_J_tip, self._in_R, self._in_q, self._in_v,
                                         self._in_previous, has_previous, self.P, self.S, self._L, self.x,
                                         self._state, self._work, self._index, self.q_dot, self.result)  # fmt: skip
        if code == FALLBACK:
            return self._fallback(t0, iterations)
        return self._result(code != NON_FINITE, STATUS[code], mask, iterations, t0)

    def solve(self, problem: QpProblem) -> QpResult:
        """A reference problem solved by the kernels (what the tests compare); the constants of
        ``step`` are kept (found by review: a problem of another tip limit changed them for good)."""
        kept = self.P.copy(), self.S.copy()
        try:
            return self._solve_problem(problem)
        finally:
            self.P[:], self.S[:] = kept

    def _solve_problem(self, problem: QpProblem) -> QpResult:
        t0 = self._timer()
        P, S = self.P, self.S
        P[H0:H0 + N], P[G], P[FREE] = problem.H, problem.g, problem.free
        P[LOWER], P[UPPER] = problem.lower, problem.upper
        P[JTIP:JTIP + 3], P[INSERTION] = problem.J_tip, problem.insertion
        P[VMAX], S[TIP_MAX], S[PRESCALE] = problem.v_max, problem.tip_speed_max, problem.prescale
        has_previous = problem.previous is not None and problem.step_max is not None
        S[HAS_PREVIOUS] = float(has_previous)
        if has_previous:
            P[PREVIOUS], P[STEP_MAX] = problem.previous, problem.step_max
        S[HAS_DRIVE] = float(problem.drive is not None)
        if problem.drive is not None:
            P[ACCEL], S[LAG], S[DT] = problem.drive.accel, problem.drive.lag_s, problem.dt
        return self._solve(t0)

    def _build(self, J_body, J_tip, R, q, v_des, previous) -> None:
        has_previous = previous is not None
        self._in_J[:], self._in_J_tip[:], self._in_R[:], self._in_q[:], self._in_v[:] = J_body, J_tip, R, q, v_des
        if has_previous:
            self._in_previous[:] = previous
        qp_build(self._in_J, self._in_J_tip, self._in_R, self._in_q, self._in_v, self._in_previous, has_previous,
                 self.P, self.S, self._L, self._work[0])  # fmt: skip

    def _solve(self, t0: float | None = None) -> QpResult:
        t0 = self._timer() if t0 is None else t0
        code, mask, iterations = qp_solve(self.P, self.S, self.x, self._state, self._work, self._L, self._index,
                                          self.q_dot, self.result)  # fmt: skip
        if code == FALLBACK:
            return self._fallback(t0, iterations)
        ok = code != NON_FINITE
        return self._result(ok, STATUS[code], mask, iterations, t0)

    def _fallback(self, t0: float, iterations: int) -> QpResult:
        """The rare cycle the active set did not certify: Clarabel (polished) solves the box problem,
        and its answer is used only if it passes the KKT conditions at Clarabel's accuracy."""
        self.fallbacks += 1
        problem = self.problem()
        x, status, clarabel_iterations, _ = self._reference._box_least_squares(problem)
        if x is None:
            return self._failed(f"active set not certified, then Clarabel: {status}", t0, clarabel_iterations)
        state = np.where(x >= problem.upper, 1, np.where(x <= problem.lower, -1, 0)).astype(np.int8)
        tolerance = FALLBACK_KKT_TOLERANCE * kkt_scale(problem.H, problem.g, x)
        if not kkt_certified(problem.H, problem.g, problem.lower, problem.upper, x, state, tolerance):
            return self._failed(f"active set not certified, and Clarabel's answer ({status}) fails the KKT conditions",
                                t0, clarabel_iterations)  # fmt: skip
        self.x[:] = x
        mask = qp_finish(self.P, self.S, self.x, True, True, self.q_dot, self.result, self._work)
        return self._result(True, f"{status} (Clarabel: the active set was not certified)", mask,
                            iterations + clarabel_iterations, t0)  # fmt: skip

    def _failed(self, status: str, t0: float, iterations: int) -> QpResult:
        self.q_dot[:] = 0.0
        return QpResult(np.zeros(N), False, status, (), iterations, self._timer() - t0, 0.0, 0.0)

    def _result(self, ok: bool, status: str, mask: int, iterations: int, t0: float) -> QpResult:
        return QpResult(
            q_dot=self.q_dot.copy(),
            ok=ok,
            status=status,
            active=self.active_names(mask),
            iterations=iterations,
            solve_time_s=self._timer() - t0,
            tip_speed=float(self.result[0]),
            scale=float(self.result[1]),
        )

    def active_names(self, mask: int) -> tuple[str, ...]:
        """The active limits of a mask, named as ``ClarabelQp`` names them (built once per mask)."""
        names = self._names.get(mask)
        if names is None:
            out = []
            for i, name in enumerate(self.joint_names):
                if mask >> (UPPER_BIT + i) & 1:
                    out.append(f"{name}.upper.position")
                elif mask >> (LOWER_BIT + i) & 1:
                    out.append(f"{name}.lower.position")
            out += [f"{name}.velocity" for i, name in enumerate(self.joint_names) if mask >> (VELOCITY_BIT + i) & 1]
            for bit, name in ((TIP_SPEED_BIT, "tip_speed"), (INSERTION_BIT, "insertion"),
                              (ACCELERATION_BIT, "acceleration")):  # fmt: skip
                if mask >> bit & 1:
                    out.append(name)
            names = self._names[mask] = tuple(out)
        return names

    def problem(self) -> QpProblem:
        """The packed problem of the last build as a reference ``QpProblem`` (to log or replay it)."""
        P, S = self.P, self.S
        has_previous = S[HAS_PREVIOUS] != 0.0
        return QpProblem(
            H=P[H0:H0 + N].copy(), g=P[G].copy(), box=P[LOWER:UPPER + 1].copy(), free=P[FREE].copy(),
            v_max=P[VMAX].copy(), J_tip=P[JTIP:JTIP + 3].copy(), tip_speed_max=float(S[TIP_MAX]),
            prescale=float(S[PRESCALE]), insertion=P[INSERTION].copy(),
            previous=P[PREVIOUS].copy() if has_previous else None,
            step_max=P[STEP_MAX].copy() if has_previous else None,
            drive=DriveModel(float(S[LAG]), P[ACCEL].copy()) if S[HAS_DRIVE] != 0.0 else None, dt=float(S[DT]),
        )  # fmt: skip
