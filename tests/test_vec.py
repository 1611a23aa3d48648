"""The loop's small-vector helpers say exactly what the numpy expressions they replace say,
NaN, infinities and signed zeros included (the reading checks and the QP rely on it)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.config import load_config
from common.kinematics import SherModel
from common.modes import Mode
from common.readings import JointReading
from common.vec import all_finite, any_nonzero, cross3, norm
from follower.reading_health import ReadingHealth, _worst_ratio
from tests.helpers import rig

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
VECTORS = arrays(np.float64, st.integers(0, 7), elements=ANY_FLOAT)


@given(VECTORS)
def test_all_finite_and_any_nonzero_are_numpys(v):
    assert all_finite(v) == bool(np.isfinite(v).all())
    assert any_nonzero(v) == bool(v.any())
    mask = v > 0.5
    assert any_nonzero(mask) == bool(mask.any())


def test_the_cases_that_matter_spelled_out():
    assert not all_finite(np.array([0.0, math.nan, 1.0]))
    assert not all_finite(np.array([math.inf, 0.0]))
    assert all_finite(np.array([-0.0, 1e308, 1e308]))  # (a sum would overflow to inf)
    assert any_nonzero(np.array([0.0, math.nan]))  # a NaN command is not "nothing commanded"
    assert not any_nonzero(np.array([0.0, -0.0]))
    assert all_finite(np.zeros((2, 5))) and not all_finite(np.array([[0.0], [math.nan]]))  # any shape


@given(arrays(np.float64, 5, elements=st.floats(-1e3, 1e3)), arrays(np.float64, 5, elements=st.floats(1e-6, 1e3)))
def test_worst_ratio_is_the_max_of_the_ratios(values, bounds):
    assert _worst_ratio(values.tolist(), bounds.tolist()) == float(np.max(np.abs(values) / bounds))


def test_worst_ratio_never_hides_a_bound_broken_beside_a_nan():
    # a NaN ratio is not counted (as the numpy checks it replaced never counted one), but the
    # other joints still are: one over its bound is found whatever the order
    for values in ([math.nan, 3.0, 0.0], [3.0, math.nan, 0.0], [0.0, 0.0, 3.0]):
        assert _worst_ratio(values, [1.0, 1.0, 1.0]) == 3.0


@given(arrays(np.float64, 3, elements=st.floats(-1e6, 1e6)), arrays(np.float64, 3, elements=st.floats(-1e6, 1e6)))
def test_cross_and_norm_are_numpys(a, b):
    assert np.array_equal(cross3(a, b), np.cross(a, b))
    assert norm(a) == float(np.linalg.norm(a))


def test_a_vector_of_the_wrong_length_fails_loudly_not_on_a_prefix():
    # found by review: numpy's broadcast raised on a short or long array, a plain zip would have
    # checked only the joints the two lists share (and an empty command would have passed)
    with pytest.raises(ValueError):
        _worst_ratio([0.0] * 6, [1.0] * 5)
    with pytest.raises(ValueError):
        _worst_ratio([], [1.0] * 5)
    core = rig(Mode.TELEOPERATION).core
    assert core._command_is_safe(np.zeros(5))
    for bad in (np.zeros(0), np.zeros(4), np.zeros(6), np.zeros((1, 5)), np.array([0.0, 0.0, 0.0, 0.0, math.nan])):
        assert not core._command_is_safe(bad), bad


def test_the_peaks_stay_python_floats_whatever_float_type_a_backend_delivers():
    # found by review: a longdouble reading made the peaks numpy longdoubles, which the status
    # (JSON, msgpack) cannot encode
    config = load_config()
    limits = SherModel().limits
    health = ReadingHealth(config.control.readings, limits, config.sim.robot.command_timeout_s)
    q = ((limits.lower + limits.upper) / 2).astype(np.longdouble)
    v = np.full(5, 1e-5, np.longdouble)  # a slow creep: small nonzero ratios in every check, none over its bound
    for k in range(4):
        health.joints(k * 1e-3 + 1e-4, JointReading(t=k * 1e-3, q=q + v * (k * 1e-3), q_dot=v), np.zeros(5))
    assert any(health.peaks.values()), health.peaks
    assert all(type(p) is float for p in health.peaks.values()), health.peaks
