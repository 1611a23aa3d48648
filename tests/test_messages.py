"""ServoCr: a message object that exists is valid."""

from __future__ import annotations

import math
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import InvalidInput
from common.messages import ServoCr, check_vector


def sample(**changes):
    fields = dict(
        leader="omni",
        epoch=1,
        seq=5,
        t=2_000_000,
        t0=1_000_000,
        engaged=True,
        scale=0.2,
        dp=(1e-5, 0.0, 0.0),
        dr=(0.0, 0.0, 0.0),
        cp=(1e-4, 0.0, 0.0),
        cr=(0.0, 0.0, 0.0),
    )
    fields.update(changes)
    return ServoCr(**fields)


def test_valid_sample_is_taken_and_vectors_become_float_tuples():
    s = sample(dp=[0, 0, 0.001])
    assert s.dp == (0.0, 0.0, 0.001)
    assert all(type(x) is float for x in s.dp)


@pytest.mark.parametrize(
    "changes, reason",
    [
        (dict(v=99), "schema version"),
        (dict(leader=""), "leader"),
        (dict(leader=5), "leader"),
        (dict(epoch=-1), "epoch"),
        (dict(seq=1.5), "seq"),
        (dict(t=True), "'t'"),
        (dict(t0=3_000_000), "t0"),
        (dict(engaged=1), "engaged"),
        (dict(scale=0.0), "scale"),
        (dict(scale=float("nan")), "scale"),
        (dict(dp=(1.0, 0.0)), "'dp' must be a list of 3"),
        (dict(dp=(math.nan, 0.0, 0.0)), "non-finite"),
        (dict(cp=(math.inf, 0.0, 0.0)), "non-finite"),
        (dict(dp=(0.02, 0.0, 0.0)), "above the bound"),
        (dict(cr=(4.0, 0.0, 0.0)), "above the bound"),
        (dict(dr=("a", 0.0, 0.0)), "must hold numbers"),
    ],
)
def test_invalid_samples_are_refused_with_the_reason(changes, reason):
    with pytest.raises(InvalidInput, match=reason) as info:
        sample(**changes)
    assert info.value.kind == "servo_cr"


finite = st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False)
anything = st.one_of(st.floats(), st.integers(), st.text(max_size=3), st.none(), st.booleans())


@given(st.lists(anything, min_size=0, max_size=4), st.lists(finite, min_size=3, max_size=3))
def test_arbitrary_vectors_either_validate_or_raise_invalid_input(dp, cp):
    try:
        s = sample(dp=dp, cp=cp)
    except InvalidInput:
        return
    assert all(math.isfinite(x) for x in s.dp) and len(s.dp) == 3


def _outcome(value, n, bound):
    try:
        return ("ok", check_vector("k", "v", value, n, bound))
    except InvalidInput:
        return ("refused", None)


_SPECIAL = [math.nan, math.inf, -math.inf, -0.0, 0.0, sys.float_info.max, 5e-324, 1e154, 1e200, 1e308]


@pytest.mark.parametrize("bound", [0.01, math.pi + 1e-6, 1e6, 1e300, math.inf])
def test_check_vectors_fast_path_decides_as_its_checked_path(bound):
    """Found by review: with an infinite bound the fast path took (nan, inf), and above 1e154 the
    checked path's sum of squares overflowed where the fast path's hypot did not. A tuple of floats
    takes the fast path, the same values in a list the checked one: the same outcome, never a
    non-finite value accepted."""
    for x in _SPECIAL:
        for other in (0.0, math.inf, math.nan, 1e200):
            for n in (2, 3):
                value = [x, other, 0.0][:n]
                fast, checked = _outcome(tuple(value), n, bound), _outcome(list(value), n, bound)
                assert fast == checked, (value, bound, fast, checked)
                if fast[0] == "ok":
                    assert all(math.isfinite(y) for y in fast[1])


@settings(max_examples=500, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=6),
       st.sampled_from([0.01, math.pi + 1e-6, 0.5, 1e6, math.inf]))  # fmt: skip
def test_check_vectors_fast_path_never_takes_what_the_checked_path_refuses(values, bound):
    assert _outcome(tuple(values), len(values), bound) == _outcome(list(values), len(values), bound)
