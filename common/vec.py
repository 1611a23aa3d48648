"""Tiny small-vector helpers for the 1 kHz loop.

Written here on purpose: ``numpy.cross`` and ``numpy.linalg.norm`` handle arbitrary shapes
and axes and cost about 10 us and 2 us on a 3-vector, several times the whole kinematics
(measured with ``sher-teleop bench cycle``); these do the same in well under 1 us. Likewise a
numpy reduction (``any``, ``all``, ``max``) on a 5-vector costs 2-4 us, most of it numpy's
Python-level dispatch: the reductions below go through ``tolist`` instead.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for two 3-vectors."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def norm(v: np.ndarray) -> float:
    """Euclidean norm of a 1-D array."""
    return math.sqrt(float(v @ v))


def all_finite(v: np.ndarray) -> bool:
    """Every element finite: ``np.isfinite(v).all()`` for a small array, without numpy's reduction
    machinery (about 2 us on 5 values, against under half a microsecond here)."""
    return all(map(math.isfinite, v.ravel().tolist()))


def any_nonzero(v: np.ndarray) -> bool:
    """``v.any()`` for a small array (a NaN counts as nonzero, as there), at a tenth of its cost."""
    return any(v.ravel().tolist())


def rpy_matrix(rpy_deg: tuple[float, float, float]) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees."""
    r, p, y = (math.radians(a) for a in rpy_deg)
    return pin.rpy.rpyToMatrix(r, p, y)
