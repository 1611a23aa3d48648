"""Teleoperation: track target = tip pose at engage + cumulative increments of the epoch.

The tracker holds the anchor (tip pose when the epoch was engaged) and the newest
cumulative increment (``cp``, ``cr``) of the current epoch. Because the leader sends the
cumulative value, a lost sample loses no motion, and a duplicated or reordered one (``seq``
not newer) adds none. The law is proportional, rate-limited, with the increment rate as
feed-forward:

    v_tip = ff_p + sat(Kp (p* - p_tip)),      w = P (ff_r) + sat(Kr swing(R* R^T))      (in {S})

converted to the body twist of {B}. SHER cannot roll the tool about its own axis, so only
reachable rotations enter: the orientation error is the swing of R* R^T about the tool axis
z_B (the smallest rotation taking z_B to the target's z*; its twist about z_B, the stylus
roll, is removed before the saturation, so it never eats the rate limit nor turns the
pointing), and P drops the feed-forward's component along z_B.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from common.config import TeleoperationConfig
from common.kinematics import Kinematics
from common.messages import ServoCr

ZERO3 = np.zeros(3)
ZERO3.setflags(write=False)


class TeleopTracker:
    """Target pose bookkeeping and the tracking law of one engage epoch."""

    def __init__(self, cfg: TeleoperationConfig) -> None:
        self.cfg = cfg
        self.epoch: int | None = None
        self.last_seq = -1
        self._anchor_p = np.zeros(3)  # m, tip position in {S} at engage (re-anchored per axis)
        self._anchor_R = np.eye(3)  # tip orientation in {S} at engage
        self._cp = np.zeros(3)
        self._cp_tuple = (0.0, 0.0, 0.0)
        self._cr_tuple = (0.0, 0.0, 0.0)
        self._R_cr = np.eye(3)  # rotation of the cumulative increment cr
        self._target_R = np.eye(3)
        self._t_last_ns = 0
        self._rx_last = -np.inf  # s, follower time the newest sample was taken
        self._ff_p = np.zeros(3)
        self._ff_r = np.zeros(3)

    def engage(self, sample: ServoCr, kin: Kinematics, t_rx: float) -> None:
        """Begin tracking ``sample``'s epoch from the current tip pose."""
        self.epoch = sample.epoch
        self.last_seq = sample.seq
        self._anchor_p = kin.p_spatial_tip.copy()
        self._anchor_R = kin.R_spatial_body.copy()
        self._cp = np.array(sample.cp)
        self._cp_tuple = sample.cp
        self._cr_tuple = sample.cr
        self._R_cr = pin.exp3(np.array(sample.cr))
        self._target_R = self._R_cr @ self._anchor_R
        self._t_last_ns = sample.t
        self._rx_last = t_rx
        self._ff_p = np.zeros(3)
        self._ff_r = np.zeros(3)

    def update(self, sample: ServoCr, t_rx: float) -> bool:
        """Take a newer sample of the current epoch; returns False for stale or duplicate ones."""
        if sample.epoch != self.epoch or sample.seq <= self.last_seq:
            return False
        cfg = self.cfg
        dt_s = (sample.t - self._t_last_ns) * 1e-9
        if dt_s > 0.0:  # feed-forward: rate of the cumulative increment between samples
            (x, y, z), (x0, y0, z0) = sample.cp, self._cp_tuple
            self._ff_p = np.array(_saturated(1.0 / dt_s, x - x0, y - y0, z - z0, cfg.max_linear_m_s))
        self._cp = np.array(sample.cp)
        self._cp_tuple = sample.cp
        if sample.cr != self._cr_tuple:  # exact equality: an unchanged rotation costs nothing
            R_cr = pin.exp3(np.array(sample.cr))
            if dt_s > 0.0:
                x, y, z = pin.log3(R_cr @ self._R_cr.T).tolist()
                self._ff_r = np.array(_saturated(1.0 / dt_s, x, y, z, cfg.max_angular_rad_s))
            self._R_cr = R_cr
            self._cr_tuple = sample.cr
            self._target_R = R_cr @ self._anchor_R
        elif dt_s > 0.0:
            self._ff_r = ZERO3
        self.last_seq = sample.seq
        self._t_last_ns = sample.t
        self._rx_last = t_rx
        return True

    @property
    def last_t_ns(self) -> int:
        """Sender time (ns) of the newest accepted sample."""
        return self._t_last_ns

    @property
    def cp(self) -> tuple[float, float, float]:
        """The newest accepted cumulative translation (m, {S})."""
        return self._cp_tuple

    @property
    def last_rx(self) -> float:
        """Follower time (s) at which the newest accepted sample was received."""
        return self._rx_last

    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """(p*, R*): the tip pose the operator asks for, in {S}."""
        return self._anchor_p + self._cp, self._target_R

    def reanchor_body_axes(self, kin: Kinematics, axes: tuple[bool, bool]) -> None:
        """Make the target agree with the tip along body x and/or y (adaptive owns them)."""
        R = kin.R_spatial_body
        error_body = (self._anchor_p + self._cp - kin.p_spatial_tip) @ R  # R^T (p* - p_tip)
        for i in (0, 1):
            if axes[i]:
                self._anchor_p -= R[:, i] * float(error_body[i])

    def twist(self, kin: Kinematics, t: float) -> np.ndarray:
        """Desired body twist of {B} (v m/s, w rad/s, in {B}) that tracks the target.

        Written with plain floats for the 3-vectors: this runs every cycle, and numpy's
        per-call overhead on 3-element arrays would dominate its cost.
        """
        cfg = self.cfg
        ex, ey, ez = (self._anchor_p + self._cp - kin.p_spatial_tip).tolist()
        vx, vy, vz = _saturated(cfg.position_gain_per_s, ex, ey, ez, cfg.max_linear_m_s)
        ax, ay, az = kin.R_spatial_body[:, 2].tolist()  # tool axis z_B in {S}
        rx, ry, rz = swing(ax, ay, az, *self._target_R[:, 2].tolist())
        wx, wy, wz = _saturated(cfg.orientation_gain_per_s, rx, ry, rz, cfg.max_angular_rad_s)
        if t - self._rx_last <= cfg.feedforward_timeout_ms * 1e-3:
            fx, fy, fz = self._ff_p.tolist()
            vx, vy, vz = vx + fx, vy + fy, vz + fz
            fx, fy, fz = self._ff_r.tolist()
            along = fx * ax + fy * ay + fz * az  # roll rate of the stylus about the tool axis: not producible
            wx, wy, wz = wx + fx - along * ax, wy + fy - along * ay, wz + fz - along * az
        # velocity of the handle origin: v_tip + w x (p_B - p_T), with p_B - p_T = L z_B
        lx, ly, lz = kin.p_spatial_body.tolist()
        tx, ty, tz = kin.p_spatial_tip.tolist()
        lx, ly, lz = lx - tx, ly - ty, lz - tz
        spatial = np.array([[vx + wy * lz - wz * ly, vy + wz * lx - wx * lz, vz + wx * ly - wy * lx], [wx, wy, wz]])
        twist = (spatial @ kin.R_spatial_body).ravel()  # rows: R^T v, R^T w
        twist[5] = 0.0  # roll about the tool axis: not producible
        return twist


