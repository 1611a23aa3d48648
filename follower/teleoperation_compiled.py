"""The teleoperation tracker's law, compiled: ``follower.teleoperation`` with its state in one array.

``CompiledTeleopTracker`` is ``follower.teleoperation.TeleopTracker`` (kept as the reference the
tests compare it with) whose target and feed-forward live in one array, so that a cycle's twist
(the module docstring of ``follower.teleoperation``) is one kernel call, and the re-anchoring of
the target's body axes another. The bookkeeping (engage, the samples' order, the feed-forward's
rates) is the reference's own code.
"""

from __future__ import annotations

import numpy as np

from common.kernel_cache import njit
from common.packed import packed
from common.so3_kernel import exp3, log3, mul3, mul3_t
from follower import teleoperation
from follower.teleoperation import TeleopTracker

# the state, one array
ANCHOR_P, CP, FF_P, FF_R, TARGET_R = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 21)
ANCHOR_R, R_CR = slice(21, 30), slice(30, 39)
SIZE = 39
KP, V_MAX, KR, W_MAX = range(4)  # the law's gains and limits (``params``)


# the reference's own plain-float functions, compiled as they are
_saturated = njit(cache=True, nogil=True)(teleoperation._saturated)
_swing = njit(cache=True, nogil=True)(teleoperation.swing)


@njit(cache=True, nogil=True)
def tracker_twist(state, p_tip, R, p_body, feedforward, params, out):
    """``TeleopTracker.twist`` on ``state`` (layout above): the body twist of {B} into ``out`` (6)."""
    anchor, cp, target = state[ANCHOR_P], state[CP], state[TARGET_R].reshape((3, 3))
    ex, ey, ez = anchor[0] + cp[0] - p_tip[0], anchor[1] + cp[1] - p_tip[1], anchor[2] + cp[2] - p_tip[2]
    vx, vy, vz = _saturated(params[KP], ex, ey, ez, params[V_MAX])
    ax, ay, az = R[0, 2], R[1, 2], R[2, 2]
    rx, ry, rz = _swing(ax, ay, az, target[0, 2], target[1, 2], target[2, 2])
    wx, wy, wz = _saturated(params[KR], rx, ry, rz, params[W_MAX])
    if feedforward:
        ff_p, ff_r = state[FF_P], state[FF_R]
        vx, vy, vz = vx + ff_p[0], vy + ff_p[1], vz + ff_p[2]
        fx, fy, fz = ff_r[0], ff_r[1], ff_r[2]
        along = fx * ax + fy * ay + fz * az
        wx, wy, wz = wx + fx - along * ax, wy + fy - along * ay, wz + fz - along * az
    lx, ly, lz = p_body[0] - p_tip[0], p_body[1] - p_tip[1], p_body[2] - p_tip[2]
    sx, sy, sz = vx + wy * lz - wz * ly, vy + wz * lx - wx * lz, vz + wx * ly - wy * lx
    for j in range(3):  # R^T v, R^T w
        out[j] = sx * R[0, j] + sy * R[1, j] + sz * R[2, j]
        out[3 + j] = wx * R[0, j] + wy * R[1, j] + wz * R[2, j]
    out[5] = 0.0


@njit(cache=True, nogil=True)
def reanchor(state, p_tip, R, x_axis, y_axis):
    """``TeleopTracker.reanchor_body_axes`` on ``state``."""
    anchor, cp = state[ANCHOR_P], state[CP]
    ex, ey, ez = anchor[0] + cp[0] - p_tip[0], anchor[1] + cp[1] - p_tip[1], anchor[2] + cp[2] - p_tip[2]
    error = (ex * R[0, 0] + ey * R[1, 0] + ez * R[2, 0], ex * R[0, 1] + ey * R[1, 1] + ez * R[2, 1])
    for i in range(2):
        if x_axis if i == 0 else y_axis:
            for k in range(3):
                anchor[k] -= R[k, i] * error[i]


