"""The decoders' fast paths take only what their checked paths take, and give the same objects.

``ServoCr.plainly_valid`` and ``codec._measured_fast`` decide every valid sample in one test
without building a message (the 1 kHz streams); anything they do not take goes through the
checks that convert or explain. Each field below is given every kind of wrong value an attacker
or a broken sender could put there: the fast path must never take a value the checked path
refuses, nor take a value differently."""

from __future__ import annotations

import itertools
import math

import msgpack
import pytest

from common.codec import _map, _measured_fast, decode_measured, decode_servo, encode_measured, measured_checked
from common.errors import InvalidInput
from common.messages import MAX_CUMULATIVE_M, MAX_INCREMENT_M, MAX_TIME_NS, ServoCr
from tests.test_codec import MEASURED, SERVO

NUMBERS = [0, 1, 2, 2.0, 3, 3.0, -1, 0.0, -0.0, 1.0, -1.0, 0.5, 1e-3, 2**53, 2**62, 2**62 + 1, 2**63 - 1, 2**63, 2**64,
           -(2**63), math.nan, math.inf, -math.inf, 1e300, True, False, None, "1", b"1", 0.01, 0.009999,
           1.0000001]  # fmt: skip
VECTORS = [(0.0, 0.0, 0.0), (1e-3, 0.0, 0.0), [1e-3, 0.0, 0.0], (0, 0, 0), (True, 0.0, 0.0), (0.0, 0.0),
           (0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0), (math.inf, 0.0, 0.0), (1e308, 1e308, 0.0), ("0", 0.0, 0.0),
           (MAX_INCREMENT_M, 0.0, 0.0), (MAX_INCREMENT_M * (1 + 1e-15), 0.0, 0.0), (MAX_CUMULATIVE_M, 0.0, 0.0),
           (math.pi, 0.0, 0.0), (math.pi + 2e-6, 0.0, 0.0), (), None, 0.0, "abc", ((0.0,), 0.0, 0.0)]  # fmt: skip
IDS = ["omni", "a" * 64, "a" * 65, "", "om ni", "omni\n", "omni/x", "omni*", "оmni", 7, None, b"omni", "x-y_Z9"]


def _servo_with(**fields) -> ServoCr:
    """A ``ServoCr`` holding these values unchecked (as ``__init__`` would before its checks)."""
    s = object.__new__(ServoCr)
    base = {f: getattr(SERVO, f) for f in ServoCr.__dataclass_fields__}
    base.update(fields)
    for name, value in base.items():
        object.__setattr__(s, name, value)
    return s


def _check_outcome(s: ServoCr):
    try:
        s.check()
    except InvalidInput as exc:
        return exc.kind, str(exc)
    except Exception as exc:  # a check that breaks on a value is a finding too
        return "error", repr(exc)
    return None


@pytest.mark.parametrize("name,values", [
    ("leader", IDS), ("epoch", NUMBERS), ("seq", NUMBERS), ("t", NUMBERS), ("t0", NUMBERS), ("engaged", NUMBERS),
    ("scale", NUMBERS), ("dp", VECTORS), ("dr", VECTORS), ("cp", VECTORS), ("cr", VECTORS), ("v", NUMBERS),
])  # fmt: skip
def test_the_servo_fast_test_takes_only_what_every_check_takes_unchanged(name, values):
    taken = 0
    for value in values:
        s = _servo_with(**{name: value})
        try:
            fast = s.plainly_valid()
        except Exception as exc:  # noqa: BLE001 (the checked path must then refuse too)
            fast = False
            assert _check_outcome(_servo_with(**{name: value})) is not None, (name, value, exc)
        if fast:
            taken += 1
            assert _check_outcome(s) is None, (name, value)
            for field in ServoCr.__dataclass_fields__:  # and check() changed nothing: no conversion was due
                assert repr(getattr(s, field)) == repr(getattr(_servo_with(**{name: value}), field)), (name, field)
    assert taken >= 1  # the sample's own value at least


def test_pairs_of_times_the_fast_test_takes_are_ordered():
    """t0 <= t: the one check between two fields."""
    for t, t0 in itertools.product([0, 1, 10, MAX_TIME_NS, MAX_TIME_NS + 1], repeat=2):
        s = _servo_with(t=t, t0=t0)
        if s.plainly_valid():
            assert _check_outcome(s) is None and 0 <= t0 <= t <= MAX_TIME_NS


def _servo_payload(**changes) -> bytes:
    raw = msgpack.unpackb(msgpack.packb({"v": 3, "leader": SERVO.leader, "epoch": SERVO.epoch, "seq": SERVO.seq,
                                         "t": SERVO.t, "t0": SERVO.t0, "engaged": SERVO.engaged, "scale": SERVO.scale,
                                         "dp": SERVO.dp, "dr": SERVO.dr, "cp": SERVO.cp, "cr": SERVO.cr}))  # fmt: skip
    raw.update(changes)
    return msgpack.packb(raw)


