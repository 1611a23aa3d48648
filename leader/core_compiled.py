"""The leader core's per-cycle math, compiled: the scaled, registered pose increments and the haptic force.

``CompiledLeaderCore`` is ``leader.core.LeaderCore`` (kept as the reference the tests compare it
with) whose motion state lives in one array, so that a cycle's pose mapping (module docstring of
``leader.core``: cp, R_cum, cr, and the increments dp, dr since the last sample sent) is one
kernel call, and the haptic rendering of a follower's sclera force another. The rules (engage,
clutch, epochs, scale changes, force plausibility, ordering) are the reference's own code.
"""

from __future__ import annotations

import numpy as np

from common.kernel_cache import njit
from common.packed import packed
from common.so3_kernel import exp3, log3, mul3, mul3_t
from leader import core as reference
from leader.core import POSE_DTYPES, LeaderCore

ROTATION_TOLERANCE, JUMP_DT_MAX_S = reference.ROTATION_TOLERANCE, reference.JUMP_DT_MAX_S
DEVICE_SPEED_MAX_M_S, DEVICE_JUMP_MARGIN_M = reference.DEVICE_SPEED_MAX_M_S, reference.DEVICE_JUMP_MARGIN_M
DEVICE_TURN_MAX_RAD_S, DEVICE_JUMP_MARGIN_RAD = reference.DEVICE_TURN_MAX_RAD_S, reference.DEVICE_JUMP_MARGIN_RAD

SURE = 1.0 - 1e-9  # the fast path passes a pose only this far inside every bound: the reference judges the rest

# the motion state, one array
CP, CP_BASE, P_ANCHOR, LAST_P, CR, DP, DR = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15),
                                             slice(15, 18), slice(18, 21))  # fmt: skip
R_ANCHOR, R_BASE, R_CUM, LAST_R, R_REG = slice(21, 30), slice(30, 39), slice(39, 48), slice(48, 57), slice(57, 66)
SIZE = 66


@njit(cache=True, nogil=True)
def leader_pose(state, p_device, R_device, transmitting, scale, rotation_scale):
    """One cycle's pose mapping on ``state`` (layout above): cp, R_cum, cr while transmitting, then
    dp, dr against the last sample sent, which they become."""
    cp, R_cum, R_reg = state[CP], state[R_CUM].reshape((3, 3)), state[R_REG].reshape((3, 3))
    A, B = np.empty((3, 3)), np.empty((3, 3))
    w = np.empty(3)
    if transmitting:
        anchor, base = state[P_ANCHOR], state[CP_BASE]
        for i in range(3):
            cp[i] = base[i] + scale * (R_reg[i, 0] * (p_device[0] - anchor[0]) + R_reg[i, 1] * (p_device[1] - anchor[1])
                                       + R_reg[i, 2] * (p_device[2] - anchor[2]))  # fmt: skip
        mul3(R_reg, R_device, A)  # R_reg R_dev R_anchor^T R_reg^T
        mul3_t(A, state[R_ANCHOR].reshape((3, 3)), B)
        mul3_t(B, R_reg, A)
        log3(A, w)
        for i in range(3):
            w[i] *= rotation_scale
        exp3(w, B)
        mul3(B, state[R_BASE].reshape((3, 3)), R_cum)
        log3(R_cum, state[CR])
    last_p, last_R = state[LAST_P], state[LAST_R].reshape((3, 3))
    dp = state[DP]
    for i in range(3):
        dp[i] = cp[i] - last_p[i]
    mul3_t(R_cum, last_R, A)
    log3(A, state[DR])
    last_p[:] = cp
    last_R[:, :] = R_cum


@njit(cache=True, nogil=True)
def haptic_force(rot, fs_x, fs_y, R_reg, gain, limit, fade, out):
    """The sclera's reaction on the tool, in the device frame: -gain R_reg^T R_tip (fs_x, fs_y, 0),
    clamped to ``limit`` (N), times ``fade``."""
    R = np.empty((3, 3))
    exp3(rot, R)
    reaction = np.empty(3)
    for i in range(3):
        reaction[i] = -(R[i, 0] * fs_x + R[i, 1] * fs_y)
    size2 = 0.0
    for i in range(3):
        out[i] = gain * (R_reg[0, i] * reaction[0] + R_reg[1, i] * reaction[1] + R_reg[2, i] * reaction[2])
        size2 += out[i] * out[i]
    size = np.sqrt(size2)
    if size > limit:
        for i in range(3):
            out[i] *= limit / size
    for i in range(3):
        out[i] = fade * out[i]


