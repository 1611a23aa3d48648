"""What the follower's backends (simulated or real) deliver and accept.

Readings are frozen dataclasses stamped with the follower's monotonic time ``t`` (s) at
which they were sampled. ``check_*`` validate them before they reach the control law.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from common.errors import InvalidInput
from common.kinematics import JointLimits
from common.readings import FbgReading, JointReading, WrenchReading

__all__ = ["FbgReading", "JointReading", "WrenchReading", "ReadingChecks", "RobotBackend", "FbgBackend"]

FBG_FORCE_RANGE_N = 5.0  # beyond any sclera or tip force the tool can take
FBG_DEPTH_RANGE_M = 0.1
WRENCH_FORCE_RANGE_N = 20.0  # ATI Nano17 SI-12-0.12 saturates at 12 N (17 N in z)
WRENCH_TORQUE_RANGE_NM = 0.2  # saturates at 0.12 Nm
JOINT_READING_MARGIN = np.array([0.005, 0.005, 0.005, 0.09, 0.09])  # beyond the hard stops = broken


class RobotBackend(Protocol):
    command_timeout_s: float  # the drive's own: no new command for this long and it ramps to zero

    def read_joints(self) -> JointReading: ...

    def command_joint_velocity(self, q_dot: np.ndarray) -> np.ndarray:
        """Send a joint velocity command; returns what the backend actually applied."""
        ...

    # optional: ``power(on: bool)``: drive amplifiers on or off (off in fault; must also be
    # callable from the follower's loop guard thread, as must ``command_joint_velocity``)


class FbgBackend(Protocol):
    def read_fbg(self) -> FbgReading: ...


class HandleSensorBackend(Protocol):
    def read_wrench(self) -> WrenchReading: ...


def float_array(value: object, n: int) -> bool:
    """A numpy array of shape (n,) of float32 or float64 in the machine's byte order: what a reading's
    vectors must be. Other floats are refused (found by review): float16 holds 3 digits, a long double
    is not what the checks compare (a frozen one never looked frozen), and Pinocchio misreads
    another byte order."""
    return (isinstance(value, np.ndarray) and value.shape == (n,) and value.dtype.kind == "f"
            and value.dtype.itemsize in (4, 8) and value.dtype.isnative)  # fmt: skip


def _vector_ok(value: object, n: int, low: tuple[float, ...], high: tuple[float, ...]) -> bool:
    """Fast path: ``float_array`` with every element in [low, high] (NaN fails).

    A plain loop over ``tolist()``: for 2-6 elements it is several times faster than the
    equivalent numpy expression, and this runs on every reading of every cycle.
    """
    if not float_array(value, n):
        return False
    for x, lo, hi in zip(value.tolist(), low, high):
        if not lo <= x <= hi:
            return False
    return True


def _vector_problem(name: str, value: object, n: int, low, high) -> str:
    """Slow path: the sentence that says what is wrong with ``value``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return f"'{name}' must be {n} numbers, got {value!r:.60}."
    if not float_array(value, n):
        return f"'{name}' must be a float32 or float64 array of {n} numbers (native byte order), got {value!r:.60}."
    if not np.isfinite(arr).all():
        return f"'{name}' holds a non-finite value: {arr}."
    return f"'{name}' = {arr} is outside its physical range [{low}, {high}]."


def _check_vector(kind: str, name: str, value: object, n: int, low, high) -> None:
    if not _vector_ok(value, n, low, high):
        raise InvalidInput(kind, _vector_problem(name, value, n, low, high))


def _check_scalar(kind: str, name: str, value: object, bound: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InvalidInput(kind, f"'{name}' = {value!r:.40} is not a finite number.")
    if abs(value) > bound:
        raise InvalidInput(kind, f"'{name}' = {value} is beyond the range +-{bound}.")


class ReadingChecks:
    """Validation of sensor readings against the robot's limits and the sensors' ranges.

    Each method raises ``InvalidInput`` (kind ``joints``, ``fbg`` or ``handle``) with the
    reason, or returns None. The bounds are computed once; the checks run every cycle.
    """

    def __init__(self, limits: JointLimits) -> None:
        self.q_low = tuple((limits.lower - JOINT_READING_MARGIN).tolist())  # beyond the hard stops = broken
        self.q_high = tuple((limits.upper + JOINT_READING_MARGIN).tolist())
        self.q_dot_high = tuple((3.0 * limits.velocity).tolist())
        self.q_dot_low = tuple(-x for x in self.q_dot_high)
        self.fs_high = (FBG_FORCE_RANGE_N,) * 2
        self.fs_low = (-FBG_FORCE_RANGE_N,) * 2
        self.wrench_high = (WRENCH_FORCE_RANGE_N,) * 3 + (WRENCH_TORQUE_RANGE_NM,) * 3
        self.wrench_low = tuple(-x for x in self.wrench_high)

    def joints(self, reading: JointReading) -> None:
        _check_time("joints", reading.t)
        _check_vector("joints", "q", reading.q, 5, self.q_low, self.q_high)
        _check_vector("joints", "q_dot", reading.q_dot, 5, self.q_dot_low, self.q_dot_high)

    def fbg(self, reading: FbgReading) -> None:
        _check_time("fbg", reading.t)
        _check_vector("fbg", "fs_body", reading.fs_body, 2, self.fs_low, self.fs_high)
        _check_scalar("fbg", "ftip", reading.ftip, FBG_FORCE_RANGE_N)
        _check_scalar("fbg", "depth", reading.depth, FBG_DEPTH_RANGE_M)

    def wrench(self, reading: WrenchReading) -> None:
        _check_time("handle", reading.t)
        _check_vector("handle", "wrench_body", reading.wrench_body, 6, self.wrench_low, self.wrench_high)


def _check_time(kind: str, t: object) -> None:
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise InvalidInput(kind, f"timestamp {t!r:.40} is not a finite number of seconds.")
