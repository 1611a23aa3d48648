"""SHER 2.1 joints behind a Galil-style velocity loop.

First-order joint velocity response (time constant of a few ms), acceleration and velocity
limits, mechanical hard stops a little beyond the soft (URDF) limits, encoder quantisation,
and a command timeout: without a new command the loop ramps to zero, as a real motion
controller's watchdog would.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import SimRobotConfig
from common.kinematics import JointLimits
from common.readings import JointReading
from common.vec import all_finite, any_nonzero


class SimRobot:
    def __init__(self, limits: JointLimits, cfg: SimRobotConfig, q0: np.ndarray) -> None:
        self.limits = limits
        self.cfg = cfg
        p = limits.prismatic
        self.accel_limit = np.where(p, cfg.accel_limit_m_s2, cfg.accel_limit_rad_s2)
        self.resolution = np.where(p, cfg.encoder_resolution_m, cfg.encoder_resolution_rad)
        margin = np.where(p, cfg.hard_stop_margin_m, cfg.hard_stop_margin_rad)
        self.stop_lower = limits.lower - margin
        self.stop_upper = limits.upper + margin
        self.q = np.array(q0, dtype=float)  # true joint positions
        self.v = np.zeros(5)  # true joint velocities
        self.command = np.zeros(5)
        self.t = 0.0
        self._t_command = -math.inf
        self.hard_stop_hits = 0

    def command_joint_velocity(self, q_dot: np.ndarray) -> np.ndarray:
        """Take a velocity command; the loop clips it to the velocity limits and returns that."""
        applied = np.minimum(np.maximum(np.asarray(q_dot, dtype=float), -self.limits.velocity), self.limits.velocity)
        if not all_finite(applied):
            applied = np.zeros(5)
        self.command = applied
        self._t_command = self.t
        return applied

    def advance(self, dt: float) -> None:
        """Integrate the joint dynamics over ``dt`` seconds."""
        target = self.command if self.t - self._t_command <= self.cfg.command_timeout_s else np.zeros(5)
        blend = 1.0 - math.exp(-dt / self.cfg.velocity_time_constant_s)
        dv = np.minimum(np.maximum(blend * (target - self.v), -self.accel_limit * dt), self.accel_limit * dt)
        v_new = self.v + dv
        q_new = self.q + 0.5 * (self.v + v_new) * dt
        hit = (q_new < self.stop_lower) | (q_new > self.stop_upper)
        if any_nonzero(hit):
            self.hard_stop_hits += int(hit.sum())
            q_new = np.minimum(np.maximum(q_new, self.stop_lower), self.stop_upper)
            v_new = np.where(hit, 0.0, v_new)
        self.q, self.v = q_new, v_new
        self.t += dt

    def read_joints(self) -> JointReading:
        """Encoder reading: positions quantised to the encoder resolution."""
        q = np.round(self.q / self.resolution) * self.resolution
        return JointReading(t=self.t, q=q, q_dot=self.v.copy())
