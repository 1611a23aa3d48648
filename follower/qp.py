"""Mid-level optimizer: joint rates from a desired body twist, with Clarabel.

The paper's J^+ = J^T (J J^T)^-1 (eq. 8) is the right inverse of a wide matrix; J_SB is 6x5
and J J^T is singular. Instead, every cycle:

    min_qd  (J qd - V)^T W (J qd - V) + lambda |qd|^2
    s.t.    l <= qd <= u                      joint velocity limits, and joint position limits
                                              over the next cycle: q + qd h within [q_min, q_max]
            |J_tip qd| <= v_tip_max           tip speed limit (second-order cone)

W = diag(w_lin, w_lin, w_lin, w_ang, w_ang, w_roll) with w_roll = 0: SHER has no roll.
Building the problem (``build_problem``, an inspectable ``QpProblem``) is separate from
solving it (``ClarabelQp.solve``), so the QP of any cycle can be logged and replayed.
Without an active limit the solution is (J^T W J + lambda I)^-1 J^T W V; with only the tip
speed limit active it solves a scalar secular equation. ``ClarabelQp`` computes these first
and calls Clarabel only when neither is strictly inside every other limit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import clarabel
import numpy as np
from scipy import sparse
from scipy.linalg.lapack import dgesdd, dposv, dpotrf, dtrtrs

from common.config import QpConfig
from common.kinematics import JointLimits, Kinematics
from common.vec import norm

N = 5
_P_ROWS, _P_COLS = np.triu_indices(N)
_P_ORDER = np.lexsort((_P_ROWS, _P_COLS))  # CSC order: by column, then row
_P_ROWS, _P_COLS = _P_ROWS[_P_ORDER], _P_COLS[_P_ORDER]
PRESCALE_JOINT_SPEED = 100.0  # twists asking for more than 100x the joint limits are scaled down first


class QpProblem(NamedTuple):
    """One cycle's QP in the form: min 1/2 qd^T H qd - g^T qd, box and tip-speed cone."""

    H: np.ndarray  # 5x5, J^T W J + lambda I
    g: np.ndarray  # (5,), J^T W V (times ``prescale``)
    box: np.ndarray  # 2x5: row 0 lower, row 1 upper bound of qd (m/s or rad/s)
    reach: np.ndarray  # 2x5: (q_min - q) / h and (q_max - q) / h, the position-limit rates
    v_max: np.ndarray  # (5,) joint velocity limits
    J_tip: np.ndarray  # 3x5, tip linear velocity in {S}
    tip_speed_max: float  # m/s
    prescale: float  # factor applied to V before the solve (1 unless V was absurd)

    @property
    def lower(self) -> np.ndarray:
        return self.box[0]

    @property
    def upper(self) -> np.ndarray:
        return self.box[1]

    def bound_kind(self, joint: int, side: int) -> str:
        """Which limit sets bound ``side`` (0 lower, 1 upper) of ``joint``: position or velocity."""
        return "position" if abs(self.reach[side, joint]) < self.v_max[joint] else "velocity"

    def unconstrained_solution(self) -> np.ndarray:
        """(J^T W J + lambda I)^-1 J^T W V, the answer when no limit is active.

        H is symmetric positive definite (lambda > 0): LAPACK's Cholesky solve, called directly,
        costs a fifth of ``np.linalg.solve`` on a 5x5 system. Otherwise, numpy judges (and may raise).
        """
        _, x, info = dposv(self.H, self.g)
        return x if info == 0 else np.linalg.solve(self.H, self.g)


class QpResult(NamedTuple):
    """What the optimizer applied, and why."""

    q_dot: np.ndarray  # (5,) applied joint rates, after the final safety clamp
    ok: bool  # the solver converged
    status: str  # Clarabel's status
    active: tuple[str, ...]  # e.g. ("rotation.upper.position", "tip_speed")
    iterations: int
    solve_time_s: float
    tip_speed: float  # m/s of the applied joint rates


def twist_weights(cfg: QpConfig) -> np.ndarray:
    return np.array([cfg.weight_linear] * 3 + [cfg.weight_angular] * 2 + [cfg.weight_roll])