@njit(cache=True, nogil=True)
def device_plainly_good(p, R, jump, dt, p0, R0):
    """True if the pose ``p``, ``R`` passes ``leader.core.device_pose`` (finite, orthonormal, not a
    reflection) and, with ``jump``, ``device_jump`` from ``p0``, ``R0`` over ``dt`` s, each by a margin
    (``SURE``) that no rounding difference from the reference's arithmetic can cross. False is not a
    verdict: the reference's own checks then judge the sample and say what is wrong."""
    for i in range(3):
        if not np.isfinite(p[i]):
            return False
        for j in range(3):
            if not np.isfinite(R[i, j]):
                return False
    tol = ROTATION_TOLERANCE * SURE
    for i in range(3):
        for j in range(i, 3):
            d = R[i, 0] * R[j, 0] + R[i, 1] * R[j, 1] + R[i, 2] * R[j, 2]
            if abs(d - (1.0 if i == j else 0.0)) > tol:
                return False
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]) + R[0, 1] * (R[1, 2] * R[2, 0] - R[1, 0] * R[2, 2])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))  # fmt: skip
    if det < 0.5:  # orthonormal rows: +1 for a rotation, -1 for a reflection
        return False
    if jump:
        moved2 = (p[0] - p0[0]) ** 2 + (p[1] - p0[1]) ** 2 + (p[2] - p0[2]) ** 2
        bound = (DEVICE_SPEED_MAX_M_S * dt + DEVICE_JUMP_MARGIN_M) * SURE
        if not moved2 <= bound * bound:
            return False
        trace = 0.0
        for i in range(3):
            for j in range(3):
                trace += R[i, j] * R0[i, j]
        turned = np.arccos(min(max(0.5 * (trace - 1.0), -1.0), 1.0))
        if not turned <= (DEVICE_TURN_MAX_RAD_S * dt + DEVICE_JUMP_MARGIN_RAD) * SURE:
            return False
    return True


class CompiledLeaderCore(LeaderCore):
    """``LeaderCore`` with its pose mapping and haptic rendering compiled (see the module docstring)."""

    _cp = packed(CP, (3,))
    _cp_base = packed(CP_BASE, (3,))
    _p_anchor = packed(P_ANCHOR, (3,))
    _last_sent_p = packed(LAST_P, (3,))
    _cr = packed(CR, (3,))
    _R_anchor = packed(R_ANCHOR, (3, 3))
    _R_base = packed(R_BASE, (3, 3))
    _R_cum = packed(R_CUM, (3, 3))
    _last_sent_R = packed(LAST_R, (3, 3))

    def __init__(self, *args, **kwargs) -> None:
        self._state = np.zeros(SIZE)
        self._p_in, self._R_in = np.zeros(3), np.zeros((3, 3))
        self._p_dev, self._R_dev = np.zeros(3), np.zeros((3, 3))  # this cycle's device pose, float64
        self._p_prev, self._R_prev = np.zeros(3), np.zeros((3, 3))  # the previous pose (``_previous_pose``)
        self._t_prev: int | None = None
        self._rot_in, self._force_out = np.zeros(3), np.zeros(3)
        super().__init__(*args, **kwargs)
        self._state[R_REG] = self.R_reg.reshape(-1)
        self._R_reg = np.ascontiguousarray(self.R_reg, dtype=float)
        self._rotation_scale = float(self.cfg.rotation_scale)
        state = self._state.copy()  # compiled (or loaded from numba's cache) now, on a copy
        leader_pose(state, self._p_in, np.eye(3), True, 1.0, 1.0)
        haptic_force(self._rot_in, 0.0, 0.0, self._R_reg, 1.0, 1.0, 1.0, self._force_out)
        device_plainly_good(self._p_dev, self._R_dev, True, 0.0, self._p_prev, self._R_prev)

    @property
    def _previous_pose(self):
        """The reference's (t_ns, p, R) of the last sample that was a pose, kept in arrays."""
        if self._t_prev is None:
            return None
        return self._t_prev, tuple(self._p_prev.tolist()), tuple(self._R_prev.tolist())

    @_previous_pose.setter
    def _previous_pose(self, pose) -> None:
        if pose is None:
            self._t_prev = None
            return
        self._t_prev, self._p_prev[:], self._R_prev[:, :] = pose[0], pose[1], pose[2]

    def _check_device(self, t_ns: int, device) -> str | None:
        """The reference's check (``LeaderCore._check_device``), with a good pose of the reference's
        own types passed by one kernel call; every other sample goes to the reference's code."""
        p, R = device.p_device, device.R_device
        if (p.__class__ is np.ndarray and p.shape == (3,) and p.dtype in POSE_DTYPES
                and R.__class__ is np.ndarray and R.shape == (3, 3) and R.dtype in POSE_DTYPES):  # fmt: skip
            self._p_dev[:], self._R_dev[:, :] = p, R  # (float32 exactly in float64, as the reference's lists)
            # (a bool, whatever a driver gave for its buttons: another type would compile the kernel anew mid-loop)
            jump = bool(self.transmitting and device.engage and not device.clutch and self._t_prev is not None)
            dt = min(max((t_ns - self._t_prev) * 1e-9, 0.0), JUMP_DT_MAX_S) if jump else 0.0
            if device_plainly_good(self._p_dev, self._R_dev, jump, dt, self._p_prev, self._R_prev):
                self._t_prev = t_ns
                self._p_prev[:], self._R_prev[:, :] = self._p_dev, self._R_dev
                return None
        return super()._check_device(t_ns, device)

    def _pose(self, device) -> tuple[tuple, tuple]:
        if self.transmitting:  # (the device sample is read only then: a refused one may not even be a pose)
            self._p_in[:] = device.p_device
            self._R_in[:, :] = device.R_device
        state = self._state
        leader_pose(state, self._p_in, self._R_in, self.transmitting, float(self.scale), self._rotation_scale)
        return tuple(state[DP].tolist()), tuple(state[DR].tolist())

    def _rendered(self, fs, rot, gain: float, limit: float, fade: float) -> np.ndarray:
        self._rot_in[:] = rot
        out = np.empty(3)
        haptic_force(self._rot_in, float(fs[0]), float(fs[1]), self._R_reg, float(gain), float(limit), float(fade), out)
        return out
