"""msgpack codec of every payload on the wire, with validation on decode.

Every payload is a msgpack map with ``v`` (schema version). Decoding checks types, shapes,
finiteness and bounds and raises ``InvalidInput`` (with the payload's kind and the reason);
a node counts and drops such a sample. The field names are those of docs/protocol.md.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

from common.errors import InvalidInput
from common.messages import (
    MAX_FAULT_CHARS,
    MAX_INT,
    MAX_TIME_NS,
    SCALE_MAX,
    SCALE_MIN,
    SCHEMA_VERSION,
    Echo,
    FollowerMeasured,
    LeaderLatency,
    LeaderMeasured,
    ServoCr,
    check_bool,
    check_float,
    check_id,
    check_int,
    check_vector,
    floats_ok,
    id_ok,
    shown,
)
from common.modes import MODE_NAMES, Mode

MAX_PAYLOAD_BYTES = 16384  # the largest payload, a status document, is about 11 KB with every table full
MAX_SERVO_BYTES = 1024  # the largest valid servo_cr (64-character id, every integer at its bound, an echo) is 343 bytes
STATES = ("idle", "following", "hold", "fault")
BIG = 1e6  # generous bound for monitored quantities (they are checked for finiteness)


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


# ----------------------------------------------------------------------------- echo
def _echo_to_wire(echo: Echo | None, origin_name: str) -> dict | None:
    if echo is None:
        return None
    return {"seq": echo.seq, origin_name: echo.t_origin, "t_rx": echo.t_rx, "t_tx": echo.t_tx}


def _echo_from_wire(value: Any, kind: str, origin_name: str) -> Echo | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise InvalidInput(kind, "'echo' must be a map or nil.")
    try:
        seq, t_origin, t_rx, t_tx = value["seq"], value[origin_name], value["t_rx"], value["t_tx"]
    except KeyError:
        pass
    else:  # every valid echo: one test, no message
        if (seq.__class__ is int and t_origin.__class__ is int and t_rx.__class__ is int and t_tx.__class__ is int
                and 0 <= seq <= MAX_INT and 0 <= t_origin <= MAX_TIME_NS and 0 <= t_rx <= MAX_TIME_NS
                and 0 <= t_tx <= MAX_TIME_NS):  # fmt: skip
            return Echo(seq, t_origin, t_rx, t_tx)
    return Echo(  # its times are at most 2^62, as every time on the wire
        seq=check_int(kind, "echo.seq", _field(value, kind, "seq")),
        t_origin=check_int(kind, f"echo.{origin_name}", _field(value, kind, origin_name), high=MAX_TIME_NS),
        t_rx=check_int(kind, "echo.t_rx", _field(value, kind, "t_rx"), high=MAX_TIME_NS),
        t_tx=check_int(kind, "echo.t_tx", _field(value, kind, "t_tx"), high=MAX_TIME_NS),
    )


# ----------------------------------------------------------------------------- servo_cr
def encode_servo(s: ServoCr, echo: Echo | None = None, t_send: int | None = None) -> bytes:
    """``servo_cr`` with an optional echo of the newest follower sample (for its latency).

    ``t_send`` (ns), taken just before sending, replaces ``s.t`` and the echo's ``t_tx``, so
    the work of building the sample does not count as network latency.
    """
    if t_send is not None:
        s_t = t_send
        echo = echo if echo is None else Echo(echo.seq, echo.t_origin, echo.t_rx, t_send)
    else:
        s_t = s.t
    return _pack(
        {
            "v": s.v, "leader": s.leader, "epoch": s.epoch, "seq": s.seq, "t": s_t, "t0": min(s.t0, s_t),
            "engaged": s.engaged, "scale": s.scale, "dp": list(s.dp), "dr": list(s.dr),
            "cp": list(s.cp), "cr": list(s.cr), "echo": _echo_to_wire(echo, "t_follower"),
        }
    )  # fmt: skip


def decode_servo(payload: bytes) -> tuple[ServoCr, Echo | None]:
    """A validated ``ServoCr`` and the echo it carries (None if absent)."""
    k = "servo_cr"
    d = _map(payload, k)
    try:  # every field there (ServoCr checks them): no per-field lookup with its message
        s = ServoCr(d["leader"], d["epoch"], d["seq"], d["t"], d["t0"], d["engaged"], d["scale"], d["dp"], d["dr"],
                    d["cp"], d["cr"])  # fmt: skip
    except KeyError:
        pass
    else:
        return s, _echo_from_wire(d.get("echo"), k, "t_follower")
    names = ("leader", "epoch", "seq", "t", "t0", "engaged", "scale", "dp", "dr", "cp", "cr")
    values = {n: _field(d, k, n) for n in names}
    return ServoCr(**values), _echo_from_wire(d.get("echo"), k, "t_follower")


# ----------------------------------------------------------------------------- measured
def encode_measured(m: FollowerMeasured, t_send: int | None = None) -> bytes:
    """``measured``; ``t_send`` (ns, just before sending) replaces the echo's ``t_tx``."""
    echo = m.echo if t_send is None or m.echo is None else Echo(m.echo.seq, m.echo.t_origin, m.echo.t_rx, t_send)
    data = {
            "v": SCHEMA_VERSION, "seq": m.seq, "t": m.t, "mode": m.mode, "state": m.state,
            "q": _list(m.q), "q_dot": list(m.q_dot), "tip": _list(m.tip), "rot": _list(m.rot),
            "fs": _list(m.fs), "fs_norm": m.fs_norm, "ftip": m.ftip, "depth": m.depth,
            "wrench": _list(m.wrench), "adaptive": list(m.adaptive), "f_des": list(m.f_des),
            "alpha": list(m.alpha), "echo": _echo_to_wire(echo, "t_leader"), "leader": m.leader,
            "rejected": m.rejected, "lost": m.lost, "cycle_us": m.cycle_us,
            "misses": m.misses, "active": list(m.active), "fault": m.fault, "q_dot_applied": _list(m.q_dot_applied),
        }  # fmt: skip
    if m.rejects is not None:  # carried when it changed, and at 10 Hz (docs/protocol.md)
        data["rejects"] = m.rejects
    return _pack(data)


