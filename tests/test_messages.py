"""ServoCr: a message object that exists is valid."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.errors import InvalidInput
from common.messages import ServoCr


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
