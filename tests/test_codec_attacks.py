"""The codec as an attacker sees it: any process on the network can put a ``servo_cr`` (and a
``measured`` that a leader decodes). Each payload below is built by hand from a valid one and
one change; the codec must refuse it with ``InvalidInput``, the payload's kind and a reason
that names what was wrong, or (unknown fields, duplicate keys) take exactly what is valid."""

from __future__ import annotations

import math

import msgpack
import pytest

from common.codec import (
    MAX_PAYLOAD_BYTES,
    decode_leader_measured,
    decode_measured,
    decode_servo,
    encode_leader_measured,
    encode_measured,
    encode_servo,
)
from common.errors import InvalidInput
from common.messages import MAX_EPOCH, MAX_TIME_NS, Echo
from tests.test_codec import LEADER, MEASURED, SERVO

ECHO = Echo(3, 99, 100, 200)
RAW = msgpack.unpackb(encode_servo(SERVO, ECHO))
INTS = ("epoch", "seq", "t", "t0")
VECTORS = ("dp", "dr", "cp", "cr")
ECHO_INTS = ("seq", "t_follower", "t_rx", "t_tx")
ECHO_TIMES = ECHO_INTS[1:]  # times: at most 2^62, as every time on the wire
LEADER_ID = "'leader' must be 1-64 letters, digits, '-' or '_'"


def _pack_pairs(pairs: list[tuple[object, object]]) -> bytes:
    """A msgpack map of these (key, value) pairs in this order, duplicates and all."""
    n = len(pairs)
    head = bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")
    return head + b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in pairs)


def servo(**changes) -> bytes:
    """The valid sample (with its echo) with these fields replaced."""
    return msgpack.packb({**RAW, **changes})


def without(name: str) -> bytes:
    return msgpack.packb({k: v for k, v in RAW.items() if k != name})


def echo(**changes) -> bytes:
    return servo(echo={**RAW["echo"], **changes})


def refused(decode, payload, reason: str, kind: str) -> InvalidInput:
    with pytest.raises(InvalidInput, match=reason) as info:
        decode(payload)
    assert info.value.kind == kind
    return info.value