def _list(value: tuple | None) -> list | None:
    return None if value is None else list(value)


def _nullable(check, kind: str, name: str, value: Any, *args):
    """A reading's field: null when the reading was refused, else checked as usual."""
    return None if value is None else check(kind, name, value, *args)


def _bools(kind: str, name: str, value: Any, n: int) -> tuple[bool, ...]:
    if not isinstance(value, tuple) or len(value) != n or not all(isinstance(b, bool) for b in value):
        raise InvalidInput(kind, f"'{name}' must be a list of {n} booleans.")
    return value


def _optional_str(kind: str, name: str, value: Any) -> str | None:
    if value is not None and (not isinstance(value, str) or len(value) > MAX_FAULT_CHARS):
        raise InvalidInput(kind, f"'{name}' must be a string (at most {MAX_FAULT_CHARS} characters) or nil.")
    return value


_ABSENT = object()


def _vector_or_none(value: Any, n: int, bound: float) -> bool:
    return value is None or floats_ok(value, n, bound)


def _number_or_none(value: Any, low: float, high: float) -> bool:
    return value is None or (value.__class__ is float and low <= value <= high)


def _count(value: Any) -> bool:
    return value.__class__ is int and 0 <= value <= MAX_INT


def _measured_fast(d: dict) -> FollowerMeasured | None:
    """Every valid ``measured`` whose fields need no conversion, checked in one pass without messages;
    None for anything else (``decode_measured``'s checks then convert or say what is wrong)."""
    try:
        seq, t, mode, state = d["seq"], d["t"], d["mode"], d["state"]
        q, tip, rot, fs = d["q"], d["tip"], d["rot"], d["fs"]
        fs_norm, ftip, depth, wrench, adaptive = d["fs_norm"], d["ftip"], d["depth"], d["wrench"], d["adaptive"]
        echo, rejected, rejects = d["echo"], d["rejected"], d.get("rejects", _ABSENT)
        q_dot, f_des, alpha, lost, cycle_us, misses, active, fault, leader, applied = (
            d["q_dot"], d["f_des"], d["alpha"], d["lost"], d["cycle_us"], d["misses"], d["active"], d["fault"],
            d["leader"], d["q_dot_applied"])  # fmt: skip
    except KeyError:
        return None
    ok = (
        _count(seq) and _count(t) and _count(rejected) and _count(lost) and _count(misses)
        and mode.__class__ is str and mode in MODE_NAMES and state.__class__ is str and state in STATES
        and _vector_or_none(q, 5, BIG) and floats_ok(q_dot, 5, BIG) and _vector_or_none(applied, 5, BIG)
        and _vector_or_none(tip, 3, BIG) and _vector_or_none(rot, 3, 4.0) and _vector_or_none(fs, 2, BIG)
        and _number_or_none(fs_norm, 0.0, BIG) and _number_or_none(ftip, -BIG, BIG)
        and _number_or_none(depth, -BIG, BIG) and _vector_or_none(wrench, 6, BIG)
        and adaptive.__class__ is tuple and len(adaptive) == 2 and adaptive[0].__class__ is bool
        and adaptive[1].__class__ is bool and floats_ok(f_des, 2, BIG) and floats_ok(alpha, 2, BIG)
        and cycle_us.__class__ is float and 0.0 <= cycle_us <= BIG
        and active.__class__ is tuple and all(a.__class__ is str for a in active)
        and (fault is None or (fault.__class__ is str and len(fault) <= MAX_FAULT_CHARS))
        and (leader is None or id_ok(leader))
        and (rejects is _ABSENT or (rejects.__class__ is dict and all(
            k.__class__ is str and v.__class__ is int and 0 <= v <= MAX_INT for k, v in rejects.items())))
    )  # fmt: skip
    if not ok:
        return None
    try:
        echo = _echo_from_wire(echo, "measured", "t_leader")
    except InvalidInput:
        return None
    return FollowerMeasured(seq, t, mode, state, q, q_dot, tip, rot, fs, fs_norm, ftip, depth, wrench, adaptive,
                            f_des, alpha, echo, leader, rejected,
                            None if rejects is _ABSENT else dict(rejects), lost, cycle_us, misses, active, fault,
                            applied)  # fmt: skip


