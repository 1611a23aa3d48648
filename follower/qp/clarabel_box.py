"""The Clarabel adapter of the optimizer's one remaining conic problem: least squares in a box.

    min_qd  1/2 qd^T H qd - g^T qd      s.t.  l <= qd <= u

(``follower.qp`` builds H, g and the box: the joint position limits over the next cycle.)
One solver is built once and its data updated per cycle, in a fixed sparsity pattern; an
interior-point answer near a bound is refined to the exact optimum of its active set
(``polish``).
"""

from __future__ import annotations

from collections.abc import Sequence

import clarabel
import numpy as np
from scipy import sparse

N = 5
_P_ROWS, _P_COLS = np.triu_indices(N)
_P_ORDER = np.lexsort((_P_ROWS, _P_COLS))  # CSC order: by column, then row
_P_ROWS, _P_COLS = _P_ROWS[_P_ORDER], _P_COLS[_P_ORDER]


class ClarabelData:
    """Clarabel's (P values, q, A values, b) of a box problem in the fixed sparsity pattern.

    The solver works on scaled variables y = qd / v_max (so the joints are of one size) and an
    objective multiplied by ``objective_scale`` (1 / trace of the scaled Hessian at a nominal
    configuration), which keeps its value of order one: with the raw numbers (m/s, weights
    ~1e-3) the objective is ~1e-9 and Clarabel's absolute gap tolerance would stop it far from
    the optimum.

    Rows of A: 0-4 upper bounds (y <= u / v_max), 5-9 lower bounds (-y <= -l / v_max); column j
    has its entries in rows j and 5+j. The arrays are reused from cycle to cycle.
    """

    def __init__(self, v_max: np.ndarray, objective_scale: float) -> None:
        self.v_max = np.asarray(v_max, dtype=float)
        self._v_max_list = self.v_max.tolist()
        self._triu = _P_ROWS * N + _P_COLS  # flat indices of the stored (upper) entries of H
        self._P_factor = np.outer(self.v_max, self.v_max).ravel()[self._triu] * objective_scale
        self._q_factor = -self.v_max * objective_scale
        self._signed_v = np.vstack([self.v_max, -self.v_max])  # b[:5] = u / v, b[5:10] = -l / v
        self.A = np.empty((N, 2))
        self.A[:, 0] = 1.0
        self.A[:, 1] = -1.0
        self.b = np.zeros(2 * N)
        self._b_box = self.b.reshape(2, N)

    @staticmethod
    def nominal_scale(H: np.ndarray, v_max: np.ndarray) -> float:
        """1 / trace(diag(v) H diag(v)) for a representative H."""
        return 1.0 / float(np.diag(H) @ (np.asarray(v_max) ** 2))

    def fill(self, H: np.ndarray, g: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, ...]:
        np.divide(box[::-1], self._signed_v, out=self._b_box)
        return H.take(self._triu) * self._P_factor, g * self._q_factor, self.A.ravel(), self.b

    def joint_rates(self, y: list[float]) -> list[float]:
        """Back from the solver's scaled variables to joint rates."""
        return [a * b for a, b in zip(y, self._v_max_list)]


def _build_pattern() -> tuple[sparse.csc_matrix, sparse.csc_matrix]:
    P = sparse.csc_matrix((np.ones(len(_P_ROWS)), (_P_ROWS, _P_COLS)), shape=(N, N))
    rows = np.concatenate([[j, N + j] for j in range(N)])
    cols = np.repeat(np.arange(N), 2)
    A = sparse.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * N, N))
    A.sort_indices()
    return P, A


_PATTERN = _build_pattern()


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
    """A Clarabel solver for data in the fixed pattern (later updated in place)."""
    P, A = _PATTERN[0].copy(), _PATTERN[1].copy()
    P.data[:] = P_values
    A.data[:] = A_values
    return clarabel.DefaultSolver(P, q, A, b, [clarabel.NonnegativeConeT(2 * N)], clarabel_settings())


def in_box(box: np.ndarray, x: np.ndarray) -> bool:
    return bool((x >= box[0]).all() and (x <= box[1]).all())


def polish(
    H: np.ndarray,
    g: np.ndarray,
    box: np.ndarray,
    x_solver: np.ndarray,
    candidates: Sequence[np.ndarray],
    unconstrained: np.ndarray,
) -> np.ndarray:
    """Refine an interior-point solution near a bound to the exact optimum of its active set.

    An interior-point method stops a little inside the feasible set (about the square root
    of its tolerance when the optimum touches a bound with a zero multiplier). As OSQP's
    ``polish`` does, take a guess of the active bounds (each of ``candidates`` in turn, 2x5
    masks: lower, upper) as equalities, solve the reduced KKT system exactly, and keep the
    result if it is feasible and every multiplier has the right sign; first try no bound at
    all, the unconstrained optimum, which is exact when feasible (the problem is convex).
    Otherwise the solver's answer stands.
    """
    if in_box(box, unconstrained):
        return unconstrained
    lower, upper = box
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
        if signs and in_box(box, x):
            return x
    return x_solver
