"""Scripted operators for tests and the in-process simulation (the surgeon model is richer).

``ScriptedLeader`` emits ``servo_cr`` samples as a leader would, for a cumulative tip
displacement given as a function of time; ``constant_push`` is a hand holding a constant
wrench on the handle.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

from common.messages import ServoCr

Path = Callable[[float], np.ndarray]  # t (s, since engage) -> cumulative displacement (3,) m in {S}


class ScriptedLeader:
    """A leader whose operator engages at ``engage_at`` and moves the tip along ``path``."""

    def __init__(
        self,
        path: Path,
        engage_at: float = 0.0,
        release_at: float = np.inf,
        leader_id: str = "scripted",
        rotation: Callable[[float], np.ndarray] | None = None,
        epoch: int = 1,
    ) -> None:
        self.path = path
        self.rotation = rotation or (lambda t: np.zeros(3))
        self.engage_at = engage_at
        self.release_at = release_at
        self.leader_id = leader_id
        self.epoch = epoch
        self.seq = 0
        self._prev_p = np.zeros(3)
        self._prev_r = np.zeros(3)

    def sample(self, t: float) -> ServoCr | None:
        """The sample the leader sends at time ``t`` (s), or None before the operator engages."""
        if t < self.engage_at:
            return None
        tau = min(t, self.release_at) - self.engage_at
        cp = np.asarray(self.path(tau), dtype=float)
        cr = np.asarray(self.rotation(tau), dtype=float)
        dp = cp - self._prev_p
        dr = pin.log3(pin.exp3(cr) @ pin.exp3(self._prev_r).T)
        self._prev_p, self._prev_r = cp, cr
        self.seq += 1
        return ServoCr(
            leader=self.leader_id,
            epoch=self.epoch,
            seq=self.seq,
            t=int(round(t * 1e9)),
            t0=int(round(self.engage_at * 1e9)),
            engaged=t < self.release_at,
            scale=1.0,
            dp=tuple(dp),
            dr=tuple(dr),
            cp=tuple(cp),
            cr=tuple(cr),
        )


def constant_push(wrench_body: np.ndarray, start: float = 0.0, stop: float = np.inf):
    """A hand that pushes the handle with a constant wrench (at and in {B}) between two times."""
    wrench = np.asarray(wrench_body, dtype=float)

    def hand(t: float, world) -> np.ndarray:
        return wrench if start <= t < stop else np.zeros(6)

    return hand


SWEEP_AMPLITUDE_M = 0.003  # the scripted operator's lateral sweep: +-3 mm ...
SWEEP_SPEED_M_S = 0.002  # ... at 2 mm/s of the tip


def triangle_sweep(t: float, amplitude_m: float = SWEEP_AMPLITUDE_M, speed_m_s: float = SWEEP_SPEED_M_S) -> float:
    """0 -> +A -> 0 -> -A -> 0 ... (m) at ``speed_m_s``: the scripted operator's lateral sweep."""
    period = 4.0 * amplitude_m / speed_m_s
    phase = (t % period) / period
    return amplitude_m * (4 * phase if phase < 0.25 else 2 - 4 * phase if phase < 0.75 else 4 * phase - 4)