class QpBuilder:
    """Builds each cycle's ``QpProblem``; the constant parts are computed once."""

    def __init__(self, limits: JointLimits, cfg: QpConfig, dt: float) -> None:
        self.limits = limits
        self.cfg = cfg
        self._w = twist_weights(cfg)[:, None]
        self._damping = cfg.damping * np.eye(N)
        self._inv_horizon = 1.0 / (dt + cfg.lag_allowance_s)
        self._v_max = limits.velocity
        self._limits = np.vstack([limits.lower, limits.upper])
        zero = np.zeros(N)
        self._box_low = np.vstack([-limits.velocity, zero])  # lower in [-v_max, 0], upper in [0, v_max]
        self._box_high = np.vstack([zero, limits.velocity])
        self._tip_speed_max = cfg.tip_speed_max_m_s
        self._prescale_speed = PRESCALE_JOINT_SPEED * float(limits.velocity.max())

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(box, reach): joint-rate bounds from velocity limits and position limits over dt + lag.

        A joint at or beyond a position limit may stop or move back inside, never further
        out: zero is always inside the box, so the QP is always feasible.
        """
        reach = (self._limits - q) * self._inv_horizon
        return np.minimum(np.maximum(reach, self._box_low), self._box_high), reach

    def build(self, kin: Kinematics, v_des_body: np.ndarray) -> QpProblem:
        """The QP at configuration ``kin.q`` for the desired body twist of {B}."""
        J = kin.J_body
        WJ = self._w * J
        H = J.T @ WJ + self._damping
        g = WJ.T @ v_des_body
        # Keep Clarabel's data in a sane range: a twist asking for far more than any joint can
        # do is scaled down first. Since ||H^-1 g|| >= ||g|| / trace(H), such a twist makes a
        # velocity limit active anyway, so the no-limit solution is never affected.
        bound = float(H.trace()) * self._prescale_speed
        size = norm(g)
        prescale = 1.0
        if size > bound:
            prescale = bound / size
            g = g * prescale
        box, reach = self.bounds(kin.q)
        return QpProblem(
            H=H,
            g=g,
            box=box,
            reach=reach,
            v_max=self._v_max,
            J_tip=kin.J_tip_linear_spatial,
            tip_speed_max=self._tip_speed_max,
            prescale=prescale,
        )


def build_problem(kin: Kinematics, v_des_body: np.ndarray, limits: JointLimits, cfg: QpConfig, dt: float) -> QpProblem:
    """One-off ``QpBuilder(limits, cfg, dt).build(kin, v_des_body)``."""
    return QpBuilder(limits, cfg, dt).build(kin, v_des_body)


class ClarabelData:
    """Clarabel's (P values, q, A values, b) of a ``QpProblem`` in the fixed sparsity pattern.

    The solver works on scaled variables y = qd / v_max (so every joint's box is about
    [-1, 1]) and an objective multiplied by ``objective_scale`` (1 / trace of the scaled
    Hessian at a nominal configuration), which keeps its value of order one: with the raw
    numbers (m/s, weights ~1e-3) the objective is ~1e-9 and Clarabel's absolute gap
    tolerance would stop it far from the optimum.

    Rows of A: 0-4 upper bounds (y <= u / v_max), 5-9 lower bounds (-y <= -l / v_max), 10-13
    the cone (v_tip_max, J_tip diag(v_max) y). For column j the stored entries are rows j,
    5+j, 11, 12, 13. The arrays are reused from cycle to cycle.
    """

    def __init__(self, v_max: np.ndarray, objective_scale: float) -> None:
        self.v_max = np.asarray(v_max, dtype=float)
        self._v_max_list = self.v_max.tolist()
        self._triu = _P_ROWS * N + _P_COLS  # flat indices of the stored (upper) entries of H
        self._P_factor = np.outer(self.v_max, self.v_max).ravel()[self._triu] * objective_scale
        self._q_factor = -self.v_max * objective_scale
        self._signed_v = np.vstack([self.v_max, -self.v_max])  # b[:5] = u / v, b[5:10] = -l / v
        self.A = np.empty((N, 5))
        self.A[:, 0] = 1.0
        self.A[:, 1] = -1.0
        self.b = np.zeros(14)
        self._b_box = self.b[:10].reshape(2, N)

    @staticmethod
    def nominal_scale(H: np.ndarray, v_max: np.ndarray) -> float:
        """1 / trace(diag(v) H diag(v)) for a representative H."""
        return 1.0 / float(np.diag(H) @ (np.asarray(v_max) ** 2))

    def fill(self, problem: QpProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        np.multiply(problem.J_tip, -self.v_max, out=self.A[:, 2:].T)
        np.divide(problem.box[::-1], self._signed_v, out=self._b_box)
        self.b[10] = problem.tip_speed_max
        return problem.H.take(self._triu) * self._P_factor, problem.g * self._q_factor, self.A.ravel(), self.b

    def joint_rates(self, y: list[float]) -> list[float]:
        """Back from the solver's scaled variables to joint rates."""
        return [a * b for a, b in zip(y, self._v_max_list)]