def decode_measured(payload: bytes) -> FollowerMeasured:
    d = _map(payload, "measured")
    fast = _measured_fast(d)
    return fast if fast is not None else measured_checked(d)


def measured_checked(d: dict) -> FollowerMeasured:
    """``measured`` from its map, every field checked with the reason of a refusal (converting ints and
    defaults where the protocol allows them)."""
    k = "measured"
    f = lambda name: _field(d, k, name)  # noqa: E731
    mode, state = f("mode"), f("state")
    if mode not in MODE_NAMES:
        raise InvalidInput(k, f"'mode' {mode!r} is not one of {', '.join(MODE_NAMES)}.")
    if state not in STATES:
        raise InvalidInput(k, f"'state' {state!r} is not one of {', '.join(STATES)}.")
    rejects = d.get("rejects", _ABSENT)  # absent: not carried by this sample (unchanged, docs/protocol.md)
    counts_ok = (
        rejects is _ABSENT
        or isinstance(rejects, dict)
        and all(type(k) is str and type(v) is int and 0 <= v <= MAX_INT for k, v in rejects.items())
    )  # string keys: msgpack's bin keys pass strict_map_key
    if not counts_ok:
        raise InvalidInput(k, "'rejects' must map kinds to counts.")
    active = d.get("active", ())
    if not isinstance(active, tuple) or not all(isinstance(a, str) for a in active):
        raise InvalidInput(k, "'active' must be a list of strings.")
    leader = d.get("leader")
    if leader is not None:
        check_id(k, "leader", leader)
    return FollowerMeasured(
        seq=check_int(k, "seq", f("seq")),
        t=check_int(k, "t", f("t")),
        mode=mode,
        state=state,
        q=_nullable(check_vector, k, "q", f("q"), 5, BIG),
        q_dot=check_vector(k, "q_dot", d.get("q_dot", [0.0] * 5), 5, BIG),
        q_dot_applied=_nullable(check_vector, k, "q_dot_applied", d.get("q_dot_applied"), 5, BIG),
        tip=_nullable(check_vector, k, "tip", f("tip"), 3, BIG),
        rot=_nullable(check_vector, k, "rot", f("rot"), 3, 4.0),
        fs=_nullable(check_vector, k, "fs", f("fs"), 2, BIG),
        fs_norm=_nullable(check_float, k, "fs_norm", f("fs_norm"), 0.0, BIG),
        ftip=_nullable(check_float, k, "ftip", f("ftip"), -BIG, BIG),
        depth=_nullable(check_float, k, "depth", f("depth"), -BIG, BIG),
        wrench=_nullable(check_vector, k, "wrench", f("wrench"), 6, BIG),
        adaptive=_bools(k, "adaptive", f("adaptive"), 2),
        f_des=check_vector(k, "f_des", d.get("f_des", [0.0, 0.0]), 2, BIG),
        alpha=check_vector(k, "alpha", d.get("alpha", [0.0, 0.0]), 2, BIG),
        echo=_echo_from_wire(f("echo"), k, "t_leader"),
        leader=leader,
        rejected=check_int(k, "rejected", f("rejected")),
        rejects=None if rejects is _ABSENT else dict(rejects),
        lost=check_int(k, "lost", d.get("lost", 0)),
        cycle_us=check_float(k, "cycle_us", d.get("cycle_us", 0.0), 0.0, BIG),
        misses=check_int(k, "misses", d.get("misses", 0)),
        active=tuple(active),
        fault=_optional_str(k, "fault", d.get("fault")),
    )


