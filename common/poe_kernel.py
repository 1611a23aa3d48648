"""The paper's product of exponentials (``common.poe``), compiled: the cycle's kinematics in one call.

For this 3-prismatic, 2-revolute chain every exponential is closed form (a translation, or
Rodrigues' formula), so forward kinematics and the body Jacobian (paper eq. 1-5) are a few
dozen multiplications: ``poe_kinematics`` computes what ``SherModel.kinematics`` gets from
Pinocchio (the handle's pose, the tip's position, J_SB and the tip's linear Jacobian in {S}),
from the twists that ``common.poe.load_poe`` reads from the same URDF. Pinocchio stays the
model and the tests' oracle: the two agree to 1e-12 (tests/test_kinematics.py).
"""

from __future__ import annotations

import math

import numpy as np

from common.kernel_cache import njit
from common.kinematics import HANDLE_FRAME, N_JOINTS, TIP_FRAME, Kinematics, SherModel
from common.poe import load_poe


@njit(cache=True, nogil=True)
def _exp(xi, theta, R, p):
    """exp(xi^ theta) for a unit twist xi = (v, w) (|w| = 0 prismatic, 1 revolute) into R, p."""
    vx, vy, vz, wx, wy, wz = xi[0], xi[1], xi[2], xi[3], xi[4], xi[5]
    if wx == 0.0 and wy == 0.0 and wz == 0.0:
        for i in range(3):
            for j in range(3):
                R[i, j] = 1.0 if i == j else 0.0
        p[0], p[1], p[2] = vx * theta, vy * theta, vz * theta
        return
    s, c = math.sin(theta), 1.0 - math.cos(theta)
    # R = I + s W + c W^2, W = hat(w)
    W = ((0.0, -wz, wy), (wz, 0.0, -wx), (-wy, wx, 0.0))
    for i in range(3):
        for j in range(3):
            w2 = W[i][0] * W[0][j] + W[i][1] * W[1][j] + W[i][2] * W[2][j]
            R[i, j] = (1.0 if i == j else 0.0) + s * W[i][j] + c * w2
    # p = (I - R)(w x v) + w (w . v) theta
    a0, a1, a2 = wy * vz - wz * vy, wz * vx - wx * vz, wx * vy - wy * vx
    wv = wx * vx + wy * vy + wz * vz
    for i in range(3):
        p[i] = a0 * ((1.0 if i == 0 else 0.0) - R[i, 0]) + a1 * ((1.0 if i == 1 else 0.0) - R[i, 1]) \
            + a2 * ((1.0 if i == 2 else 0.0) - R[i, 2]) + xi[3 + i] * wv * theta


@njit(cache=True, nogil=True)
def poe_kinematics(twists, home_R, home_p, tip_offset_body, q, R, p, p_tip, J, J_tip, work):
    """R_spatial_body (3x3), p_spatial_body, p_spatial_tip, J_body (6x5), J_tip_linear_spatial (3x5)
    at q, into the arrays given (``work``: 2x3x4 scratch)."""
    n = twists.shape[0]
    R[:, :] = home_R
    p[:] = home_p
    Ri, Rn = work[0, :, :3], work[1, :, :3]
    pi, pn = work[0, :, 3], work[1, :, 3]
    for i in range(n - 1, -1, -1):
        _exp(twists[i], q[i], Ri, pi)
        for r in range(3):  # tail = exp_i tail
            for c in range(3):
                Rn[r, c] = Ri[r, 0] * R[0, c] + Ri[r, 1] * R[1, c] + Ri[r, 2] * R[2, c]
            pn[r] = Ri[r, 0] * p[0] + Ri[r, 1] * p[1] + Ri[r, 2] * p[2] + pi[r]
        R[:, :] = Rn
        p[:] = pn
        # column i: Ad^-1_tail xi_i = (R^T (v - p x w), R^T w)
        v0, v1, v2, w0, w1, w2 = twists[i, 0], twists[i, 1], twists[i, 2], twists[i, 3], twists[i, 4], twists[i, 5]
        u0 = v0 - (p[1] * w2 - p[2] * w1)
        u1 = v1 - (p[2] * w0 - p[0] * w2)
        u2 = v2 - (p[0] * w1 - p[1] * w0)
        for r in range(3):
            J[r, i] = R[0, r] * u0 + R[1, r] * u1 + R[2, r] * u2
            J[3 + r, i] = R[0, r] * w0 + R[1, r] * w1 + R[2, r] * w2
    t0, t1, t2 = tip_offset_body[0], tip_offset_body[1], tip_offset_body[2]
    for r in range(3):
        p_tip[r] = p[r] + R[r, 0] * t0 + R[r, 1] * t1 + R[r, 2] * t2
    for i in range(n):  # the tip's velocity in {S}: R (v_b + w_b x r)
        a0 = J[0, i] + (J[4, i] * t2 - J[5, i] * t1)
        a1 = J[1, i] + (J[5, i] * t0 - J[3, i] * t2)
        a2 = J[2, i] + (J[3, i] * t1 - J[4, i] * t0)
        for r in range(3):
            J_tip[r, i] = R[r, 0] * a0 + R[r, 1] * a1 + R[r, 2] * a2


