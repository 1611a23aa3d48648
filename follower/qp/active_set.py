"""The exact solver of the optimizer's box least squares: a primal active set, compiled.

    min_x  1/2 x^T H x - g^T x      s.t.  lower <= x <= upper        (H symmetric positive definite)

Five variables and ten bounds: a primal active-set method (Nocedal & Wright, "Numerical
Optimization", algorithm 16.3, specialised to bounds) reaches the exact optimum in a few
iterations, each a Cholesky solve of the free joints' block. Its answer is certified by the
KKT conditions (``kkt_certified``): inside the box, stationary in every free joint, and each
bound's multiplier of the right sign. What it cannot certify (an iteration cap, a Cholesky
breakdown, a residual over the tolerance) it says so with a code, and the caller falls back
to Clarabel (``follower.qp.clarabel_box``), which stays the reference.

Written here, not taken from a library: the QP libraries on the package index that run
without a Python call per iteration (quadprog, qpOASES' wrappers, OSQP, Clarabel) are called
from Python and cost 10-30 us a solve; this one runs inside the cycle's compiled kernel.
"""

from __future__ import annotations

import numpy as np

from common.kernel_cache import njit

MAX_ITERATIONS = 50  # a 5-joint problem needs at most ~10 (each bound entered and left once or twice)
KKT_TOLERANCE = 1e-10  # residuals relative to max(|g|, |H| |x|): a Cholesky solve leaves ~1e-15

# return codes
CERTIFIED = 0
NOT_CONVERGED = 1  # the iteration cap (degenerate cycling)
NOT_POSITIVE_DEFINITE = 2  # a block of H failed its Cholesky factorisation
NOT_CERTIFIED = 3  # an answer whose KKT residuals exceed the tolerance
NOT_FINITE = 4  # H, g or a bound is not finite

AT_UPPER = 1
AT_LOWER = -1
FREE = 0


@njit(cache=True, nogil=True)
def solve_block(H, rhs, index, n_free, L, y, x):
    """x[index[:n_free]] = H[F, F]^-1 rhs[F] by Cholesky (L, y: work), F = index[:n_free]. False if
    H[F, F] is not positive definite."""
    for a in range(n_free):
        i = index[a]
        for b in range(a + 1):
            s = H[i, index[b]]
            for k in range(b):
                s -= L[a, k] * L[b, k]
            if a == b:
                if not s > 0.0:
                    return False
                L[a, a] = np.sqrt(s)
            else:
                L[a, b] = s / L[b, b]
    for a in range(n_free):
        s = rhs[index[a]]
        for k in range(a):
            s -= L[a, k] * y[k]
        y[a] = s / L[a, a]
    for a in range(n_free - 1, -1, -1):
        s = y[a]
        for k in range(a + 1, n_free):
            s -= L[k, a] * y[k]
        y[a] = s / L[a, a]
    for a in range(n_free):
        x[index[a]] = y[a]
    return True


@njit(cache=True, nogil=True)
def _tolerance(H, g, x):
    return KKT_TOLERANCE * kkt_scale(H, g, x)


@njit(cache=True, nogil=True)
def kkt_scale(H, g, x):
    """What the KKT residuals at ``x`` are measured against: max(|g|, |H| |x|) (max norms)."""
    n = x.shape[0]
    g_max = 0.0
    x_max = 0.0
    h_max = 0.0
    for i in range(n):
        g_max = max(g_max, abs(g[i]))
        x_max = max(x_max, abs(x[i]))
        for j in range(n):
            h_max = max(h_max, abs(H[i, j]))
    return max(g_max, h_max * x_max)


@njit(cache=True, nogil=True)
def kkt_certified(H, g, lower, upper, x, state, tolerance):
    """The KKT conditions of the box problem at ``x`` with active set ``state`` (-1 at lower, 1 at
    upper, 0 free): x in the box (exactly at the bounds it claims), the gradient H x - g within
    ``tolerance`` of zero in each free joint, <= tolerance at an upper bound, >= -tolerance at a
    lower one. For a convex problem these make x its optimum."""
    n = x.shape[0]
    for j in range(n):
        xj = x[j]
        if not (lower[j] <= xj <= upper[j]):
            return False
        gradient = -g[j]
        for k in range(n):
            gradient += H[j, k] * x[k]
        if not np.isfinite(gradient):
            return False
        if state[j] == AT_UPPER:
            if xj != upper[j] or (gradient > tolerance and lower[j] != upper[j]):
                return False
        elif state[j] == AT_LOWER:
            if xj != lower[j] or (gradient < -tolerance and lower[j] != upper[j]):
                return False
        elif abs(gradient) > tolerance:
            return False
    return True