def _build_pattern() -> tuple[sparse.csc_matrix, sparse.csc_matrix]:
    P = sparse.csc_matrix((np.ones(len(_P_ROWS)), (_P_ROWS, _P_COLS)), shape=(N, N))
    rows = np.concatenate([[j, N + j, 11, 12, 13] for j in range(N)])
    cols = np.repeat(np.arange(N), 5)
    A = sparse.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(14, N))
    A.sort_indices()
    return P, A


_PATTERN = _build_pattern()


def _pattern() -> tuple[sparse.csc_matrix, sparse.csc_matrix]:
    """Fresh copies of the fixed sparsity pattern of P (upper triangle) and A."""
    return _PATTERN[0].copy(), _PATTERN[1].copy()


def clarabel_settings() -> clarabel.DefaultSettings:
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # data updates are refused with presolve on
    settings.input_sparse_dropzeros = False
    settings.max_iter = 50
    settings.tol_gap_abs = 1e-10  # the objective is scaled to order one (see ClarabelData)
    settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    return settings


def new_clarabel_solver(
    P_values: np.ndarray, q: np.ndarray, A_values: np.ndarray, b: np.ndarray
) -> clarabel.DefaultSolver:
    """A Clarabel solver for Clarabel data in the fixed pattern (later updated in place)."""
    P, A = _pattern()
    P.data[:] = P_values
    A.data[:] = A_values
    cones = [clarabel.NonnegativeConeT(10), clarabel.SecondOrderConeT(4)]
    return clarabel.DefaultSolver(P, q, A, b, cones, clarabel_settings())


AT_BOUND = 1e-4  # a joint rate within this fraction of v_max of a bound is at that bound
CLOSED_FORM = ("Unconstrained", "TipSpeed")  # statuses of answers found without Clarabel


def _in_box(problem: QpProblem, x: np.ndarray) -> bool:
    lower, upper = problem.box
    return bool((x >= lower).all() and (x <= upper).all())


def _acceptable(problem: QpProblem, x: np.ndarray) -> bool:
    return _in_box(problem, x) and norm(problem.J_tip @ x) <= problem.tip_speed_max


