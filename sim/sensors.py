"""Simulated sensors: the FBG force-sensing tool and the ATI Nano17 at the handle.

Both read the true contact (``sim.eye.Contact``; the handle sensor through
``tissue_wrench_body``, the tool's reactions as a wrench) and add white Gaussian noise from
a seeded generator. The FBG's sclera channels also drift (a bias that wanders slowly, from
zero at the start: the tool is tared before insertion) and each reading reaches the
controller ``latency_s`` after it was taken, stamped with the time it was taken.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from common.config import SimFbgConfig, SimHandleConfig
from common.readings import FbgReading, WrenchReading
from common.vec import cross3, norm
from sim.eye import Contact


class FbgTool:
    """Sclera force x/y in {B}, tip force and insertion depth, with about 0.5 mN RMS noise."""

    def __init__(self, cfg: SimFbgConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.bias = np.zeros(2)  # N, the sclera channels' drift now
        self._t_bias: float | None = None
        self._taken: deque[tuple[float, np.ndarray, float, float]] = deque()  # (t, fs x/y, |f_tip|, depth)

    def measure(self, t: float, contact: Contact, R_spatial_body: np.ndarray) -> FbgReading:
        """The reading the controller has at time ``t``: the newest taken at least ``latency_s`` ago."""
        cfg = self.cfg
        fs_body = (R_spatial_body.T @ contact.fs_spatial)[:2]
        self._taken.append((t, fs_body, float(norm(contact.ftip_spatial)), contact.depth))
        while len(self._taken) > 1 and self._taken[1][0] <= t - cfg.latency_s + 1e-12:
            self._taken.popleft()
        t_taken, fs, ftip, depth = self._taken[0]
        self._drift(t_taken)
        noise = self.rng.standard_normal(4)
        return FbgReading(
            t=t_taken,
            fs_body=fs + self.bias + cfg.force_noise_N * noise[:2],
            ftip=float(ftip + cfg.tip_force_noise_N * noise[2]),
            depth=float(depth + cfg.depth_noise_m * noise[3]),
        )

    def _drift(self, t: float) -> None:
        """Advance the bias (Ornstein-Uhlenbeck, exact steps) to time ``t``."""
        cfg = self.cfg
        if self._t_bias is None or cfg.bias_drift_N == 0.0:
            self._t_bias = t
            return
        dt = t - self._t_bias
        if dt <= 0.0:
            return
        self._t_bias = t
        keep = math.exp(-dt / cfg.bias_time_constant_s)
        self.bias = self.bias * keep + cfg.bias_drift_N * math.sqrt(1.0 - keep * keep) * self.rng.standard_normal(2)


def tissue_wrench_body(
    contact: Contact, R_spatial_body: np.ndarray, p_spatial_body: np.ndarray, p_spatial_tip: np.ndarray
) -> np.ndarray:
    """The eye's reactions on the tool (sclera at the trocar, retina at the tip) as a wrench at and in {B}."""
    at_trocar = contact.fs_spatial + contact.f_axial_spatial
    force = -at_trocar - contact.ftip_spatial
    torque = cross3(contact.sclera_point - p_spatial_body, -at_trocar) + cross3(
        p_spatial_tip - p_spatial_body, -contact.ftip_spatial
    )
    return np.concatenate([R_spatial_body.T @ force, R_spatial_body.T @ torque])


class HandleSensor:
    """6-axis wrench on the handle at {B}: the hand's wrench plus the tool's reactions.

    The sensor sits between the robot and the handle, so it also feels what the eye does
    to the tool: the reaction of the sclera at the trocar and of the retina at the tip.
    """

    def __init__(self, cfg: SimHandleConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng

    def measure(self, t: float, tissue_wrench_body: np.ndarray, hand_wrench_body: np.ndarray) -> WrenchReading:
        """The reading for the tool's reactions (``tissue_wrench_body``) and the hand's wrench, both at and in {B}."""
        wrench = tissue_wrench_body + hand_wrench_body
        noise = self.rng.standard_normal(6)
        wrench[:3] += self.cfg.force_noise_N * noise[:3]
        wrench[3:] += self.cfg.torque_noise_Nm * noise[3:]
        return WrenchReading(t=t, wrench_body=wrench)
