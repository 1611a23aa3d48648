"""The robot's joint velocity loop as the follower models it (pure).

First order with lag ``lag_s`` towards the command, each joint's change clipped by its
acceleration limit: the simulated stages' loop, and an assumption for the real Galil until
measured on the robot (``control.readings.drive_*``). The reading checks predict the motion
the commands should cause with it; the QP predicts whether a command would be bent.
``step_into`` and ``travel_into`` are ``DriveModel.step`` and ``DriveModel.travel`` compiled, for
the kernels of both (the same arithmetic, in the same order).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from common.config import ReadingsConfig
from common.kernel_cache import njit
from common.kinematics import JointLimits

SUBSTEP_S = 1e-3  # a long step is integrated in substeps of at most this


class DriveModel(NamedTuple):
    lag_s: float
    accel: np.ndarray  # (5,) per-joint acceleration limit, m/s^2 or rad/s^2

    @classmethod
    def from_config(cls, cfg: ReadingsConfig, limits: JointLimits) -> DriveModel:
        return cls(cfg.drive_lag_s, np.where(limits.prismatic, cfg.drive_accel_m_s2, cfg.drive_accel_rad_s2))

    def step(self, v: np.ndarray, command: np.ndarray, dt: float) -> np.ndarray:
        """The joint velocities ``dt`` after ``v`` under ``command``."""
        reach = self.accel * dt
        return v + np.minimum(np.maximum((1.0 - math.exp(-dt / self.lag_s)) * (command - v), -reach), reach)

    def travel(
        self, v: np.ndarray, command: np.ndarray, dt: float, substep_s: float = SUBSTEP_S
    ) -> tuple[np.ndarray, np.ndarray]:
        """The joint velocities ``dt`` after ``v`` under ``command`` and the displacement on the way,
        integrated in steps of at most ``substep_s``: over a late cycle's long ``dt`` one step would
        put the whole change on a straight line, where the drive's lag has it reach the command early."""
        n = max(1, math.ceil(dt / substep_s - 1e-9))
        if n == 1:  # every cycle at the nominal rate: no loop, no accumulator (the control loop's hot path)
            v_next = self.step(v, command, dt)
            return v_next, 0.5 * (v + v_next) * dt
        h = dt / n
        travelled = np.zeros_like(v)
        for _ in range(n):
            v_next = self.step(v, command, h)
            travelled += 0.5 * (v + v_next) * h
            v = v_next
        return v, travelled


@njit(cache=True, nogil=True)
def step_into(v, command, dt, accel, lag, out):
    """``DriveModel(lag, accel).step(v, command, dt)`` into ``out``."""
    a = 1.0 - math.exp(-dt / lag)
    for j in range(v.shape[0]):
        reach = accel[j] * dt
        d = a * (command[j] - v[j])
        if d < -reach:
            d = -reach
        if d > reach:
            d = reach
        out[j] = v[j] + d


@njit(cache=True, nogil=True)
def travel_into(v0, command, dt, accel, lag, v_out, travelled):
    """``DriveModel(lag, accel).travel(v0, command, dt)``: the velocities into ``v_out``, the
    displacement added to ``travelled``."""
    n = max(1, math.ceil(dt / SUBSTEP_S - 1e-9))
    if n == 1:
        step_into(v0, command, dt, accel, lag, v_out)
        for j in range(v0.shape[0]):
            travelled[j] += 0.5 * (v0[j] + v_out[j]) * dt
        return
    h = dt / n
    v = v0.copy()
    for _ in range(n):
        step_into(v, command, h, accel, lag, v_out)
        for j in range(v0.shape[0]):
            travelled[j] += 0.5 * (v[j] + v_out[j]) * h
            v[j] = v_out[j]