BAD_SERVO = [
    *[(f"{n} NaN", servo(**{n: [0.0, math.nan, 0.0]}), f"'{n}' holds a non-finite value") for n in VECTORS],
    *[(f"{n} +inf", servo(**{n: [math.inf, 0.0, 0.0]}), f"'{n}' holds a non-finite value") for n in VECTORS],
    *[(f"{n} -inf", servo(**{n: [0.0, 0.0, -math.inf]}), f"'{n}' holds a non-finite value") for n in VECTORS],
    ("scale NaN", servo(scale=math.nan), "'scale' = nan is outside"),
    ("scale inf", servo(scale=math.inf), "'scale' = inf is outside"),
    ("scale -inf", servo(scale=-math.inf), "'scale' = -inf is outside"),
    *[(f"{n} bool", servo(**{n: True}), f"'{n}' must be an integer") for n in INTS],
    ("scale bool", servo(scale=True), "'scale' must be a number"),
    *[(f"{n} bool element", servo(**{n: [False, 0.0, 0.0]}), f"'{n}' must hold numbers") for n in VECTORS],
    ("engaged int", servo(engaged=1), "'engaged' must be true or false"),
    ("engaged nil", servo(engaged=None), "'engaged' must be true or false"),
    *[(f"{n} float", servo(**{n: float(RAW[n])}), f"'{n}' must be an integer") for n in INTS],
    *[(f"{n} huge float", servo(**{n: 1e300}), f"'{n}' must be an integer") for n in INTS],
    *[(f"{n} string", servo(**{n: "5"}), f"'{n}' must be an integer") for n in INTS],
    *[(f"{n} negative", servo(**{n: -1}), rf"'{n}' = -1 is outside") for n in INTS],
    *[(f"{n} int64 min", servo(**{n: -(2**63)}), rf"'{n}' = -{2**63} is outside") for n in INTS],
    *[(f"{n} 2^63", servo(**{n: 2**63}), rf"'{n}' = {2**63} is outside") for n in INTS],
    # 2^64 - 1 is msgpack's largest integer: a larger one has no encoding (an ext or bin is below)
    *[(f"{n} 2^64-1", servo(**{n: 2**64 - 1}), rf"'{n}' = {2**64 - 1} is outside") for n in INTS],
    *[(f"{n} ext", servo(**{n: msgpack.ExtType(1, b"\xff" * 16)}), f"'{n}' must be an integer") for n in INTS],
    *[(f"{n} bin", servo(**{n: b"\xff" * 16}), f"'{n}' must be an integer") for n in INTS],
    ("epoch above 2^53", servo(epoch=MAX_EPOCH + 1), r"'epoch' = \d+ is outside"),
    ("t above 2^62", servo(t=MAX_TIME_NS + 1, t0=0), r"'t' = \d+ is outside"),
    ("t0 after t", servo(t0=RAW["t"] + 1), r"'t0' = \d+ is outside"),
    ("scale string", servo(scale="0.2"), "'scale' must be a number"),
    ("scale below", servo(scale=0.0099), "'scale' = 0.0099 is outside"),
    ("scale above", servo(scale=1.0001), "'scale' = 1.0001 is outside"),
    ("scale ext", servo(scale=msgpack.ExtType(5, b"\0" * 8)), "'scale' must be a number"),
    ("scale timestamp", servo(scale=msgpack.Timestamp(1, 0)), "'scale' must be a number"),
    *[
        (f"{n} of {k}", servo(**{n: [0.0] * k}), f"'{n}' must be a list of 3 numbers")
        for n in VECTORS
        for k in (0, 2, 4)
    ],
    ("dp of 10,000", servo(dp=[0] * 10_000), "'dp' must be a list of 3 numbers"),
    ("dp map", servo(dp={"x": 0.0, "y": 0.0, "z": 0.0}), "'dp' must be a list of 3 numbers"),
    ("dp string", servo(dp="abc"), "'dp' must be a list of 3 numbers"),
    ("dp bin", servo(dp=b"\0" * 24), "'dp' must be a list of 3 numbers"),
    ("dp scalar", servo(dp=0.0), "'dp' must be a list of 3 numbers"),
    ("dp nil", servo(dp=None), "'dp' must be a list of 3 numbers"),
    ("dp nested", servo(dp=[[0.0], 0.0, 0.0]), "'dp' must hold numbers"),
    ("dp string element", servo(dp=["0", 0.0, 0.0]), "'dp' must hold numbers"),
    ("dp above the bound", servo(dp=[0.006, 0.006, 0.006]), "'dp' has norm .* above the bound"),
    ("cp above the bound", servo(cp=[0.3, 0.3, 0.3]), "'cp' has norm .* above the bound"),
    ("dr above pi", servo(dr=[2.0, 2.0, 2.0]), "'dr' has norm .* above the bound"),
    ("cr above pi", servo(cr=[0.0, -3.2, 0.0]), "'cr' has norm .* above the bound"),
    ("cp of 1e300s", servo(cp=[1e300, 1e300, 1e300]), "'cp' has norm .* above the bound"),
    ("leader empty", servo(leader=""), LEADER_ID),
    ("leader 65 characters", servo(leader="L" * 65), LEADER_ID),
    ("leader not printable", servo(leader="omni\n1"), LEADER_ID),
    ("leader bin", servo(leader=b"omni-1"), LEADER_ID),
    ("leader int", servo(leader=1), LEADER_ID),
    # docs/protocol.md: a leader id is 1-64 letters, digits, '-', '_' (printable was taken: a space, a
    # '/', a wildcard, a look-alike letter)
    *[(f"leader {v!r}", servo(leader=v), LEADER_ID) for v in ("omni 1", "omni/1", "*", "omni.1", "\uff4fmni-1")],
    *[(f"echo.{n} above 2^62", echo(**{n: MAX_TIME_NS + 1}), f"'echo.{n}' = \\d+ is outside") for n in ECHO_TIMES],
    *[(f"without {n}", without(n), f"field '{n}' is missing") for n in RAW if n not in ("v", "echo")],
    ("without v", without("v"), "schema version None is not the supported 3"),
    *[
        (f"v {v!r}", servo(v=v), "schema version .* is not the supported 3")
        for v in (1, 2, 4, "3", None, True, -3, [3], 3.0)
    ],  # 3.0: equal to 3 in Python, not an int on the wire
    ("echo list", servo(echo=[3, 99, 100, 200]), "'echo' must be a map or nil"),
    ("echo int", servo(echo=3), "'echo' must be a map or nil"),
    ("echo string", servo(echo="seq"), "'echo' must be a map or nil"),
    *[
        (f"echo without {n}", servo(echo={k: v for k, v in RAW["echo"].items() if k != n}), f"field '{n}' is missing")
        for n in ECHO_INTS
    ],
    *[(f"echo.{n} bool", echo(**{n: True}), f"'echo.{n}' must be an integer") for n in ECHO_INTS],
    *[(f"echo.{n} float", echo(**{n: 100.0}), f"'echo.{n}' must be an integer") for n in ECHO_INTS],
    *[(f"echo.{n} negative", echo(**{n: -1}), f"'echo.{n}' = -1 is outside") for n in ECHO_INTS],
    *[(f"echo.{n} 2^64-1", echo(**{n: 2**64 - 1}), f"'echo.{n}' = {2**64 - 1} is outside") for n in ECHO_INTS],
    *[(f"echo.{n} NaN", echo(**{n: math.nan}), f"'echo.{n}' must be an integer") for n in ECHO_INTS],
    # not msgpack, or not a map of string keys
    ("int key", msgpack.packb({**RAW, 7: 1}), "not valid msgpack"),
    ("nil key", msgpack.packb({**RAW, None: 1}), "not valid msgpack"),
    ("float key", msgpack.packb({**RAW, 1.5: 1}), "not valid msgpack"),
    ("bool key", msgpack.packb({**RAW, True: 1}), "not valid msgpack"),
    ("array key", _pack_pairs([*RAW.items(), ((1, 2), 1)]), "not valid msgpack"),
    ("int key in echo", servo(echo={**RAW["echo"], 7: 1}), "not valid msgpack"),
    (
        "bin key for a field",
        _pack_pairs([(b"seq" if k == "seq" else k, v) for k, v in RAW.items()]),
        "field 'seq' is missing",
    ),
    ("deep nesting", _pack_pairs(list(RAW.items()))[:-1] + b"\x91" * 5000 + b"\x00", "not valid msgpack"),
    # an unknown field nested deeper than msgpack allows, the rest of the sample valid
    (
        "deep nesting in an unknown field",
        bytes([0x80 | (len(RAW) + 1)]) + servo()[1:] + b"\xa3pad" + b"\x91" * 3000 + b"\xc0",
        "not valid msgpack",
    ),
    ("array claiming 2^32 elements", servo()[:-1] + b"\xdd\xff\xff\xff\xff", "not valid msgpack"),
    ("map claiming 2^32 pairs", b"\xdf\xff\xff\xff\xff" + servo()[1:], "not valid msgpack"),
    ("string claiming 2^32 bytes", servo()[:-20] + b"\xdb\xff\xff\xff\xff", "not valid msgpack"),
    ("invalid utf-8", servo(leader="omni-\u00e9").replace("\u00e9".encode(), b"\xff\xfe"), "not valid msgpack"),
    ("trailing bytes", servo() + b"\xc0", "not valid msgpack"),
    ("a second map after it", servo() + servo(), "not valid msgpack"),
    ("reserved byte 0xc1", servo().replace(b"\xa7engaged\xc3", b"\xa7engaged\xc1"), "not valid msgpack"),
    ("an array of the values", msgpack.packb(list(RAW.values())), "payload must be a msgpack map"),
    ("nil", msgpack.packb(None), "payload must be a msgpack map"),
    ("oversize", msgpack.packb({**RAW, "pad": "x" * MAX_PAYLOAD_BYTES}), "exceeds"),
]


