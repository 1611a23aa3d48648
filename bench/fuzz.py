"""``sher-teleop bench fuzz``: hypothesis-driven fuzzing of every key the nodes listen on.

For each key (``servo_cr``, ``leader/scale``, ``follower/mode``, ``measured`` as the leader
decodes it, and status query payloads), ``--examples`` inputs are drawn: arbitrary bytes,
truncated and mutated valid payloads, maps with the right keys and wrong values (types,
shapes, NaN, infinities, huge numbers, wrong schema versions). Each goes through the real
decoder; every ``servo_cr`` that decodes is also fed to a real ``FollowerCore`` on the
simulated robot, together with replayed, out-of-order and epoch-going-backwards samples.
A crash is any exception other than the decoder's ``InvalidInput``, or a cycle whose
command breaks a limit. Last line JSON: examples and crashes per key.
"""

from __future__ import annotations

import math
import sys
import time

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import jsonout
from common.codec import decode_measured, decode_mode, decode_scale, decode_servo, encode_servo, unpack
from common.config import load_config
from common.errors import InvalidInput
from common.messages import ServoCr
from common.modes import Mode
from study.rigs import InProcessRig

VALID_SERVO = ServoCr("fuzz", 1, 1, 10**9, 10**9, True, 0.2, (1e-5, 0, 0), (0, 0, 0), (1e-4, 0, 0), (0, 0, 0))
SERVO_MAP = msgpack.unpackb(encode_servo(VALID_SERVO))

scalars = (
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=8) | st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 2**63 - 1])
)  # fmt: skip
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=7) | st.dictionaries(st.text(max_size=6), inner, max_size=5),
    max_leaves=24,
)


def mutated(valid: bytes) -> st.SearchStrategy[bytes]:
    """Truncations and byte flips of a valid payload."""
    truncated = st.integers(0, len(valid)).map(lambda n: valid[:n])
    flipped = st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)).map(
        lambda p: valid[: p[0]] + bytes([p[1]]) + valid[p[0] + 1 :]
    )
    return truncated | flipped


servo_payloads = (
    st.binary(max_size=300)
    | mutated(encode_servo(VALID_SERVO))
    | st.dictionaries(st.sampled_from(sorted(SERVO_MAP)), values, max_size=14).map(
        lambda d: msgpack.packb({**SERVO_MAP, **d})
    )
    | values.map(lambda v: msgpack.packb(v))
)


class Tally:
    def __init__(self) -> None:
        self.examples = 0
        self.rejected = 0
        self.crashes: list[str] = []

    def as_dict(self) -> dict:
        return {"examples": self.examples, "rejected": self.rejected, "crashes": len(self.crashes)}


def _fuzz(strategy, check, n: int) -> Tally:
    tally = Tally()

    @settings(max_examples=n, database=None, deadline=None, suppress_health_check=list(HealthCheck))
    @given(strategy)
    def run(payload):
        tally.examples += 1
        try:
            check(payload, tally)
        except InvalidInput:
            tally.rejected += 1
        except Exception as exc:  # noqa: BLE001 - any other exception is what we look for
            if len(tally.crashes) < 20:
                tally.crashes.append(f"{type(exc).__name__}: {exc} on {payload!r:.120}")

    run()
    return tally


def main(examples: int = 10_000) -> dict:
    rig = InProcessRig(load_config(), Mode.TELEOPERATION)
    limits = rig.model.limits
    tip_max = rig.config.qp.tip_speed_max_m_s
    clock = {"cycles": 0}

    def servo_check(payload: bytes, tally: Tally) -> None:
        servo, _ = decode_servo(payload)  # InvalidInput for the bad ones
        # what decodes goes to the real core, as is and as a replay from the past
        for sample in (servo, VALID_SERVO):
            clock["cycles"] += 1
            out = rig.cycle(sample)
            if not (np.abs(out.q_dot) <= limits.velocity * (1 + 1e-9)).all() or not np.isfinite(out.q_dot).all():
                raise AssertionError(f"command {out.q_dot} breaks the velocity limits")
            if out.kin is not None and np.linalg.norm(out.kin.J_tip_linear_spatial @ out.q_dot) > tip_max * (1 + 1e-9):
                raise AssertionError("command breaks the tip speed limit")

    def decode_only(decoder):
        return lambda payload, tally: decoder(payload)

    def status_check(payload: bytes, tally: Tally) -> None:
        # a status query's payload is ignored by the queryable; decoding it must not matter either
        unpack(payload, "status")

    started = time.perf_counter()
    results = {
        "servo_cr": _fuzz(servo_payloads, servo_check, examples),
        "leader/scale": _fuzz(st.binary(max_size=40) | values.map(msgpack.packb), decode_only(decode_scale), examples),
        "follower/mode": _fuzz(st.binary(max_size=40) | values.map(msgpack.packb), decode_only(decode_mode), examples),
        "measured": _fuzz(st.binary(max_size=300) | values.map(msgpack.packb), decode_only(decode_measured), examples),
        "status query": _fuzz(st.binary(max_size=100), status_check, examples),
    }
    summary = {key: t.as_dict() for key, t in results.items()}
    for key, t in results.items():
        print(f"{key:14s} {t.examples:6d} examples  {t.rejected:6d} rejected  {len(t.crashes)} crashes")
        for crash in t.crashes[:5]:
            print(f"    {crash}", file=sys.stderr)
    total = sum(len(t.crashes) for t in results.values())
    out = {
        "bench": "fuzz",
        "keys": summary,
        "examples": sum(t.examples for t in results.values()),
        "crashes": total,
        "core_cycles": clock["cycles"],
        "seconds": time.perf_counter() - started,
    }
    print(jsonout.dumps(out))
    return out