@njit(cache=True, nogil=True)
def tracker_update(state, x, y, z, a, b, c, rotated, dt_s, params, work):
    """The arithmetic of ``TeleopTracker.update`` for a newer sample of increments (x, y, z) and
    (a, b, c), ``dt_s`` after the last one by the sender's clock; ``rotated``: (a, b, c) is not the
    last one's. ``work``: (3, 3, 3) scratch."""
    cp = state[CP]
    if dt_s > 0.0:  # feed-forward: rate of the cumulative increment between samples
        ff = state[FF_P]
        ff[0], ff[1], ff[2] = _saturated(1.0 / dt_s, x - cp[0], y - cp[1], z - cp[2], params[V_MAX])
    cp[0], cp[1], cp[2] = x, y, z
    if rotated:
        R_cr, turn, v = work[0], work[1], work[2, 0]
        v[0], v[1], v[2] = a, b, c
        exp3(v, R_cr)
        old = state[R_CR].reshape((3, 3))
        if dt_s > 0.0:
            mul3_t(R_cr, old, turn)
            log3(turn, v)
            ff = state[FF_R]
            ff[0], ff[1], ff[2] = _saturated(1.0 / dt_s, v[0], v[1], v[2], params[W_MAX])
        old[:, :] = R_cr
        mul3(R_cr, state[ANCHOR_R].reshape((3, 3)), state[TARGET_R].reshape((3, 3)))
    elif dt_s > 0.0:
        state[FF_R] = 0.0


class CompiledTeleopTracker(TeleopTracker):
    """``TeleopTracker`` with its twist and re-anchoring compiled (see the module docstring)."""

    _anchor_p = packed(ANCHOR_P, (3,))
    _cp = packed(CP, (3,))
    _ff_p = packed(FF_P, (3,))
    _ff_r = packed(FF_R, (3,))
    _target_R = packed(TARGET_R, (3, 3))
    _anchor_R = packed(ANCHOR_R, (3, 3))
    _R_cr = packed(R_CR, (3, 3))

    def __init__(self, cfg) -> None:
        self._state = np.zeros(SIZE)
        super().__init__(cfg)
        self._params = np.array([cfg.position_gain_per_s, cfg.max_linear_m_s, cfg.orientation_gain_per_s,
                                 cfg.max_angular_rad_s], dtype=float)  # fmt: skip
        self._ff_timeout_s = cfg.feedforward_timeout_ms * 1e-3
        R, p = np.eye(3), np.zeros(3)
        self._work = np.zeros((3, 3, 3))
        tracker_twist(self._state.copy(), p, R, p, True, self._params, np.empty(6))  # compiled (or loaded) now
        reanchor(self._state.copy(), p, R, True, True)
        tracker_update(self._state.copy(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True, 1e-3, self._params, self._work)

    def update(self, sample, t_rx: float) -> bool:
        if sample.epoch != self.epoch or sample.seq <= self.last_seq:
            return False
        (x, y, z), (a, b, c) = sample.cp, sample.cr
        rotated = sample.cr != self._cr_tuple  # exact equality: an unchanged rotation costs nothing
        tracker_update(self._state, float(x), float(y), float(z), float(a), float(b), float(c), rotated,
                       (sample.t - self._t_last_ns) * 1e-9, self._params, self._work)  # fmt: skip
        self._cp_tuple = sample.cp
        if rotated:
            self._cr_tuple = sample.cr
        self.last_seq = sample.seq
        self._t_last_ns = sample.t
        self._rx_last = t_rx
        return True

    def target(self) -> tuple[np.ndarray, np.ndarray]:
        p, R = super().target()
        return p, R.copy()  # (not a view of the state: a caller may keep it)

    def twist(self, kin, t: float) -> np.ndarray:
        out = np.empty(6)
        tracker_twist(self._state, kin.p_spatial_tip, kin.R_spatial_body, kin.p_spatial_body,
                      t - self._rx_last <= self._ff_timeout_s, self._params, out)  # fmt: skip
        return out

    def reanchor_body_axes(self, kin, axes: tuple[bool, bool]) -> None:
        reanchor(self._state, kin.p_spatial_tip, kin.R_spatial_body, bool(axes[0]), bool(axes[1]))
