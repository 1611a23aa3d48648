"""Teleoperation: track target = tip pose at engage + cumulative increments of the epoch.

The tracker holds the anchor (tip pose when the epoch was engaged) and the newest
cumulative increment (``cp``, ``cr``) of the current epoch. Because the leader sends the
cumulative value, a lost sample loses no motion, and a duplicated or reordered one (``seq``
not newer) adds none. The law is proportional, rate-limited, with the increment rate as
feed-forward:

    v_tip = ff_p + sat(Kp (p* - p_tip)),      w = ff_r + sat(Kr log(R* R^T))      (in {S})

converted to the body twist of {B}. The roll about the tool axis, which SHER cannot
produce, is dropped.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from common.config import TeleoperationConfig
from common.kinematics import Kinematics
from common.messages import ServoCr
from common.vec import cross3, norm


def saturate(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to Euclidean norm ``limit`` if longer."""
    size = norm(v)
    return v * (limit / size) if size > limit else v


class TeleopTracker:
    """Target pose bookkeeping and the tracking law of one engage epoch."""

    def __init__(self, cfg: TeleoperationConfig) -> None:
        self.cfg = cfg
        self.epoch: int | None = None
        self.last_seq = -1
        self._anchor_p = np.zeros(3)  # m, tip position in {S} at engage (re-anchored per axis)
        self._anchor_R = np.eye(3)  # tip orientation in {S} at engage
        self._cp = np.zeros(3)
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
        cp, R_cr = np.array(sample.cp), pin.exp3(np.array(sample.cr))
        dt_s = (sample.t - self._t_last_ns) * 1e-9
        if dt_s > 0.0:
            self._ff_p = saturate((cp - self._cp) / dt_s, self.cfg.max_linear_m_s)
            turn = pin.log3(R_cr @ self._R_cr.T)
            self._ff_r = saturate(turn / dt_s, self.cfg.max_angular_rad_s)
        self._cp, self._R_cr = cp, R_cr
        self._target_R = R_cr @ self._anchor_R
        self.last_seq = sample.seq
        self._t_last_ns = sample.t
        self._rx_last = t_rx
        return True

    @property
    def last_rx(self) -> float:
        """Follower time (s) at which the newest accepted sample was received."""
        return self._rx_last

    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """(p*, R*): the tip pose the operator asks for, in {S}."""
        return self._anchor_p + self._cp, self._target_R

    def reanchor_body_axes(self, kin: Kinematics, axes: tuple[bool, bool]) -> None:
        """Make the target agree with the tip along body x and/or y (adaptive owns them)."""
        target_p, _ = self.target()
        error_body = kin.R_spatial_body.T @ (target_p - kin.p_spatial_tip)
        for i in (0, 1):
            if axes[i]:
                self._anchor_p -= kin.R_spatial_body[:, i] * error_body[i]

    def twist(self, kin: Kinematics, t: float) -> np.ndarray:
        """Desired body twist of {B} (v m/s, w rad/s, in {B}) that tracks the target."""
        cfg = self.cfg
        target_p, target_R = self.target()
        fresh = t - self._rx_last <= cfg.feedforward_timeout_ms * 1e-3
        v_tip = saturate(cfg.position_gain_per_s * (target_p - kin.p_spatial_tip), cfg.max_linear_m_s)
        w = saturate(cfg.orientation_gain_per_s * pin.log3(target_R @ kin.R_spatial_body.T), cfg.max_angular_rad_s)
        if fresh:
            v_tip = v_tip + self._ff_p
            w = w + self._ff_r
        R = kin.R_spatial_body
        v_body_origin = v_tip + cross3(w, kin.p_spatial_body - kin.p_spatial_tip)
        twist = np.concatenate((v_body_origin, w)).reshape(2, 3) @ R  # rows: R^T v, R^T w
        twist = twist.ravel()
        twist[5] = 0.0  # roll about the tool axis: not producible
        return twist