def swing(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> tuple[float, float, float]:
    """Rotation vector (rad, in {S}) of the smallest rotation taking unit vector a to unit vector b.

    For a = z_B and b = R* e_z it is the swing of R* R^T about z_B (swing-twist decomposition
    R* R^T = swing twist, twist about z_B). Perpendicular to a by construction; for opposite
    vectors (an angle of pi, the axis undetermined) it turns about e_x x a (or e_z x a).
    """
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    s = math.sqrt(cx * cx + cy * cy + cz * cz)
    angle = math.atan2(s, ax * bx + ay * by + az * bz)
    if s < 1e-12:
        if angle < 1.0:  # aligned
            return 0.0, 0.0, 0.0
        px, py, pz = (0.0, -az, ay) if abs(ax) < 0.9 else (-ay, ax, 0.0)  # a x e_x or a x e_z
        s = math.sqrt(px * px + py * py + pz * pz)
        cx, cy, cz = px, py, pz
    k = angle / s
    return cx * k, cy * k, cz * k


def _saturated(gain: float, x: float, y: float, z: float, limit: float) -> tuple[float, float, float]:
    """gain * (x, y, z), scaled down to Euclidean norm ``limit`` if longer."""
    x, y, z = gain * x, gain * y, gain * z
    size = math.sqrt(x * x + y * y + z * z)
    if size > limit:
        k = limit / size
        return x * k, y * k, z * k
    return x, y, z