@pytest.mark.parametrize("payload, reason", [c[1:] for c in BAD_SERVO], ids=[c[0] for c in BAD_SERVO])
def test_every_malformed_servo_is_refused_with_its_reason(payload, reason):
    refused(decode_servo, payload, reason, "servo_cr")


def test_every_truncation_of_a_valid_servo_is_refused():
    payload = encode_servo(SERVO, ECHO)
    for n in range(len(payload)):
        refused(decode_servo, payload[:n], "not valid msgpack|must be a msgpack map", "servo_cr")


@pytest.mark.parametrize("payload", [None, "a string", 42, [1, 2]])
def test_a_payload_that_is_not_bytes_is_refused(payload):
    refused(decode_servo, payload, "payload must be bytes", "servo_cr")
    refused(decode_measured, payload, "payload must be bytes", "measured")


def test_unknown_fields_are_ignored_and_change_nothing():
    """Today's rule, kept: a newer sender may add fields; they are skipped, whatever they hold."""
    junk = {"zz": [math.nan, {"a": [1, 2, {"b": None}]}], "extra": math.inf, "big": list(range(100)), "b": b"\xff"}
    assert decode_servo(servo(**junk)) == (SERVO, ECHO)
    assert decode_servo(echo(**junk)) == (SERVO, ECHO)
    nested = b"\xa3pad" + b"\x91" * 100 + b"\xc0"  # nesting within msgpack's limits
    assert decode_servo(bytes([0x80 | (len(RAW) + 1)]) + servo()[1:] + nested) == (SERVO, ECHO)
    assert decode_measured(msgpack.packb({**msgpack.unpackb(encode_measured(MEASURED)), **junk})) == MEASURED


