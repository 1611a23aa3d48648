"""Readings that backends and devices deliver to the cores (the data of their interfaces).

The follower's backend protocols and checks are in ``follower.interfaces``, the leader's
device protocol in ``leader.device``; the simulated world (``sim``) produces these types.
Times ``t`` are the reading's sample time on the consuming node's monotonic clock (s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True, slots=True)
class JointReading:
    t: float  # s
    q: np.ndarray  # (5,) m, m, m, rad, rad
    q_dot: np.ndarray  # (5,) m/s and rad/s


@dataclass(frozen=True, slots=True)
class FbgReading:
    t: float  # s
    fs_body: np.ndarray  # (2,) N, sclera force x, y in {B}: the force the tool applies to the sclera
    ftip: float  # N, tip force magnitude
    depth: float  # m, insertion depth (shaft length inside the eye)


@dataclass(frozen=True, slots=True)
class WrenchReading:
    t: float  # s
    wrench_body: np.ndarray  # (6,) force (N) and torque (Nm) on the handle, at and in {B}


class DeviceSample(NamedTuple):
    """One reading of the stylus, in the device's own frame."""

    t: float  # s, leader monotonic clock
    p_device: np.ndarray  # (3,) m, stylus tip position
    R_device: np.ndarray  # 3x3, stylus orientation
    engage: bool  # operator-present button (Omni button 1): held = engaged
    clutch: bool  # clutch button (Omni button 2): held = the device moves freely
