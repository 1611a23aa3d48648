"""msgpack codec of every payload on the wire, with validation on decode.

Every payload is a msgpack map with ``v`` (schema version). Decoding checks types, shapes,
finiteness and bounds and raises ``InvalidInput`` (with the payload's kind and the reason);
a node counts and drops such a sample. The field names are those of docs/protocol.md.
"""

from __future__ import annotations

from typing import Any

import msgpack

from common.errors import InvalidInput
from common.messages import (
    BIG,  # noqa: F401 - as before, from here too
    LEADER_MEASURED,
    MEASURED,
    SCALE_MAX,
    SCALE_MIN,
    SCHEMA_VERSION,
    SERVO_CR,
    SERVO_ECHO,
    STATES,  # noqa: F401
    Echo,
    FollowerMeasured,
    LeaderMeasured,
    ServoCr,
    check_float,
    shown,
)
from common.modes import MODE_NAMES, Mode

MAX_PAYLOAD_BYTES = 16384  # the largest payload, a status document, is about 11 KB with every table full
MAX_SERVO_BYTES = 1024  # the largest valid servo_cr (64-character id, every integer at its bound, an echo) is 343 bytes


def unpack(payload: bytes, kind: str) -> Any:
    """Raw msgpack decode with size limits; any malformed input becomes ``InvalidInput``."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise InvalidInput(kind, f"payload must be bytes, got {type(payload).__name__}.")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InvalidInput(kind, f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}.")
    try:
        # arrays as tuples: the messages' fields are tuples, and check_vector takes a tuple of floats at once
        return msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, use_list=False)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise InvalidInput(kind, f"not valid msgpack ({type(exc).__name__}: {exc}).") from None


def _map(payload: bytes, kind: str) -> dict:
    data = unpack(payload, kind)
    if not isinstance(data, dict):
        raise InvalidInput(kind, f"payload must be a msgpack map, got {type(data).__name__}.")
    if type(data.get("v")) is not int or data["v"] != SCHEMA_VERSION:  # 3.0 == 3 in Python: not on the wire
        raise InvalidInput(kind, f"schema version {shown(data.get('v'))} is not the supported {SCHEMA_VERSION}.")
    return data


def _field(data: dict, kind: str, name: str) -> Any:
    if name not in data:
        raise InvalidInput(kind, f"field '{name}' is missing.")
    return data[name]


def _pack(data: dict) -> bytes:
    return msgpack.packb(data, use_bin_type=True)


# ----------------------------------------------------------------------------- the three streams
# Their maps, checks and fast paths are generated from the messages' declarations (common.fields).
_servo_map, _servo_build, _servo_checked, _servo_echo = (SERVO_CR.to_wire, SERVO_CR.build, SERVO_CR.from_wire,
                                                         SERVO_ECHO.from_wire)  # fmt: skip
_measured_map, _measured_fast, measured_checked = MEASURED.to_wire, MEASURED.fast, MEASURED.from_wire
_leader_map = LEADER_MEASURED.to_wire


def encode_servo(s: ServoCr, echo: Echo | None = None, t_send: int | None = None) -> bytes:
    """``servo_cr`` with an optional echo of the newest follower sample (for its latency).

    ``t_send`` (ns), taken just before sending, replaces ``s.t`` and the echo's ``t_tx``, so
    the work of building the sample does not count as network latency.
    """
    if t_send is None:
        return _pack(_servo_map(s, s.t, s.t0, echo))
    if echo is not None:
        echo = Echo(echo.seq, echo.t_origin, echo.t_rx, t_send)
    return _pack(_servo_map(s, t_send, min(s.t0, t_send), echo))


def decode_servo(payload: bytes) -> tuple[ServoCr, Echo | None]:
    """A validated ``ServoCr`` and the echo it carries (None if absent)."""
    d = _map(payload, "servo_cr")
    s = _servo_build(d)  # (ServoCr checks itself: one pass for a valid sample)
    echo = d.get("echo")
    return s or _servo_checked(d), None if echo is None else _servo_echo(echo, "servo_cr", "echo", True)


def encode_measured(m: FollowerMeasured, t_send: int | None = None) -> bytes:
    """``measured``; ``t_send`` (ns, just before sending) replaces the echo's ``t_tx``."""
    echo = m.echo if t_send is None or m.echo is None else Echo(m.echo.seq, m.echo.t_origin, m.echo.t_rx, t_send)
    return _pack(_measured_map(m, echo))


