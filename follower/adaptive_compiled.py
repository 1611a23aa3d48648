"""The adaptive sclera force law, compiled: ``follower.adaptive`` with its state in one array.

``CompiledAdaptive`` is ``follower.adaptive.AdaptiveScleraForce`` (kept as the reference the
tests compare it with) whose activations, activation times and signs, compliance estimates and
last step time live in one array, so that a cycle (both axes, or the norm) is one kernel call;
the kernel is the reference's arithmetic, operation for operation.
"""

from __future__ import annotations

import math

import numpy as np

from common.kernel_cache import njit
from follower.adaptive import MAX_STEP_S, AdaptiveOutput, AdaptiveScleraForce

# the state: activations (1.0 / 0.0), activation times, signs, compliances, the last step time (NaN: none yet)
ACTIVE, T_ON, SIGN, ALPHA, T_LAST = 0, 2, 4, 6, 8
SIZE = 9
# the configuration
ACT, TAU, KF, GAMMA, C_MIN, C_MAX, RELEASE, RELEASE_INTENT, MIN_ACTIVE, CHASE, CHASE_MARGIN, NORM = range(12)
# the output: activations, velocities, desired forces and their rates, compliances (x, y each)
OUT = 10


@njit(cache=True, nogil=True)
def _desired(t_since, sign, p):
    decay = math.exp(-t_since / p[TAU])
    return 0.5 * p[ACT] * sign * (decay + 1.0), -0.5 * p[ACT] * sign * decay / p[TAU]


@njit(cache=True, nogil=True)
def _releases(since, force, fd, intent, chase, p):
    if since < p[MIN_ACTIVE]:
        return False
    relaxed = force < p[RELEASE]
    leaving = intent < -p[RELEASE_INTENT] and force < p[ACT]
    below = not chase and force < fd - p[CHASE_MARGIN]
    return relaxed or leaving or below


@njit(cache=True, nogil=True)
def _law(alpha, force, fd, fd_dot, dt, p):
    error = force - fd
    alpha = alpha - p[GAMMA] * fd_dot * error * dt
    alpha = min(max(alpha, p[C_MIN]), p[C_MAX])
    return alpha, alpha * fd_dot - p[KF] * error


@njit(cache=True, nogil=True)
def adaptive_step(state, p, t, fx, fy, ix, iy, following, may_activate, out):
    """``AdaptiveScleraForce.step`` on ``state`` (layouts above); the output into ``out``."""
    last = state[T_LAST]
    dt = 0.0 if math.isnan(last) else min(max(t - last, 0.0), MAX_STEP_S)
    state[T_LAST] = t
    chase = p[CHASE] != 0.0 and following
    out[:] = 0.0
    if p[NORM] != 0.0:
        size = math.hypot(fx, fy)
        if size > 0.0:
            ux, uy = fx / size, fy / size
        else:
            ux, uy = 0.0, 0.0
        on = state[ACTIVE] != 0.0
        if on:
            fd, _ = _desired(t - state[T_ON], 1.0, p)
            if _releases(t - state[T_ON], size, fd, ux * ix + uy * iy, chase, p):
                on = False
        elif may_activate and size > p[ACT]:
            on = True
            state[T_ON] = t
        state[ACTIVE] = state[ACTIVE + 1] = 1.0 if on else 0.0
        if on:
            fd, fd_dot = _desired(t - state[T_ON], 1.0, p)
            alpha, v = _law(state[ALPHA], size, fd, fd_dot, dt, p)
            state[ALPHA] = state[ALPHA + 1] = alpha
            if not chase:
                v = min(v, 0.0)
            out[0] = out[1] = 1.0
            out[2], out[3], out[4], out[5], out[6], out[7] = v * ux, v * uy, fd * ux, fd * uy, fd_dot * ux, fd_dot * uy
        out[8], out[9] = state[ALPHA], state[ALPHA + 1]
        return
    for i in range(2):
        force = fx if i == 0 else fy
        intent = ix if i == 0 else iy
        if state[ACTIVE + i] != 0.0:
            sign = state[SIGN + i]
            fd, _ = _desired(t - state[T_ON + i], sign, p)
            if _releases(t - state[T_ON + i], sign * force, sign * fd, sign * intent, chase, p):
                state[ACTIVE + i] = 0.0
        elif may_activate and abs(force) > p[ACT]:
            state[ACTIVE + i] = 1.0
            state[T_ON + i] = t
            state[SIGN + i] = 1.0 if force > 0 else -1.0
        if state[ACTIVE + i] == 0.0:
            continue
        fd, fd_dot = _desired(t - state[T_ON + i], state[SIGN + i], p)
        alpha, v = _law(state[ALPHA + i], force, fd, fd_dot, dt, p)
        state[ALPHA + i] = alpha
        out[i] = 1.0
        out[2 + i] = v if chase else (0.0 if v * force > 0.0 else v)  # (relief_only)
        out[4 + i], out[6 + i] = fd, fd_dot
    out[8], out[9] = state[ALPHA], state[ALPHA + 1]


def _pair(index: int):
    """A per-axis list attribute of the reference (x, y), kept in the state array."""

    def get(self) -> list[float]:
        return self._state[index : index + 2].tolist()

    def set(self, value) -> None:
        self._state[index : index + 2] = value

    return property(get, set)


class CompiledAdaptive(AdaptiveScleraForce):
    """``AdaptiveScleraForce`` with its step compiled (see the module docstring)."""

    def __init__(self, cfg) -> None:
        self._state = np.zeros(SIZE)
        super().__init__(cfg)
        self._state[T_LAST] = math.nan
        self._params = np.array([
            cfg.activation_N, cfg.tau_s, cfg.force_gain_m_s_per_N, cfg.adaptation_gain, cfg.compliance_min_m_per_N,
            cfg.compliance_max_m_per_N, cfg.release_N, cfg.release_intent_m_s, cfg.min_active_s, float(cfg.chase),
            cfg.chase_margin_N, float(cfg.activation == "norm"),
        ], dtype=float)  # fmt: skip
        self._out = np.zeros(OUT)
        adaptive_step(self._state.copy(), self._params, 0.0, 0.0, 0.0, 0.0, 0.0, True, True, self._out)  # compiled now

    @property
    def active(self) -> list[bool]:
        s = self._state
        return [s[ACTIVE] != 0.0, s[ACTIVE + 1] != 0.0]

    @active.setter
    def active(self, value) -> None:
        self._state[ACTIVE : ACTIVE + 2] = [1.0 if v else 0.0 for v in value]

    compliance = _pair(ALPHA)
    _t_on = _pair(T_ON)
    _sign = _pair(SIGN)

    @property
    def _t_last(self) -> float | None:
        last = float(self._state[T_LAST])
        return None if math.isnan(last) else last

    @_t_last.setter
    def _t_last(self, value) -> None:
        self._state[T_LAST] = math.nan if value is None else value

    def step(self, t, fs_body, intent_body_xy, following: bool = True, may_activate: bool = True) -> AdaptiveOutput:
        fx, fy = fs_body.tolist()
        ix, iy = intent_body_xy
        out = self._out
        adaptive_step(self._state, self._params, float(t), fx, fy, float(ix), float(iy), bool(following),
                      bool(may_activate), out)  # fmt: skip
        return self.output()

    def output(self) -> AdaptiveOutput:
        """The last step's output (``step``'s return value), from the kernel's output array."""
        a0, a1, v0, v1, f0, f1, d0, d1, c0, c1 = self._out.tolist()
        return AdaptiveOutput((a0 != 0.0, a1 != 0.0), (v0, v1), (f0, f1), (d0, d1), (c0, c1))