def test_a_nil_or_absent_echo_is_no_echo():
    assert decode_servo(servo(echo=None)) == (SERVO, None)
    assert decode_servo(without("echo")) == (SERVO, None)


@pytest.mark.parametrize(
    "name, bad",
    [("seq", -1), ("dp", [1.0, 0.0, 0.0]), ("leader", ""), ("v", 3), ("scale", math.nan), ("t0", RAW["t"] + 1)],
)
def test_a_duplicated_key_never_smuggles_in_a_value_that_was_not_validated(name, bad):
    """A key given twice, once with a valid value and once with a bad one, in either order: the
    sample is refused or carries the valid value; never the bad one."""
    for first, second in ((RAW[name], bad), (bad, RAW[name])):
        payload = _pack_pairs([*RAW.items(), (name, first), (name, second)])
        try:
            servo_cr, _ = decode_servo(payload)
        except InvalidInput as exc:
            assert exc.kind == "servo_cr"
            continue
        assert (servo_cr, _) == (SERVO, ECHO), (name, first, second)


MEASURED_RAW = msgpack.unpackb(encode_measured(MEASURED))


def measured(**changes) -> bytes:
    return msgpack.packb({**MEASURED_RAW, **changes})


ECHO_M = MEASURED_RAW["echo"]
REQUIRED_MEASURED = "seq t mode state q tip rot fs fs_norm ftip depth wrench adaptive echo rejected".split()
BAD_MEASURED = [
    ("mode unknown", measured(mode="sideways"), "'mode' 'sideways' is not one of"),
    ("mode int", measured(mode=1), "'mode' 1 is not one of"),
    ("state unknown", measured(state="running"), "'state' 'running' is not one of"),
    ("q NaN", measured(q=[0.0, math.nan, 0.0, 0.0, 0.0]), "'q' holds a non-finite value"),
    ("q of 4", measured(q=[0.0] * 4), "'q' must be a list of 5 numbers"),
    ("q_dot inf", measured(q_dot=[math.inf] + [0.0] * 4), "'q_dot' holds a non-finite value"),
    ("q_dot nil", measured(q_dot=None), "'q_dot' must be a list of 5 numbers"),
    ("tip bool", measured(tip=[True, 0.0, 0.0]), "'tip' must hold numbers"),
    ("rot above the bound", measured(rot=[4.1, 0.0, 0.0]), "'rot' has norm"),
    ("fs_norm negative", measured(fs_norm=-0.1), "'fs_norm' = -0.1 is outside"),
    ("fs_norm NaN", measured(fs_norm=math.nan), "'fs_norm' = nan is outside"),
    ("ftip inf", measured(ftip=math.inf), "'ftip' = inf is outside"),
    ("depth bool", measured(depth=False), "'depth' must be a number"),
    ("wrench of 5", measured(wrench=[0.0] * 5), "'wrench' must be a list of 6 numbers"),
    ("adaptive ints", measured(adaptive=[1, 0]), "'adaptive' must be a list of 2 booleans"),
    ("adaptive of 3", measured(adaptive=[True, True, True]), "'adaptive' must be a list of 2 booleans"),
    ("seq bool", measured(seq=True), "'seq' must be an integer"),
    ("seq float", measured(seq=3.0), "'seq' must be an integer"),
    ("t 2^64-1", measured(t=2**64 - 1), "'t' = .* is outside"),
    ("rejected negative", measured(rejected=-1), "'rejected' = -1 is outside"),
    ("rejects bool count", measured(rejects={"fbg": True}), "'rejects' must map kinds to counts"),
    ("rejects float count", measured(rejects={"fbg": 2.0}), "'rejects' must map kinds to counts"),
    ("rejects negative count", measured(rejects={"fbg": -1}), "'rejects' must map kinds to counts"),
    ("rejects count past 2^63", measured(rejects={"fbg": 2**64 - 1}), "'rejects' must map kinds to counts"),
    ("rejects list", measured(rejects=[["fbg", 2]]), "'rejects' must map kinds to counts"),
    ("rejects int key", measured(rejects={1: 2}), "not valid msgpack"),
    ("active int", measured(active=[1]), "'active' must be a list of strings"),
    ("active string", measured(active="tip_speed"), "'active' must be a list of strings"),
    ("leader empty", measured(leader=""), LEADER_ID),
    ("leader with a space", measured(leader="omni 1"), LEADER_ID),
    ("rejects bin key", measured(rejects={b"fbg": 2}), "'rejects' must map kinds to counts"),  # map string -> int
    ("echo.t_leader above 2^62", measured(echo={**ECHO_M, "t_leader": MAX_TIME_NS + 1}), r"'echo.t_leader' = \d+ is"),
    ("fault too long", measured(fault="f" * 513), "'fault' must be a string"),
    ("fault int", measured(fault=1), "'fault' must be a string"),
    ("cycle_us NaN", measured(cycle_us=math.nan), "'cycle_us' = nan is outside"),
    ("lost negative", measured(lost=-1), "'lost' = -1 is outside"),
    ("echo.t_leader bool", measured(echo={**MEASURED_RAW["echo"], "t_leader": True}), "'echo.t_leader' must be an"),
    ("echo without t_leader", measured(echo={"seq": 1, "t_rx": 1, "t_tx": 1}), "field 't_leader' is missing"),
    ("v 2", measured(v=2), "schema version 2 is not the supported 3"),
    ("v 3.0", measured(v=3.0), "schema version 3.0 is not the supported 3"),
    *[
        (f"without {n}", msgpack.packb({k: v for k, v in MEASURED_RAW.items() if k != n}), f"field '{n}' is missing")
        for n in REQUIRED_MEASURED
    ],
    ("int key", msgpack.packb({**MEASURED_RAW, 1: 1}), "not valid msgpack"),
    ("trailing bytes", measured() + b"\x00", "not valid msgpack"),
    ("deep nesting", measured()[:-1] + b"\x91" * 5000 + b"\x00", "not valid msgpack"),
]