def _packable(value) -> bool:
    try:
        msgpack.packb(value)
    except (OverflowError, TypeError):
        return False
    return True


def _decoded(decode, payload):
    try:
        return decode(payload)
    except InvalidInput as exc:
        return exc.kind, str(exc)


@pytest.mark.parametrize("name,values", [("epoch", NUMBERS), ("scale", NUMBERS), ("dp", VECTORS), ("cr", VECTORS),
                                         ("leader", IDS), ("engaged", NUMBERS)])  # fmt: skip
def test_a_decoded_servo_is_what_the_checked_path_gives(name, values, monkeypatch):
    values = [v for v in values if _packable(v)]
    outcomes = [_decoded(decode_servo, _servo_payload(**{name: v})) for v in values]
    monkeypatch.setattr(ServoCr, "plainly_valid", lambda self: False)  # the checked path alone
    checked = [_decoded(decode_servo, _servo_payload(**{name: v})) for v in values]
    assert outcomes == checked


MEASURED_RAW = msgpack.unpackb(encode_measured(MEASURED), raw=False, use_list=False)
MEASURED_VALUES = {
    "seq": NUMBERS, "t": NUMBERS, "rejected": NUMBERS, "lost": NUMBERS, "misses": NUMBERS, "cycle_us": NUMBERS,
    "fs_norm": NUMBERS, "ftip": NUMBERS, "depth": NUMBERS,
    "mode": ["teleoperation", "cooperative", "Teleoperation", "", None, 1, "adaptive-teleoperation"],
    "state": ["following", "hold", "idle", "fault", "FAULT", None, 0],
    "q": [(0.0,) * 5, (0.0,) * 4, (0,) * 5, None, (math.nan,) * 5, [0.0] * 5],
    "q_dot": [(0.0,) * 5, None, (0.0,) * 6], "q_dot_applied": [(0.0,) * 5, None, (1.0,) * 3],
    "tip": VECTORS, "rot": VECTORS + [(4.0, 0.0, 0.0), (4.1, 0.0, 0.0)],
    "fs": [(0.0, 0.0), (0.1, -0.2), (0, 0), None, (math.inf, 0.0), (0.0,) * 3, (1e7, 0.0)],
    "wrench": [(0.0,) * 6, None, (0.0,) * 5, (True,) * 6],
    "adaptive": [(True, False), (1, 0), (True,), None, (True, False, True), [True, False]],
    "f_des": [(0.0, 0.0), None, (0, 0)], "alpha": [(1e-3, 1e-3), (math.nan, 0.0)],
    "active": [(), ("speed",), ("speed", 1), None, "speed"],
    "fault": [None, "x", "x" * 512, "x" * 513, 5],
    "leader": [None, *IDS],
    "rejects": [{}, {"fbg": 1}, {"fbg": True}, {"fbg": -1}, {"fbg": 2**64 - 1}, None, [], {"fbg": 1.0}],
    "echo": [None, {"seq": 1, "t_leader": 2, "t_rx": 3, "t_tx": 4}, {"seq": -1, "t_leader": 2, "t_rx": 3, "t_tx": 4},
             {"seq": 1, "t_leader": 2**62 + 1, "t_rx": 3, "t_tx": 4}, {"seq": 1, "t_rx": 3, "t_tx": 4}, 5],
}  # fmt: skip


def _checked_outcome(d):
    try:
        return measured_checked(d)
    except InvalidInput as exc:
        return exc.kind, str(exc)


@pytest.mark.parametrize("name", sorted(MEASURED_VALUES))
def test_the_measured_fast_path_takes_only_what_the_checked_path_takes_and_alike(name):
    for value in filter(_packable, MEASURED_VALUES[name]):
        payload = msgpack.packb({**MEASURED_RAW, name: value})
        d = _map(payload, "measured")
        fast = _measured_fast(d)
        checked = _checked_outcome(_map(payload, "measured"))
        if fast is not None:
            assert fast == checked, (name, value)
        assert _decoded(decode_measured, payload) == checked, (name, value)


def test_a_measured_without_its_table_decodes_with_none_and_with_it_the_table():
    assert MEASURED.rejects  # the sample carries one
    assert decode_measured(encode_measured(MEASURED)).rejects == MEASURED.rejects
    without = {k: v for k, v in MEASURED_RAW.items() if k != "rejects"}
    assert decode_measured(msgpack.packb(without)).rejects is None
    nil = msgpack.packb({**MEASURED_RAW, "rejects": None})
    assert _decoded(decode_measured, nil) == ("measured", "rejected measured: 'rejects' must map kinds to counts.")