def poe_constants(model: SherModel) -> np.ndarray:
    """The kernel's constants of whatever chain Pinocchio holds in ``model`` (its URDF, or a copy with
    calibration errors, as the simulated robot's): packed (45,) as twists (5x6), home R (3x3), home p,
    the tip's offset in {B}. The twists are the columns of the handle's spatial (WORLD) Jacobian at
    q = 0, which are the joints' unit twists (v, w) in {S} for any serial chain of one-axis joints."""
    import pinocchio as pin

    m, data = model.model, model.model.createData()
    q0 = np.zeros(N_JOINTS)
    pin.computeJointJacobians(m, data, q0)
    pin.updateFramePlacements(m, data)
    handle, tip = m.getFrameId(HANDLE_FRAME), m.getFrameId(TIP_FRAME)
    twists = np.array(pin.getFrameJacobian(m, data, handle, pin.WORLD)).T
    home = data.oMf[handle]
    tip_body = home.rotation.T @ (data.oMf[tip].translation - home.translation)
    return np.concatenate([twists.ravel(), home.rotation.ravel(), home.translation, tip_body])


@njit(cache=True, nogil=True)
def packed_kinematics(constants, q, R, p, p_tip, J, J_tip, work):
    """``poe_kinematics`` with the constants of ``poe_constants``."""
    poe_kinematics(constants[:30].reshape((5, 6)), constants[30:39].reshape((3, 3)), constants[39:42],
                   constants[42:45], q, R, p, p_tip, J, J_tip, work)  # fmt: skip


class PoeKinematics:
    """``SherModel.kinematics`` computed by ``poe_kinematics`` (the same ``Kinematics``)."""

    def __init__(self, model: SherModel) -> None:
        poe = load_poe(model.urdf_path)
        if len(poe.twists) != N_JOINTS:
            raise ValueError(f"{model.urdf_path}: a chain of {len(poe.twists)} joints, not {N_JOINTS}")
        home = poe.home[HANDLE_FRAME]
        self._twists = np.ascontiguousarray(poe.twists, dtype=float)
        self._home_R, self._home_p = np.ascontiguousarray(home[:3, :3]), np.ascontiguousarray(home[:3, 3])
        self._tip = np.array([0.0, 0.0, -model.tool_length])
        self._work = np.empty((2, 3, 4))
        self._q = np.zeros(N_JOINTS)  # q copied in: the kernel always sees one type (a backend's may be read-only)
        self(np.zeros(N_JOINTS))  # compiled (or loaded from numba's cache) here

    def __call__(self, q: np.ndarray) -> Kinematics:
        """A new ``Kinematics`` (its arrays its own: a caller may keep it)."""
        R, p, p_tip = np.empty((3, 3)), np.empty(3), np.empty(3)
        J, J_tip = np.empty((6, N_JOINTS)), np.empty((3, N_JOINTS))
        self._q[:] = q
        poe_kinematics(self._twists, self._home_R, self._home_p, self._tip, self._q, R, p, p_tip, J, J_tip, self._work)
        return Kinematics(q=q, R_spatial_body=R, p_spatial_body=p, p_spatial_tip=p_tip, J_body=J,
                          J_tip_linear_spatial=J_tip)  # fmt: skip