@njit(cache=True, nogil=True)
def box_least_squares(H, g, lower, upper, start, x, state, work, L, index):
    """The optimum of the box problem into ``x`` (and its active set into ``state``), from ``start``
    clipped into the box as the first iterate (the unconstrained optimum: its broken bounds are then
    the first guess of the active set). ``work`` (3, n), ``L`` (n, n), ``index`` (n,) are scratch.
    Returns (code, iterations); ``CERTIFIED`` only for an answer ``kkt_certified`` accepts."""
    n = x.shape[0]
    for j in range(n):
        if not (np.isfinite(g[j]) and np.isfinite(lower[j]) and np.isfinite(upper[j]) and lower[j] <= upper[j]):
            return NOT_FINITE, 0
        for k in range(n):
            if not np.isfinite(H[j, k]):
                return NOT_FINITE, 0
    for j in range(n):
        s = start[j]
        if s >= upper[j]:
            x[j], state[j] = upper[j], AT_UPPER
        elif s <= lower[j]:
            x[j], state[j] = lower[j], AT_LOWER
        elif np.isfinite(s):
            x[j], state[j] = s, FREE
        else:
            x[j], state[j] = 0.0, FREE  # zero is always in the box
    rhs, x_new, y = work[0], work[1], work[2]
    at_minimum = False  # x minimises the objective with the bounds of ``state`` held
    for iteration in range(1, MAX_ITERATIONS + 1):
        if not at_minimum:
            n_free = 0
            for j in range(n):
                if state[j] == FREE:
                    index[n_free] = j
                    n_free += 1
            for a in range(n_free):
                i = index[a]
                s = g[i]
                for j in range(n):
                    if state[j] != FREE:
                        s -= H[i, j] * x[j]
                rhs[i] = s
            if n_free > 0 and not solve_block(H, rhs, index, n_free, L, y, x_new):
                return NOT_POSITIVE_DEFINITE, iteration
            # step towards the minimiser of this active set, as far as the box allows
            alpha = 1.0
            blocking = -1
            side = FREE
            for a in range(n_free):
                j = index[a]
                p = x_new[j] - x[j]
                if p > 0.0 and x_new[j] > upper[j]:
                    r = (upper[j] - x[j]) / p
                    if r < alpha:
                        alpha, blocking, side = r, j, AT_UPPER
                elif p < 0.0 and x_new[j] < lower[j]:
                    r = (lower[j] - x[j]) / p
                    if r < alpha:
                        alpha, blocking, side = r, j, AT_LOWER
            for a in range(n_free):
                j = index[a]
                if blocking < 0:
                    x[j] = x_new[j]
                else:  # (clipped: a rounding of alpha must not leave the box)
                    x[j] = min(max(x[j] + alpha * (x_new[j] - x[j]), lower[j]), upper[j])
            if blocking >= 0:
                x[blocking] = upper[blocking] if side == AT_UPPER else lower[blocking]
                state[blocking] = side
            else:
                at_minimum = True
            continue
        # at the minimiser of the active set: release the bound whose multiplier has the wrong sign the most
        tolerance = _tolerance(H, g, x)
        worst = tolerance
        release = -1
        for j in range(n):
            if state[j] == FREE or lower[j] == upper[j]:
                continue
            gradient = -g[j]
            for k in range(n):
                gradient += H[j, k] * x[k]
            wrong = gradient if state[j] == AT_UPPER else -gradient  # the multiplier is minus this
            if wrong > worst:
                worst, release = wrong, j
        if release < 0:
            if kkt_certified(H, g, lower, upper, x, state, tolerance):
                return CERTIFIED, iteration
            return NOT_CERTIFIED, iteration
        state[release] = FREE
        at_minimum = False
    return NOT_CONVERGED, MAX_ITERATIONS


class BoxSolver:
    """``box_least_squares`` with its scratch arrays allocated once (n joints)."""

    def __init__(self, n: int = 5) -> None:
        self.x = np.zeros(n)
        self.state = np.zeros(n, dtype=np.int8)
        self._work = np.zeros((3, n))
        self._L = np.zeros((n, n))
        self._index = np.zeros(n, dtype=np.int64)

    def solve(self, H, g, lower, upper, start) -> tuple[int, int]:
        """(code, iterations); the answer in ``self.x``, its active set in ``self.state``."""
        return box_least_squares(H, g, lower, upper, start, self.x, self.state, self._work, self._L, self._index)
