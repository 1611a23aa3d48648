"""Cooperative control: admittance V^b = K F_h^b (paper eq. 6), with noise filtering.

The handle wrench is low-pass filtered (first order) and passed through a soft deadband
on the norm of the force and of the torque (``deadband``), so sensor noise at rest gives no
motion, the response is continuous above it, and a small push moves along its own direction
(a deadband per component would bend it towards the larger component).
"""

from __future__ import annotations

import math

import numpy as np

from common.config import AdmittanceConfig
from common.vec import norm


def soft_deadband(x: np.ndarray, width: float) -> np.ndarray:
    """x max(|x| - width, 0) / |x| on the Euclidean norm: zero inside the band, continuous
    outside, and along x's own direction."""
    size = norm(x)
    return x * ((size - width) / size) if size > width else np.zeros_like(x)


class Admittance:
    """Filtered wrench -> desired body twist of {B}."""

    def __init__(self, cfg: AdmittanceConfig, dt: float) -> None:
        self.gain = np.array([cfg.gain_linear_m_s_per_N] * 3 + [cfg.gain_angular_rad_s_per_Nm] * 3)
        self.deadband_force_N = cfg.deadband_force_N
        self.deadband_torque_Nm = cfg.deadband_torque_Nm
        self._blend = 1.0 - math.exp(-2.0 * math.pi * cfg.filter_hz * dt)
        self.filtered = np.zeros(6)  # N and Nm, at and in {B}

    def update(self, wrench_body: np.ndarray) -> np.ndarray:
        """Feed one wrench sample into the filter (every cycle, so it is current at engage)."""
        self.filtered += self._blend * (wrench_body - self.filtered)
        return self.filtered

    def twist(self) -> np.ndarray:
        """V^b = K deadband(F_filtered): (v m/s, w rad/s) in {B}."""
        force = soft_deadband(self.filtered[:3], self.deadband_force_N)
        torque = soft_deadband(self.filtered[3:], self.deadband_torque_Nm)
        return self.gain * np.concatenate([force, torque])