def encode_leader_measured(m: LeaderMeasured) -> bytes:
    return _pack(_leader_map(m))


def _decoder(layout, name: str):
    """The decoder of a stream's payload: the generated fast path, else the checks that convert or explain."""
    kind, fast, checked = layout.kind, layout.fast, layout.from_wire

    def decode(payload: bytes):
        d = _map(payload, kind)
        m = fast(d)
        return m if m is not None else checked(d)

    decode.__name__ = decode.__qualname__ = name
    decode.__doc__ = f"A validated ``{layout.cls.__name__}`` from a ``{kind}`` payload (else ``InvalidInput``)."
    return decode


decode_measured = _decoder(MEASURED, "decode_measured")
decode_leader_measured = _decoder(LEADER_MEASURED, "decode_leader_measured")


# ----------------------------------------------------------------------------- commands
def encode_scale(scale: float) -> bytes:
    return _pack(float(scale))


def decode_scale(payload: bytes) -> float:
    """``leader/scale``: a msgpack float in [0.01, 1]."""
    return check_float("leader/scale", "scale", unpack(payload, "leader/scale"), SCALE_MIN, SCALE_MAX)


def encode_mode(mode: Mode | str) -> bytes:
    return _pack(str(mode))


def decode_mode(payload: bytes) -> Mode:
    """``follower/mode``: a msgpack string naming one of the four modes."""
    value = unpack(payload, "follower/mode")
    if not isinstance(value, str) or value not in MODE_NAMES:
        raise InvalidInput("follower/mode", f"{shown(value, 40)} is not one of {', '.join(MODE_NAMES)}.")
    return Mode(value)


def encode_reset(note: str = "", rebias: bool = False) -> bytes:
    """A reset; ``rebias``: ask the devices that hold a bias (the Net F/T) for a new one first."""
    return _pack({"note": str(note), "rebias": True} if rebias else str(note))


def decode_reset_request(payload: bytes) -> tuple[str, bool]:
    """``follower/reset``: (the operator's note, whether a re-bias is asked for). The payload is a
    msgpack string, the note (may be empty, at most 200 printable characters), or a map with
    ``note`` (such a string, optional) and ``rebias`` (a bool, optional; no other keys)."""
    value = unpack(payload, "follower/reset")
    rebias = False
    if isinstance(value, dict):
        if not set(value) <= {"note", "rebias"} or not isinstance(value.get("rebias", False), bool):
            raise InvalidInput("follower/reset", f"{shown(value, 60)} must map 'note' to a string, 'rebias' to a bool.")
        value, rebias = value.get("note", ""), value.get("rebias", False)
    if not isinstance(value, str) or len(value) > 200 or not value.isprintable():
        raise InvalidInput("follower/reset", f"{shown(value, 40)} must be a printable string of at most 200 chars.")
    return value, rebias


def decode_reset(payload: bytes) -> str:
    """``follower/reset``'s note (``decode_reset_request``)."""
    return decode_reset_request(payload)[0]


__all__ = [
    "decode_leader_measured",
    "decode_measured",
    "decode_mode",
    "decode_reset",
    "decode_reset_request",
    "decode_scale",
    "decode_servo",
    "encode_leader_measured",
    "encode_measured",
    "encode_mode",
    "encode_reset",
    "encode_scale",
    "encode_servo",
    "unpack",
]
