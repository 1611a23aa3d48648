"""``sher-teleop bench codec``: decode and encode time of each payload kind of ``common.codec``.

For each kind (``servo_cr`` with and without an echo, ``measured`` with every reading and with
the readings refused, ``leader/measured``, ``follower/mode``, ``follower/reset``,
``leader/scale``), the codec's decode and encode of a realistic payload are timed against a
baseline measured in the same run on the same bytes: a bare ``msgpack.unpackb`` (decode) and a
bare ``msgpack.packb`` of the decoded document (encode), neither of which checks anything. The
status documents are JSON and do not go through the codec. Each figure is the best of several
rounds (the rounds of the codec and of its baseline alternate), in microseconds per call.
Last line JSON.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import msgpack

from common import codec, jsonout
from common.messages import Echo, FollowerMeasured, LeaderLatency, LeaderMeasured, ServoCr
from common.modes import Mode

SERVO = ServoCr(
    "omni-1", 1_734_400_000_000, 123_456, 5_000_000_000_000, 4_999_000_000_000, True, 0.2,
    (1.2e-5, -3.4e-6, 7.1e-6), (1.0e-5, -2.0e-5, 3.0e-6), (1.8e-3, -2.2e-3, 9.0e-4), (0.011, -0.02, 0.003),
)  # fmt: skip
ECHO = Echo(98_765, 6_000_000_000_000, 5_000_000_100_000, 5_000_000_150_000)
MEASURED = FollowerMeasured(
    98_765, 6_000_000_000_000, "adaptive-teleoperation", "following",
    (0.0012, 0.0101, -0.0034, -0.512, 0.2031), (1e-4, -2e-4, 3e-5, 1e-3, -2e-3), (0.0711, 0.0203, 0.0912),
    (-0.5012, 0.2033, 0.0011), (0.051, -0.012), 0.0524, 0.0031, 0.0152, (0.11, -0.2, 0.31, 0.001, -0.002, 0.0004),
    (True, False), (0.1, 0.0), (0.004, 0.0041), Echo(123_456, 5_000_000_000_000, 6_000_000_100_000, 6_000_000_150_000),
    "omni-1", 2, {"fbg": 2}, 1, 120.5, 3, ("tip_speed",), None, (1e-4, -2e-4, 3e-5, 1e-3, -2e-3),
)  # fmt: skip
REFUSED = dataclasses.replace(
    MEASURED, state="fault", fault="joints_stale: reading 13 ms old",
    **{n: None for n in ("q", "tip", "rot", "fs", "fs_norm", "ftip", "depth", "wrench")},
)  # fmt: skip
LEADER = LeaderMeasured(
    4_321, 5_000_000_000_000, "omni-1", True, False, 0.2, (0.0131, -0.0022, 0.0407), (0.12, -0.5, 0.03),
    (True, False), (0.1, -0.02, 0.3), LeaderLatency(0.41, 1.02, 2.3, 0.2, -0.013, math.nan), 1_734_400_000_000,
)  # fmt: skip

# kind -> (encode, decode, the encoder's argument); the decoders run on the encoder's bytes
KINDS: dict[str, tuple[Callable, Callable, object]] = {
    "servo_cr": (codec.encode_servo, codec.decode_servo, SERVO),
    "servo_cr+echo": (lambda s: codec.encode_servo(s, ECHO), codec.decode_servo, SERVO),
    "measured": (codec.encode_measured, codec.decode_measured, MEASURED),
    "measured refused": (codec.encode_measured, codec.decode_measured, REFUSED),
    "leader/measured": (codec.encode_leader_measured, codec.decode_leader_measured, LEADER),
    "follower/mode": (codec.encode_mode, codec.decode_mode, Mode.ADAPTIVE_TELEOPERATION),
    "follower/reset": (codec.encode_reset, codec.decode_reset, "checked the FBG connector"),
    "leader/scale": (codec.encode_scale, codec.decode_scale, 0.2),
}


def _us_per_call(fn: Callable, arg: object, calls: int) -> float:
    t0 = time.perf_counter_ns()
    for _ in range(calls):
        fn(arg)
    return (time.perf_counter_ns() - t0) / calls / 1e3


def _best(pairs: list[tuple[Callable, object]], calls: int, rounds: int) -> list[float]:
    """The best time per call of each (fn, arg) over ``rounds`` rounds that alternate between them."""
    best = [math.inf] * len(pairs)
    for _ in range(rounds):
        for i, (fn, arg) in enumerate(pairs):
            best[i] = min(best[i], _us_per_call(fn, arg, calls))
    return best


def _figure(x: float) -> float:
    """``x`` to 4 significant digits (a fixed number of decimals rounded a ratio of 0.004, a baseline
    preempted beside CPU hogs in the suite's few-call run, to 0)."""
    return float(f"{x:.4g}")


def main(calls: int = 20_000, rounds: int = 7) -> dict:
    unpack = lambda b: msgpack.unpackb(b, raw=False)  # noqa: E731
    kinds = {}
    for kind, (encode, decode, arg) in KINDS.items():
        payload = encode(arg)
        document = unpack(payload)
        decode_us, unpack_us, encode_us, pack_us = _best(
            [(decode, payload), (unpack, payload), (encode, arg), (msgpack.packb, document)], calls, rounds
        )
        kinds[kind] = {
            "bytes": len(payload),
            "decode_us": _figure(decode_us),
            "unpackb_us": _figure(unpack_us),
            "decode_ratio": _figure(decode_us / unpack_us),
            "encode_us": _figure(encode_us),
            "packb_us": _figure(pack_us),
            "encode_ratio": _figure(encode_us / pack_us),
        }
        k = kinds[kind]
        print(
            f"{kind:17s} {k['bytes']:4d} B  decode {decode_us:6.2f} us = {k['decode_ratio']:5.2f} x unpackb "
            f"({unpack_us:5.2f})   encode {encode_us:6.2f} us = {k['encode_ratio']:5.2f} x packb ({pack_us:5.2f})"
        )
    result = {"bench": "codec", "calls": calls, "rounds": rounds, "kinds": kinds}
    print(jsonout.dumps(result))
    return result