# ----------------------------------------------------------------------------- leader/measured
def encode_leader_measured(m: LeaderMeasured) -> bytes:
    lat = m.latency
    return _pack(
        {
            "v": SCHEMA_VERSION, "seq": m.seq, "t": m.t, "leader": m.leader, "engaged": m.engaged,
            "clutch": m.clutch, "scale": m.scale, "epoch": m.epoch, "p_device": list(m.p_device),
            "rot_device": list(m.rot_device), "buttons": list(m.buttons), "haptic": list(m.haptic),
            "latency": {
                "rtt_p50_ms": lat.rtt_p50, "rtt_p99_ms": lat.rtt_p99, "rtt_max_ms": lat.rtt_max,
                "one_way_p50_ms": lat.one_way_p50, "offset_ms": lat.offset, "loss_pct": lat.loss_pct,
            },
        }
    )  # fmt: skip


def _float_or_nan(kind: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidInput(kind, f"'{name}' must be a number.")
    value = float(value)
    if math.isinf(value):
        raise InvalidInput(kind, f"'{name}' is infinite.")
    return value


def decode_leader_measured(payload: bytes) -> LeaderMeasured:
    k = "leader/measured"
    d = _map(payload, k)
    f = lambda name: _field(d, k, name)  # noqa: E731
    lat = f("latency")
    if not isinstance(lat, dict):
        raise InvalidInput(k, "'latency' must be a map.")
    g = lambda name: _float_or_nan(k, f"latency.{name}", _field(lat, k, name))  # noqa: E731
    return LeaderMeasured(
        seq=check_int(k, "seq", f("seq")),
        t=check_int(k, "t", f("t")),
        leader=check_id(k, "leader", f("leader")),
        engaged=check_bool(k, "engaged", f("engaged")),
        clutch=check_bool(k, "clutch", f("clutch")),
        scale=check_float(k, "scale", f("scale"), SCALE_MIN, SCALE_MAX),
        epoch=check_int(k, "epoch", f("epoch")),
        p_device=check_vector(k, "p_device", f("p_device"), 3, BIG),
        rot_device=check_vector(k, "rot_device", f("rot_device"), 3, 4.0),
        buttons=_bools(k, "buttons", f("buttons"), 2),
        haptic=check_vector(k, "haptic", f("haptic"), 3, BIG),
        latency=LeaderLatency(
            rtt_p50=g("rtt_p50_ms"), rtt_p99=g("rtt_p99_ms"), rtt_max=g("rtt_max_ms"),
            one_way_p50=g("one_way_p50_ms"), offset=g("offset_ms"), loss_pct=g("loss_pct"),
        ),
    )  # fmt: skip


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
