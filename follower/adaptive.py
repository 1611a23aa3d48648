"""Adaptive sclera force control (paper eq. 9-12), per body axis x and y, or on the norm.

Sign convention: ``F_s`` is the force the tool applies to the sclera, so body motion along
+x raises ``F_sx``; ``alpha`` is the estimated tissue compliance (m/N).

The paper prints ``f_di = T_s sign(F_si)/2 (e^(t - t_i) + 1)``, which grows without bound;
its text says the force is brought down along an exponential. We use the decaying form
``f_di = T_s sign(F_si)/2 (exp(-(t - t_i)/tau) + 1)``, which goes from T_s to T_s/2. Then

    V_i = alpha_i f_di_dot - K_fi (F_si - f_di),    alpha_i_dot = -Gamma_i f_di_dot (F_si - f_di)

with ``alpha`` projected onto [alpha_min, alpha_max] so the estimate stays physical, and
integrated with the time measured between steps (a stalled loop integrates the stall).

Relief only relieves. The paper's law tracks f_d both ways: when the force falls below f_d
it moves the shaft back into the sclera. Here, outside ``following`` (hold, or a relief
carried over a mode change) the command is clamped so that it never points into the
tissue (``V_i F_si <= 0``). In ``following`` the paper's law runs when ``chase`` is true;
when it is false (the default) the command is clamped the same way and a component whose
force falls below f_d (by ``chase_margin_N``, after ``min_active_s``) is released to the
user instead of being chased.

``activation = "axis"`` (the paper's): each component activates when |F_si| > T_s.
``activation = "norm"``: both activate together when |F_s| > T_s, and the law regulates
|F_s| along the force's direction u = F_s / |F_s| (the lateral command is V_n u).

Release (hysteresis) when |F| < release_N, or when the user's own motion points away from
the sclera while |F| < T_s, in both cases only after ``min_active_s``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from common.config import AdaptiveConfig

MAX_STEP_S = 0.1  # a gap between steps longer than this is integrated as this long


class AdaptiveOutput(NamedTuple):
    """One cycle of the adaptive controller, for both axes (x, y of {B})."""

    active: tuple[bool, bool]
    velocity_body_xy: tuple[float, float]  # m/s, lateral velocity of the shaft at the sclera, where active
    f_des: tuple[float, float]  # N, desired sclera force (0 where inactive); in "norm", f_d u
    f_des_dot: tuple[float, float]  # N/s
    compliance: tuple[float, float]  # m/N, current estimate alpha


def desired_force(t_since: float, sign: float, cfg: AdaptiveConfig) -> tuple[float, float]:
    """(f_d, f_d_dot) at ``t_since`` seconds after activation: T_s -> T_s/2, decaying."""
    decay = math.exp(-t_since / cfg.tau_s)
    f_des = 0.5 * cfg.activation_N * sign * (decay + 1.0)
    f_des_dot = -0.5 * cfg.activation_N * sign * decay / cfg.tau_s
    return f_des, f_des_dot


def relief_only(velocity: float, force: float) -> float:
    """``velocity`` if it does not raise |force| (velocity * force <= 0), else 0."""
    return 0.0 if velocity * force > 0.0 else velocity


class AdaptiveScleraForce:
    """The controller's state: activation per axis and the compliance estimates."""

    def __init__(self, cfg: AdaptiveConfig) -> None:
        self.cfg = cfg
        self.compliance = [cfg.compliance_initial_m_per_N] * 2
        self.active = [False, False]
        self._t_on = [0.0, 0.0]
        self._sign = [0.0, 0.0]
        self._t_last: float | None = None

    def deactivate(self) -> None:
        """Forget activations (a change to a non-adaptive mode, a fault); the compliance estimate is kept."""
        self.active = [False, False]

    @property
    def relieving(self) -> bool:
        return self.active[0] or self.active[1]

    def _dt(self, t: float) -> float:
        """Seconds since the previous step (0 on the first), measured, bounded by ``MAX_STEP_S``."""
        dt = 0.0 if self._t_last is None else min(max(t - self._t_last, 0.0), MAX_STEP_S)
        self._t_last = t
        return dt

    def step(
        self,
        t: float,
        fs_body: np.ndarray,
        intent_body_xy: tuple[float, float],
        following: bool = True,
        may_activate: bool = True,
    ) -> AdaptiveOutput:
        """Advance one cycle at time ``t`` (s) with the measured sclera force (N, x and y of {B})
        and the user's own lateral velocity of the shaft at the sclera (m/s).

        ``following``: the operator is engaged (outside it the law only relieves, whatever
        ``chase`` says); ``may_activate``: a component may switch on (False continues only a
        relief under way, e.g. carried over a mode change)."""
        dt = self._dt(t)
        if self.cfg.activation == "norm":
            return self._step_norm(t, dt, fs_body, intent_body_xy, following, may_activate)
        cfg = self.cfg
        chase = cfg.chase and following
        velocity = [0.0, 0.0]
        f_des = [0.0, 0.0]
        f_des_dot = [0.0, 0.0]
        forces = fs_body.tolist()
        for i in (0, 1):
            force = forces[i]
            if self.active[i]:
                sign = self._sign[i]
                fd, _ = desired_force(t - self._t_on[i], sign, cfg)
                if self._releases(t - self._t_on[i], sign * force, sign * fd, sign * intent_body_xy[i], chase):
                    self.active[i] = False
            elif may_activate and abs(force) > cfg.activation_N:
                self.active[i] = True
                self._t_on[i] = t
                self._sign[i] = 1.0 if force > 0 else -1.0
            if not self.active[i]:
                continue
            fd, fd_dot = desired_force(t - self._t_on[i], self._sign[i], cfg)
            self.compliance[i], v = self._law(self.compliance[i], force, fd, fd_dot, dt)
            velocity[i] = v if chase else relief_only(v, force)
            f_des[i] = fd
            f_des_dot[i] = fd_dot
        return AdaptiveOutput(
            active=(self.active[0], self.active[1]),
            velocity_body_xy=(velocity[0], velocity[1]),
            f_des=(f_des[0], f_des[1]),
            f_des_dot=(f_des_dot[0], f_des_dot[1]),
            compliance=(self.compliance[0], self.compliance[1]),
        )

    def _releases(self, since: float, force: float, fd: float, intent: float, chase: bool) -> bool:
        """Whether an active component (or the norm) releases; all values signed along its sign."""
        cfg = self.cfg
        if since < cfg.min_active_s:
            return False
        relaxed = force < cfg.release_N
        leaving = intent < -cfg.release_intent_m_s and force < cfg.activation_N
        below = not chase and force < fd - cfg.chase_margin_N
        return relaxed or leaving or below

    def _law(self, alpha: float, force: float, fd: float, fd_dot: float, dt: float) -> tuple[float, float]:
        """(new alpha, V): one step of eq. 11-12 on one signed component."""
        cfg = self.cfg
        error = force - fd
        alpha = alpha - cfg.adaptation_gain * fd_dot * error * dt
        alpha = min(max(alpha, cfg.compliance_min_m_per_N), cfg.compliance_max_m_per_N)
        return alpha, alpha * fd_dot - cfg.force_gain_m_s_per_N * error

    def _step_norm(
        self, t: float, dt: float, fs_body: np.ndarray, intent: tuple[float, float], following: bool, may: bool
    ) -> AdaptiveOutput:
        """``activation = "norm"``: one law on |F_s| along u = F_s / |F_s|, both components together."""
        cfg = self.cfg
        chase = cfg.chase and following
        fx, fy = fs_body.tolist()
        size = math.hypot(fx, fy)
        ux, uy = (fx / size, fy / size) if size > 0.0 else (0.0, 0.0)
        on = self.active[0]
        if on:
            fd, _ = desired_force(t - self._t_on[0], 1.0, cfg)
            if self._releases(t - self._t_on[0], size, fd, ux * intent[0] + uy * intent[1], chase):
                on = False
        elif may and size > cfg.activation_N:
            on = True
            self._t_on[0] = t
        self.active = [on, on]
        zero = (0.0, 0.0)
        if not on:
            return AdaptiveOutput((False, False), zero, zero, zero, (self.compliance[0], self.compliance[1]))
        fd, fd_dot = desired_force(t - self._t_on[0], 1.0, cfg)
        alpha, v = self._law(self.compliance[0], size, fd, fd_dot, dt)
        self.compliance = [alpha, alpha]
        if not chase:
            v = min(v, 0.0)
        return AdaptiveOutput(
            active=(True, True),
            velocity_body_xy=(v * ux, v * uy),
            f_des=(fd * ux, fd * uy),
            f_des_dot=(fd_dot * ux, fd_dot * uy),
            compliance=(alpha, alpha),
        )