def polish(
    problem: QpProblem, q_dot: np.ndarray, candidates: Sequence[np.ndarray], unconstrained: np.ndarray
) -> np.ndarray:
    """Refine an interior-point solution near a bound to the exact optimum of its active set.

    An interior-point method stops a little inside the feasible set (about the square root
    of its tolerance when the optimum touches a bound with a zero multiplier). As OSQP's
    ``polish`` does, take a guess of the active bounds (each of ``candidates`` in turn, 2x5
    masks: lower, upper) as equalities, solve the reduced KKT system exactly, and keep the
    result if it is feasible and every multiplier has the right sign; first try no bound at
    all, the unconstrained optimum (``unconstrained``, computed by the caller), which is exact
    when feasible (the problem is convex). Otherwise, or when the tip speed cone binds, the
    solver's answer stands.
    """
    if _acceptable(problem, unconstrained):
        return unconstrained
    lower, upper = problem.box
    H, g = problem.H, problem.g
    tol = 1e-12 * (1.0 + float(np.abs(g).max()))
    for at_bound in candidates:
        at_lower, at_upper = at_bound[0] & ~at_bound[1], at_bound[1]
        fixed = at_lower | at_upper
        if not fixed.any():
            continue
        x = np.where(at_upper, upper, np.where(at_lower, lower, 0.0))
        free = ~fixed
        if free.any():
            rhs = g[free] - H[np.ix_(free, fixed)] @ x[fixed]
            x[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        gradient = H @ x - g  # of 1/2 x^T H x - g^T x: KKT wants <= 0 at an upper bound, >= 0 at a lower
        signs = bool((gradient[at_upper] <= tol).all() and (gradient[at_lower] >= -tol).all())
        if signs and _acceptable(problem, x):
            return x
    return q_dot


def tip_cone_solution(problem: QpProblem) -> np.ndarray | None:
    """The minimiser of 1/2 x^T H x - g^T x subject to |J_tip x| <= c alone (no box), when the
    cone binds; None when it does not (or the data are singular).

    With H = L L^T, Y = L^-1 J_tip^T = U diag(s) V^T and b = U^T L^-1 g, the KKT point
    (H + mu J_tip^T J_tip) x = g has |J_tip x(mu)|^2 = sum s_i^2 b_i^2 / (1 + mu s_i^2)^2, a
    trust-region secular equation in the scalar mu >= 0. Newton's method on
    1 / |J_tip x(mu)| - 1 / c from mu = 0 converges monotonically (that function is concave
    and increasing), to machine precision in a few steps. If the answer lies inside the box,
    it meets every KKT condition of the whole QP, so it is the optimum, exactly; Clarabel
    stops up to about 1e-4 (relative) inside the cone. Hand-written (Moré and Sorensen's
    iteration): no library solves this small subproblem, and it runs on every cycle at the
    tip speed limit.
    """
    c = problem.tip_speed_max
    L, info = dpotrf(problem.H, lower=1, clean=1)
    if info != 0 or c <= 0.0:
        return None
    Y, info_y = dtrtrs(L, problem.J_tip.T, lower=1)
    z, info_z = dtrtrs(L, problem.g, lower=1)
    U, s, _, info_s = dgesdd(Y, full_matrices=0)
    if info_y or info_z or info_s:
        return None
    b = U.T @ z
    terms = [(si * si, bi) for si, bi in zip(s.tolist(), b.tolist())]
    c2 = c * c

    def speed2(mu: float) -> tuple[float, float]:
        """|J_tip x(mu)|^2 and its derivative in mu."""
        value = slope = 0.0
        for lam, beta in terms:
            d = 1.0 / (1.0 + mu * lam)
            t = lam * beta * beta * d * d
            value += t
            slope -= 2.0 * lam * t * d
        return value, slope

    mu = 0.0
    value, slope = speed2(mu)
    if not value > c2 or not math.isfinite(value):
        return None  # the unconstrained optimum already satisfies the cone (or the data are not finite)
    for _ in range(60):
        if value - c2 <= 1e-13 * c2 or slope >= 0.0:
            break
        # Newton on psi(mu) = value^-1/2 - 1/c: psi' = -1/2 value^-3/2 slope
        root = math.sqrt(value)
        mu += (1.0 / c - 1.0 / root) / (-0.5 * slope / (value * root))
        value, slope = speed2(mu)
    else:
        return None
    shrink = np.array([mu * lam / (1.0 + mu * lam) for lam, _ in terms])
    x, info = dtrtrs(L, z - U @ (shrink * b), lower=1, trans=1)
    return x if info == 0 and math.isfinite(float(x.sum())) else None


class ClarabelQp:
    """The follower's optimizer: one Clarabel solver built once, its data updated per cycle."""

    _OK = ("Solved", "AlmostSolved")

    def __init__(self, joint_names: tuple[str, ...], v_max: np.ndarray) -> None:
        self.joint_names = joint_names
        self._solver: clarabel.DefaultSolver | None = None
        self._v_max = np.asarray(v_max, dtype=float)
        self._data: ClarabelData | None = None
        self._at_bound = AT_BOUND * np.asarray(v_max, dtype=float)
        self._at_bound_list = self._at_bound.tolist()
        self.use_shortcut = True  # False: Clarabel on every cycle (the tests' reference)

    def solve(self, problem: QpProblem) -> QpResult:
        t0 = time.perf_counter()
        if self._data is None:  # the first problem sets the objective's scale for good
            self._data = ClarabelData(self._v_max, ClarabelData.nominal_scale(problem.H, self._v_max))
        # The problem is convex: when its unconstrained minimiser lies strictly inside every
        # limit (clear of each bound by the at-bound tolerance, tip speed below its cone), it
        # is the constrained optimum, exactly. Then Clarabel has nothing to add; it runs
        # whenever a limit may be active. (Hand-written: a 5x5 solve and a bounds check.)
        try:
            free = problem.unconstrained_solution()
        except np.linalg.LinAlgError:  # singular data: let Clarabel judge (and refuse) it
            free = np.full(N, math.nan)
        if (
            self.use_shortcut
            and self._clear_of_box(problem, free)
            and norm(problem.J_tip @ free) < problem.tip_speed_max * (1.0 - 1e-5)
        ):
            return self._result(free, True, "Unconstrained", problem, 0, t0)
        # The same with the tip speed cone as the only active limit: its exact solution, when
        # that lies strictly inside the box, is the optimum (see ``tip_cone_solution``).
        cone = tip_cone_solution(problem) if not _acceptable(problem, free) else None
        if self.use_shortcut and cone is not None and self._clear_of_box(problem, cone):
            return self._result(cone, True, "TipSpeed", problem, 0, t0)
        P_values, q, A_values, b = self._data.fill(problem)
        if self._solver is None:
            self._solver = new_clarabel_solver(P_values, q, A_values, b)
        else:
            self._solver.update(P=P_values, q=q, A=A_values, b=b)
        solution = self._solver.solve()
        status = str(solution.status)
        ok = status in self._OK
        if not ok:
            # A solver built for a very different problem and updated to this one can stop at its
            # iteration limit where a solver built for this problem converges (seen on about 2 in
            # 10,000 random problems: the solver's data scaling is set when it is built). Build
            # one for this problem and try once more.
            self._solver = new_clarabel_solver(P_values, q, A_values, b)
            solution = self._solver.solve()
            status = str(solution.status)
            ok = status in self._OK
        x = solution.x
        if ok and not math.isfinite(sum(x)):
            ok, status = False, f"{status} (non-finite solution)"
        if not ok:
            return self._result(np.zeros(N), False, status, problem, solution.iterations, t0)
        # Clamp away the solver's tolerance-sized violations (the limits hold exactly) and see
        # which bounds the solution sits on. Plain floats: five elements, every cycle.
        lower, upper = problem.box.tolist()
        q_dot = []
        near = False
        for y, lo, hi, tol in zip(self._data.joint_rates(x), lower, upper, self._at_bound_list):
            y = hi if y > hi else lo if y < lo else y
            near = near or hi - y <= tol or y - lo <= tol
            q_dot.append(y)
        q_dot = np.array(q_dot)
        at_bound = None
        if not near and _acceptable(problem, free):
            # interior and the unconstrained optimum is feasible: that optimum is the exact answer
            # (the interior-point one stops within its tolerance of it)
            q_dot = free
        elif not near and cone is not None and _in_box(problem, cone):
            # clear of every box bound while the unconstrained optimum is infeasible: the cone binds,
            # and its exact solution is the optimum
            q_dot = cone
        else:
            # Guesses of the active set: the bounds the answer sits on, then those together with
            # the bounds the unconstrained optimum breaks (Clarabel can stop just outside the
            # at-bound tolerance of a bound that binds: 1.2e-6 m/s inside a stage's limit was seen).
            box = problem.box
            sits = np.abs(box - q_dot) <= self._at_bound
            broken = np.vstack([free < box[0], free > box[1]])  # (NaN breaks nothing)
            candidates = [sits, sits | broken] if broken.any() else [sits]
            if sits.any() or broken.any():
                q_dot = polish(problem, q_dot, candidates, free)
                at_bound = np.abs(box - q_dot) <= self._at_bound
        return self._result(q_dot, True, status, problem, solution.iterations, t0, at_bound)

    def _clear_of_box(self, problem: QpProblem, x: np.ndarray) -> bool:
        """Strictly inside the box, clear of each bound by the at-bound tolerance (NaN fails)."""
        lower, upper = problem.box
        return bool((x - lower > self._at_bound).all() and (upper - x > self._at_bound).all())

    def _result(self, q_dot, ok, status, problem, iterations, t0, at_bound=None) -> QpResult:
        tip_speed = norm(problem.J_tip @ q_dot)
        if tip_speed > problem.tip_speed_max:
            q_dot = q_dot * (problem.tip_speed_max / tip_speed)  # zero is in the box: stays feasible
            tip_speed = problem.tip_speed_max
        active = []
        if at_bound is not None and at_bound.any():
            for i, name in enumerate(self.joint_names):
                if at_bound[1, i]:
                    active.append(f"{name}.upper.{problem.bound_kind(i, 1)}")
                elif at_bound[0, i]:
                    active.append(f"{name}.lower.{problem.bound_kind(i, 0)}")
        if tip_speed >= problem.tip_speed_max * (1.0 - 1e-5):
            active.append("tip_speed")
        return QpResult(
            q_dot=q_dot,
            ok=ok,
            status=status,
            active=tuple(active),
            iterations=iterations,
            solve_time_s=time.perf_counter() - t0,
            tip_speed=tip_speed,
        )
