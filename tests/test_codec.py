"""The codec: round trips, and arbitrary bytes never escape as anything but InvalidInput."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.codec import (
    decode_leader_measured,
    decode_measured,
    decode_mode,
    decode_scale,
    decode_servo,
    encode_leader_measured,
    encode_measured,
    encode_mode,
    encode_scale,
    encode_servo,
)
from common.errors import InvalidInput
from common.messages import SCHEMA_VERSION, Echo, FollowerMeasured, LeaderLatency, LeaderMeasured, ServoCr
from common.modes import Mode

SERVO = ServoCr("omni-1", 5, 10, 2_000, 1_000, True, 0.2, (1e-5, 0, 0), (0, 0, 1e-4), (1e-3, 0, 0), (0, 0, 1e-3))
MEASURED = FollowerMeasured(
    3, 99, "adaptive-teleoperation", "following", (0.0, 0.01, 0.0, -0.5, 0.2), (0.0,) * 5, (0.07, 0.02, 0.09),
    (-0.5, 0.2, 0.0), (0.05, -0.01), 0.051, 0.0, 0.015, (0.0,) * 6, (True, False), (0.1, 0.0), (0.004, 0.004),
    Echo(10, 2_000, 3_000, 4_000), "omni-1", 2, {"fbg": 2}, 1, 120.5, 3, ("tip_speed",), None,
)  # fmt: skip
LEADER = LeaderMeasured(
    4, 77, "omni-1", True, False, 0.2, (0.01, 0.0, 0.0), (0.0, 0.0, 0.0), (True, False), (0.1, 0.0, 0.0),
    LeaderLatency(0.4, 1.0, 2.0, 0.2, -0.01, math.nan), 5,
)  # fmt: skip


def test_round_trips():
    servo, echo = decode_servo(encode_servo(SERVO, Echo(3, 99, 100, 200)))
    assert servo == SERVO and echo == Echo(3, 99, 100, 200)
    assert decode_measured(encode_measured(MEASURED)) == MEASURED
    leader = decode_leader_measured(encode_leader_measured(LEADER))
    assert leader.scale == LEADER.scale and math.isnan(leader.latency.loss_pct)
    assert decode_scale(encode_scale(0.3)) == 0.3
    assert decode_mode(encode_mode(Mode.TELEOPERATION)) == Mode.TELEOPERATION


def test_send_time_stamping_replaces_t_and_the_echo_send_time():
    servo, echo = decode_servo(encode_servo(SERVO, Echo(3, 99, 100, 200), t_send=5_000))
    assert servo.t == 5_000 and echo.t_tx == 5_000 and servo.t0 == SERVO.t0
    assert decode_measured(encode_measured(MEASURED, t_send=7_000)).echo.t_tx == 7_000


def test_servo_without_t0_is_refused():
    """t0 tells the follower which stream an epoch is (schema 2): a sample without it is refused."""
    raw = {k: v for k, v in msgpack.unpackb(encode_servo(SERVO)).items() if k != "t0"}
    with pytest.raises(InvalidInput, match="'t0' is missing"):
        decode_servo(msgpack.packb(raw))


def test_third_party_servo_without_echo_is_taken():
    raw = {k: v for k, v in msgpack.unpackb(encode_servo(SERVO)).items() if k != "echo"}
    servo, echo = decode_servo(msgpack.packb(raw))
    assert servo.t0 == SERVO.t0 and echo is None


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "not valid msgpack"),
        (b"\xc1", "not valid msgpack"),
        (msgpack.packb([1, 2]), "must be a msgpack map"),
        (msgpack.packb({"v": 99}), "schema version"),
        (msgpack.packb({"v": 3}), "field 'leader' is missing"),
        (b"\x00" * 70000, "exceeds"),
    ],
)
def test_malformed_servo_is_refused_with_the_reason(payload, reason):
    with pytest.raises(InvalidInput, match=reason):
        decode_servo(payload)


def test_bad_commands_are_refused():
    for payload in (encode_scale(0.0), encode_scale(float("nan")), msgpack.packb("fast"), b"\x92"):
        with pytest.raises(InvalidInput):
            decode_scale(payload)
    for payload in (encode_mode("sideways"), msgpack.packb(3), b""):
        with pytest.raises(InvalidInput):
            decode_mode(payload)


DECODERS = (decode_servo, decode_measured, decode_leader_measured, decode_scale, decode_mode)


@given(st.binary(max_size=400))
def test_arbitrary_bytes_raise_only_invalid_input(data):
    for decode in DECODERS:
        try:
            decode(data)
        except InvalidInput:
            pass


values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=6), inner, max_size=6),
    max_leaves=20,
)


@pytest.mark.slow
@given(st.dictionaries(st.sampled_from(sorted(msgpack.unpackb(encode_servo(SERVO)))), values, max_size=14))
def test_arbitrary_maps_with_the_right_keys_raise_only_invalid_input(fields):
    payload = msgpack.packb({**msgpack.unpackb(encode_servo(SERVO)), **fields})
    try:
        servo, _ = decode_servo(payload)
    except InvalidInput:
        return
    assert all(math.isfinite(x) for x in servo.cp + servo.cr + servo.dp + servo.dr)


READINGS = ("q", "tip", "rot", "fs", "fs_norm", "ftip", "depth", "wrench")


def test_a_refused_reading_is_null_on_the_wire_and_the_sample_still_decodes():
    import dataclasses

    faulted = dataclasses.replace(MEASURED, state="fault", fault="joints_stale: reading 13 ms old", q_dot=(0.0,) * 5,
                                  **{name: None for name in READINGS})  # fmt: skip
    raw = msgpack.unpackb(encode_measured(faulted))
    assert all(raw[name] is None for name in READINGS) and raw["v"] == SCHEMA_VERSION == 3
    assert decode_measured(encode_measured(faulted)) == faulted
    for name in READINGS:  # a NaN is still refused: null is the only way to say "no reading"
        bad = dict(raw)
        bad[name] = (
            math.nan
            if not isinstance(raw_value := msgpack.unpackb(encode_measured(MEASURED))[name], list)
            else [math.nan] * len(raw_value)
        )
        with pytest.raises(InvalidInput):
            decode_measured(msgpack.packb(bad))


def test_every_cycle_with_a_refused_reading_publishes_a_sample_that_decodes():
    """Found by injection: a refused reading was published as NaN, which every consumer refused, so the
    fault never reached the leader, the recorder or the monitor."""
    from dataclasses import replace

    import numpy as np

    from follower.core import CycleInput
    from follower.node import measured_sample
    from sim.scripted import ScriptedLeader
    from tests.helpers import line, rig, run_leader

    r = rig(Mode.TELEOPERATION)
    run_leader(r, ScriptedLeader(line(np.array([1e-3, 0, 0]), 2.0), engage_at=0.0, leader_id="L1"), 0.1)
    nan = np.nan
    cases = {  # a corruption of the fresh readings of every cycle, and the fields it leaves null
        "joints": (lambda j, f, h: (replace(j, q=np.full(5, nan)), f, h), ("q", "tip", "rot")),
        "handle": (lambda j, f, h: (j, f, replace(h, wrench_body=np.full(6, nan))), ("wrench",)),
        "fbg": (lambda j, f, h: (j, replace(f, fs_body=np.array([nan, 0.0])), h), ("fs", "fs_norm", "ftip", "depth")),
    }
    seq = 0
    for name, (corrupt, nulls) in cases.items():
        for _ in range(r.config.control.sensor_fault_cycles + 2 if name == "joints" else 1):
            w = r.world
            jj, ff, hh = corrupt(w.read_joints(), w.read_fbg(), w.read_wrench())
            out = r.core.step(CycleInput(t=w.t, joints=jj, fbg=ff, handle=hh, servo=tuple(r._newest.values())))
            w.advance(r.dt)
            seq += 1
            m = decode_measured(encode_measured(measured_sample(out, r.core, seq, int(w.t * 1e9))))
            assert all(getattr(m, n) is None for n in nulls), (name, m)
            assert all(getattr(m, n) is not None for n in READINGS if n not in nulls), (name, m)
    assert m.state == "fault" and m.fault.startswith("joints:"), m.fault
