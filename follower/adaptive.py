"""Adaptive sclera force control (paper eq. 9-12), per body axis x and y.

Sign convention: ``F_s`` is the force the tool applies to the sclera, so body motion along
+x raises ``F_sx``; ``alpha`` is the estimated tissue compliance (m/N).

The paper prints ``f_di = T_s sign(F_si)/2 (e^(t - t_i) + 1)``, which grows without bound;
its text says the force is brought down along an exponential. We use the decaying form
``f_di = T_s sign(F_si)/2 (exp(-(t - t_i)/tau) + 1)``, which goes from T_s to T_s/2. Then

    V_i = alpha_i f_di_dot - K_fi (F_si - f_di),    alpha_i_dot = -Gamma_i f_di_dot (F_si - f_di)

with ``alpha`` projected onto [alpha_min, alpha_max] so the estimate stays physical.
Activation when |F_si| > T_s; release (hysteresis) when |F_si| < release_N, or when the
user's own motion on that axis points away from the sclera while |F_si| < T_s, in both
cases only after ``min_active_s``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from common.config import AdaptiveConfig


class AdaptiveOutput(NamedTuple):
    """One cycle of the adaptive controller, for both axes (x, y of {B})."""

    active: tuple[bool, bool]
    velocity_body_xy: tuple[float, float]  # m/s, lateral velocity of the shaft at the sclera, where active
    f_des: tuple[float, float]  # N, desired sclera force (0 where inactive)
    f_des_dot: tuple[float, float]  # N/s
    compliance: tuple[float, float]  # m/N, current estimate alpha


def desired_force(t_since: float, sign: float, cfg: AdaptiveConfig) -> tuple[float, float]:
    """(f_d, f_d_dot) at ``t_since`` seconds after activation: T_s -> T_s/2, decaying."""
    decay = math.exp(-t_since / cfg.tau_s)
    f_des = 0.5 * cfg.activation_N * sign * (decay + 1.0)
    f_des_dot = -0.5 * cfg.activation_N * sign * decay / cfg.tau_s
    return f_des, f_des_dot


class AdaptiveScleraForce:
    """The controller's state: activation per axis and the compliance estimates."""

    def __init__(self, cfg: AdaptiveConfig) -> None:
        self.cfg = cfg
        self.compliance = [cfg.compliance_initial_m_per_N] * 2
        self.active = [False, False]
        self._t_on = [0.0, 0.0]
        self._sign = [0.0, 0.0]

    def deactivate(self) -> None:
        """Forget activations (mode change); the compliance estimate is kept."""
        self.active = [False, False]

    def step(self, t: float, dt: float, fs_body: np.ndarray, intent_body_xy: tuple[float, float]) -> AdaptiveOutput:
        """Advance one cycle with the measured sclera force (N, x and y of {B}) and the user's
        own lateral velocity of the shaft at the sclera (m/s)."""
        cfg = self.cfg
        velocity = [0.0, 0.0]
        f_des = [0.0, 0.0]
        f_des_dot = [0.0, 0.0]
        forces = fs_body.tolist()
        for i in (0, 1):
            force = forces[i]
            if self.active[i]:
                sign = self._sign[i]
                settled = t - self._t_on[i] >= cfg.min_active_s
                relaxed = abs(force) < cfg.release_N
                leaving = sign * intent_body_xy[i] < -cfg.release_intent_m_s and abs(force) < cfg.activation_N
                if settled and (relaxed or leaving):
                    self.active[i] = False
            elif abs(force) > cfg.activation_N:
                self.active[i] = True
                self._t_on[i] = t
                self._sign[i] = 1.0 if force > 0 else -1.0
            if not self.active[i]:
                continue
            fd, fd_dot = desired_force(t - self._t_on[i], self._sign[i], cfg)
            error = force - fd
            alpha = self.compliance[i] - cfg.adaptation_gain * fd_dot * error * dt
            alpha = min(max(alpha, cfg.compliance_min_m_per_N), cfg.compliance_max_m_per_N)
            self.compliance[i] = alpha
            velocity[i] = alpha * fd_dot - cfg.force_gain_m_s_per_N * error
            f_des[i] = fd
            f_des_dot[i] = fd_dot
        return AdaptiveOutput(
            active=(self.active[0], self.active[1]),
            velocity_body_xy=(velocity[0], velocity[1]),
            f_des=(f_des[0], f_des[1]),
            f_des_dot=(f_des_dot[0], f_des_dot[1]),
            compliance=(self.compliance[0], self.compliance[1]),
        )
