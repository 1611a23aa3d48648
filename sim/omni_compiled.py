"""The simulated Omni and its surgeon's hand, compiled: the hand's motion, the tremor and the stylus reading.

``CompiledOmniOperator`` and ``CompiledSimOmni`` are ``sim.omni.OmniOperator`` and ``SimOmni``
(kept as the references the tests compare them with) whose per-millisecond arithmetic is in
numba kernels: the hand's velocity and turn (``_move``), the roll of the fingers, the tremor,
the give of the hand under the rendered force, the workspace clamp and the encoder's
resolution. What the surgeon sees, decides and plans (engage, clutch, re-centring, the vessels)
is the reference's own code.
"""

from __future__ import annotations

import math

import numpy as np

from common.kernel_cache import njit
from common.readings import DeviceSample
from common.so3_kernel import exp3, mul3
from sim.omni import OmniOperator, SimOmni


@njit(cache=True, nogil=True)
def tremor_at(freq, phase, amplitude, t, out):
    """``Tremor.at``: amplitude times the sum of each row's sinusoids, summed in numpy's order for a
    row of 8 to 15 (pairwise over the first eight, then the rest one by one)."""
    n = freq.shape[1]
    for k in range(3):
        s = np.empty(n)
        for j in range(n):
            s[j] = math.sin(freq[k, j] * t + phase[k, j])
        if 8 <= n < 16:
            total = ((s[0] + s[1]) + (s[2] + s[3])) + ((s[4] + s[5]) + (s[6] + s[7]))
            for j in range(8, n):
                total += s[j]
        else:
            total = 0.0
            for j in range(n):
                total += s[j]
        out[k] = amplitude * total


@njit(cache=True, nogil=True)
def hand_move(R_reg, v_tip, w, scale, yield_gain, felt, speed_max, dt, rotation_scale, p_hand, R_hand):
    """``OmniOperator._move``'s motion: the hand's velocity (registered, unscaled, yielding to the
    rendered force, at most ``speed_max``) and turn, into p_hand and R_hand."""
    v = np.empty(3)
    for i in range(3):
        v[i] = (R_reg[0, i] * v_tip[0] + R_reg[1, i] * v_tip[1] + R_reg[2, i] * v_tip[2]) / scale
        v[i] += yield_gain * felt[i]
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if speed > speed_max:
        for i in range(3):
            v[i] *= speed_max / speed
    for i in range(3):
        p_hand[i] += v[i] * dt
    if w[0] != 0.0 or w[1] != 0.0 or w[2] != 0.0 or not (w[0] == w[0] and w[1] == w[1] and w[2] == w[2]):
        turn = np.empty(3)
        for i in range(3):
            turn[i] = (R_reg[0, i] * w[0] + R_reg[1, i] * w[1] + R_reg[2, i] * w[2]) / rotation_scale * dt
        _turn(turn, R_hand)


@njit(cache=True, nogil=True)
def _turn(v, R_hand):
    """R_hand = exp3(v) R_hand"""
    E, out = np.empty((3, 3)), np.empty((3, 3))
    exp3(v, E)
    mul3(E, R_hand, out)
    R_hand[:, :] = out


@njit(cache=True, nogil=True)
def hand_roll(R_reg, rot, delta, rotation_scale, R_hand):
    """The fingers' roll by ``delta`` about the instrument's axis as seen (z of exp3(rot)), device frame."""
    E = np.empty((3, 3))
    exp3(rot, E)
    v = np.empty(3)
    for i in range(3):
        v[i] = (R_reg[0, i] * E[0, 2] + R_reg[1, i] * E[1, 2] + R_reg[2, i] * E[2, 2]) * delta / rotation_scale
    _turn(v, R_hand)


@njit(cache=True, nogil=True)
def stylus(p_hand, tremor, felt, hand_stiffness, give, half, resolution, out):
    """The stylus position read: where the hand holds it, plus tremor (plus the hand's give under the
    rendered force with ``give``), within the workspace, to the encoders' resolution."""
    for i in range(3):
        p = p_hand[i] + tremor[i]
        if give:
            p = p + felt[i] / hand_stiffness
        p = min(max(p, -half[i]), half[i])
        out[i] = np.rint(p / resolution) * resolution


class CompiledOmniOperator(OmniOperator):
    """``OmniOperator`` with its hand's arithmetic compiled (see the module docstring)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._R_reg = np.ascontiguousarray(self.R_reg, dtype=float)
        self._v, self._w, self._rot = np.zeros(3), np.zeros(3), np.zeros(3)
        self._tremor = np.zeros(3)
        self._felt = np.zeros(3)
        self._freq = np.ascontiguousarray(self.tremor.freq, dtype=float)
        self._phase = np.ascontiguousarray(self.tremor.phase, dtype=float)
        scratch = np.eye(3)  # compiled (or loaded from numba's cache) now, on scratch arrays
        hand_move(self._R_reg, self._v, self._w, 1.0, 0.0, self._felt, 1.0, 0.0, 1.0, np.zeros(3), scratch)
        hand_roll(self._R_reg, self._rot, 0.0, 1.0, scratch)
        tremor_at(self._freq, self._phase, 0.0, 0.0, np.zeros(3))

    def feel(self, force_device: np.ndarray) -> None:
        super().feel(force_device)
        self._felt[:] = self.felt

    def _move(self, view, dt: float, t: float) -> None:
        v_tip, w = self.steer(view, t)
        self._v[:], self._w[:] = v_tip, w
        cfg = self.cfg
        hand_move(self._R_reg, self._v, self._w, max(self.scale(), 1e-3), float(cfg.haptic_yield_m_per_N_s),
                  self._felt, float(cfg.hand_speed_max_m_s), float(dt), float(self.rotation_scale), self.p_hand,
                  self.R_hand)  # fmt: skip
        phase = 2 * math.pi * t / cfg.roll_period_s + self._roll_phase
        roll = math.radians(cfg.roll_amplitude_deg) * math.sin(phase)
        if view.rot is None:  # a refused joint reading this cycle: the axis is unknown, roll on later
            return
        if self._roll is not None and roll != self._roll:
            self._rot[:] = view.rot
            hand_roll(self._R_reg, self._rot, roll - self._roll, float(self.rotation_scale), self.R_hand)
        self._roll = roll

    def _tremor_now(self, t: float) -> np.ndarray:
        """The tremor now (its own buffer: read at once)."""
        tremor_at(self._freq, self._phase, float(self.tremor.amplitude), float(t), self._tremor)
        return self._tremor


class CompiledSimOmni(SimOmni):
    """``SimOmni`` reading its ``CompiledOmniOperator``'s stylus in one kernel call."""

    def __init__(self, config, operator: CompiledOmniOperator, history: int = 10000) -> None:
        super().__init__(config, operator, history)
        self._half = np.ascontiguousarray(self.half, dtype=float)
        stylus(operator.p_hand, operator._tremor, operator._felt, 1.0, False, self._half, float(self.resolution),
               np.zeros(3))  # fmt: skip

    def read(self, t: float) -> DeviceSample:
        self._t = t
        operator = self.operator
        operator.update(t)
        tremor = operator._tremor_now(t)
        give = operator.cfg.task != "line"  # the scripted "line" hand holds the stylus rigidly
        p = np.empty(3)
        stylus(operator.p_hand, tremor, operator._felt, float(operator.cfg.hand_stiffness_N_m), give, self._half,
               float(self.resolution), p)  # fmt: skip
        return DeviceSample(t=t, p_device=p, R_device=operator.R_hand.copy(), engage=operator.engage,
                            clutch=operator.clutch)  # fmt: skip