@pytest.mark.parametrize("payload, reason", [c[1:] for c in BAD_MEASURED], ids=[c[0] for c in BAD_MEASURED])
def test_every_malformed_measured_is_refused_with_its_reason(payload, reason):
    refused(decode_measured, payload, reason, "measured")


LEADER_RAW = msgpack.unpackb(encode_leader_measured(LEADER))


def leader(**changes) -> bytes:
    return msgpack.packb({**LEADER_RAW, **changes})


BAD_LEADER = [
    ("engaged int", leader(engaged=1), "'engaged' must be true or false"),
    ("scale NaN", leader(scale=math.nan), "'scale' = nan is outside"),
    ("p_device of 2", leader(p_device=[0.0, 0.0]), "'p_device' must be a list of 3"),
    ("haptic inf", leader(haptic=[math.inf, 0.0, 0.0]), "'haptic' holds a non-finite value"),
    ("buttons ints", leader(buttons=[0, 1]), "'buttons' must be a list of 2 booleans"),
    ("latency inf", leader(latency={**LEADER_RAW["latency"], "rtt_p50_ms": math.inf}), "'latency.rtt_p50_ms' is inf"),
    ("latency bool", leader(latency={**LEADER_RAW["latency"], "loss_pct": True}), "'latency.loss_pct' must be a"),
    ("latency list", leader(latency=[0.0] * 6), "'latency' must be a map"),
    ("epoch float", leader(epoch=5.0), "'epoch' must be an integer"),
    ("without leader", msgpack.packb({k: v for k, v in LEADER_RAW.items() if k != "leader"}), "'leader' is missing"),
    ("leader with a space", leader(leader="omni 1"), LEADER_ID),
]


@pytest.mark.parametrize("payload, reason", [c[1:] for c in BAD_LEADER], ids=[c[0] for c in BAD_LEADER])
def test_every_malformed_leader_measured_is_refused_with_its_reason(payload, reason):
    refused(decode_leader_measured, payload, reason, "leader/measured")
