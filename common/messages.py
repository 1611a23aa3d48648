"""Messages on the wire as frozen, validated dataclasses.

A message object that exists is valid: construction checks types, shapes, finiteness and
physical bounds and raises ``InvalidInput`` with the reason otherwise. The msgpack codec
(``common.codec``) builds these objects, so a decoded sample is checked by the same code.
Units are SI (m, rad, s); times are sender monotonic nanoseconds.
"""

from __future__ import annotations

import math
import reprlib
from dataclasses import dataclass

from common.errors import InvalidInput
from common.keys import ID_PATTERN

SCHEMA_VERSION = 3  # 3: each leader's scale, mode and reset requests on the sender's own key (docs/protocol.md);
# 2: measured carries null for a reading refused this cycle (no NaN on the wire); servo_cr, leader/measured
# and the leader's status keyed by the leader id, t0 required
SCALE_MIN, SCALE_MAX = 0.01, 1.0
MAX_INCREMENT_M = 0.01  # one sample never carries more than 10 mm of motion
MAX_CUMULATIVE_M = 0.5  # far beyond the robot's workspace
MAX_ROTATION_RAD = math.pi + 1e-6  # rotation vectors from a logarithm have norm <= pi
MAX_INT = 2**63 - 1
MAX_EPOCH = 2**53  # epochs count from a millisecond wall clock: one reaches 2^53 in 285,000 years
MAX_TIME_NS = 2**62  # a monotonic clock in ns reaches 2^62 after 146 years of uptime
MAX_ID_LENGTH = 64
MAX_FAULT_CHARS = 512  # a fault's text in measured (a longer one is cut to this: see ``bounded_fault``)


_SHOWN = reprlib.Repr()  # (keyword arguments from Python 3.12 only)
_SHOWN.maxlevel, _SHOWN.maxstring, _SHOWN.maxother = 2, 40, 40
_SHOWN.maxlist = _SHOWN.maxdict = _SHOWN.maxtuple = 4


def shown(value: object, limit: int = 40) -> str:
    """An untrusted value as a refusal may quote it: bounded in depth and length, never raising
    (``repr`` of a list nested 1000 deep, 1001 bytes of msgpack, raised RecursionError)."""
    try:
        return _SHOWN.repr(value)[:limit]
    except Exception:  # noqa: BLE001 - whatever a crafted object's repr does
        return f"<{type(value).__name__}>"


def bounded_fault(text: str | None) -> str | None:
    """A fault's text as ``measured`` carries it: cut to ``MAX_FAULT_CHARS`` with an ellipsis (a
    longer one, e.g. several devices' faults joined, made every sample undecodable)."""
    if text is None or len(text) <= MAX_FAULT_CHARS:
        return text
    return text[: MAX_FAULT_CHARS - 3] + "..."


def check_vector(kind: str, name: str, value: object, n: int, bound: float) -> tuple[float, ...]:
    """A tuple of ``n`` finite floats whose Euclidean norm is at most ``bound``."""
    if floats_ok(value, n, bound):  # fast path (every decoded sample, every sample the leader core builds)
        return value
    if not isinstance(value, (tuple, list)) or len(value) != n:
        raise InvalidInput(kind, f"'{name}' must be a list of {n} numbers, got {shown(value, 80)}.")
    out = []
    for x in value:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise InvalidInput(kind, f"'{name}' must hold numbers, got {shown(x, 40)}.")
        x = float(x)
        if not math.isfinite(x):
            raise InvalidInput(kind, f"'{name}' holds a non-finite value ({x}).")
        out.append(x)
    norm = math.hypot(*out)  # as the fast path: no overflow of the squares' sum for large values
    if norm > bound:
        raise InvalidInput(kind, f"'{name}' has norm {norm:.6g}, above the bound {bound:.6g}.")
    return tuple(out)


def floats_ok(value: object, n: int, bound: float) -> bool:
    """``check_vector``'s test for a value that needs no conversion (a tuple of ``n`` floats), without
    its messages: True when ``check_vector`` would return it unchanged. The fast paths of the
    decoders and of the messages' own checks use it; anything else takes the checks that explain."""
    if value.__class__ is not tuple or len(value) != n:
        return False
    for x in value:  # (a loop: twice as fast as counting the types for these 2-6 elements)
        if x.__class__ is not float:
            return False
    norm = math.hypot(*value)  # a NaN or inf makes it NaN or inf (hypot(nan, inf) is inf): refused here
    return norm <= bound and norm < math.inf


_VALID_IDS: set[str] = set()  # ids that passed check_id (bounded: a flood of new ids is checked each time)


def id_ok(value: object) -> bool:
    """``check_id``'s test, remembered for the first 1024 valid ids."""
    if value.__class__ is not str:
        return False
    if value in _VALID_IDS:
        return True
    if ID_PATTERN.fullmatch(value) is None:
        return False
    if len(_VALID_IDS) < 1024:
        _VALID_IDS.add(value)
    return True


def check_int(kind: str, name: str, value: object, low: int = 0, high: int = MAX_INT) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInput(kind, f"'{name}' must be an integer, got {shown(value, 40)}.")
    if not low <= value <= high:
        raise InvalidInput(kind, f"'{name}' = {value} is outside [{low}, {high}].")
    return value


def check_float(kind: str, name: str, value: object, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidInput(kind, f"'{name}' must be a number, got {shown(value, 40)}.")
    value = float(value)
    if not (math.isfinite(value) and low <= value <= high):
        raise InvalidInput(kind, f"'{name}' = {value} is outside [{low}, {high}].")
    return value


def check_bool(kind: str, name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise InvalidInput(kind, f"'{name}' must be true or false, got {shown(value, 40)}.")
    return value


def check_id(kind: str, name: str, value: object) -> str:
    """A leader id as docs/protocol.md has it (the keys' alphabet: no space, '/', wildcard or look-alike)."""
    if value.__class__ is not str or not ID_PATTERN.fullmatch(value):
        raise InvalidInput(kind, f"'{name}' must be 1-{MAX_ID_LENGTH} letters, digits, '-' or '_'.")
    return value


@dataclass(frozen=True, slots=True)
class ServoCr:
    """``sher/<robot>/servo_cr/<leader>``: one scaled pose increment from the leader (CRTK servo_cr).

    ``dp``/``dr`` are this sample's translation (m) and rotation vector (rad) in the
    follower's spatial frame {S}; ``cp``/``cr`` are the cumulative increment since the epoch
    began (``cr`` the rotation vector of the composed rotation). The follower tracks the
    cumulative value, so a lost sample loses no motion and a duplicate adds none. ``t0`` is
    the sender time at which this epoch was engaged.
    """

    leader: str
    epoch: int
    seq: int
    t: int  # ns, sender monotonic clock
    t0: int  # ns, sender time of the engage that began this epoch
    engaged: bool
    scale: float
    dp: tuple[float, float, float]
    dr: tuple[float, float, float]
    cp: tuple[float, float, float]
    cr: tuple[float, float, float]
    v: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if not self.plainly_valid():
            self.check()

    def plainly_valid(self) -> bool:
        """Every valid sample, decoded or built by the leader, in one test without conversion or message:
        True only where ``check`` would pass and change nothing (tests/test_messages.py tries it)."""
        t = self.t
        return (
            self.v == SCHEMA_VERSION and id_ok(self.leader)
            and self.epoch.__class__ is int and 0 <= self.epoch <= MAX_EPOCH
            and self.seq.__class__ is int and 0 <= self.seq <= MAX_INT
            and t.__class__ is int and 0 <= t <= MAX_TIME_NS and self.t0.__class__ is int and 0 <= self.t0 <= t
            and self.engaged.__class__ is bool
            and self.scale.__class__ is float and SCALE_MIN <= self.scale <= SCALE_MAX
            and ServoCr.motion_ok(self.dp, self.dr, self.cp, self.cr)
        )  # fmt: skip

    @staticmethod
    def motion_ok(dp: object, dr: object, cp: object, cr: object) -> bool:
        """The increments and the cumulative motion are tuples of 3 floats within what one sample
        may carry (``check``'s bounds; the leader's core tests its motion with it before sending)."""
        return (floats_ok(dp, 3, MAX_INCREMENT_M) and floats_ok(dr, 3, MAX_ROTATION_RAD)
                and floats_ok(cp, 3, MAX_CUMULATIVE_M) and floats_ok(cr, 3, MAX_ROTATION_RAD))  # fmt: skip

    def check(self) -> None:
        """Every field's check, with the reason of a refusal; numbers given as ints or lists are converted."""
        k = "servo_cr"
        if self.v != SCHEMA_VERSION:
            raise InvalidInput(k, f"schema version {shown(self.v)} is not the supported {SCHEMA_VERSION}.")
        check_id(k, "leader", self.leader)
        check_int(k, "epoch", self.epoch, high=MAX_EPOCH)
        check_int(k, "seq", self.seq)
        check_int(k, "t", self.t, high=MAX_TIME_NS)
        check_int(k, "t0", self.t0, high=self.t if isinstance(self.t, int) else MAX_TIME_NS)
        check_bool(k, "engaged", self.engaged)
        object.__setattr__(self, "scale", check_float(k, "scale", self.scale, SCALE_MIN, SCALE_MAX))
        object.__setattr__(self, "dp", check_vector(k, "dp", self.dp, 3, MAX_INCREMENT_M))
        object.__setattr__(self, "dr", check_vector(k, "dr", self.dr, 3, MAX_ROTATION_RAD))
        object.__setattr__(self, "cp", check_vector(k, "cp", self.cp, 3, MAX_CUMULATIVE_M))
        object.__setattr__(self, "cr", check_vector(k, "cr", self.cr, 3, MAX_ROTATION_RAD))


@dataclass(frozen=True, slots=True)
class OutOfOrder:
    """What the follower's link saw of the followed stream (``leader``, ``epoch``) that the
    core, which takes the newest sample per cycle, cannot: ``count`` samples since it began to
    be followed arrived far below the newest seq, or with a seen seq and other
    content; ``seq``/``t`` are the newest of them, ``why`` says which of the two."""

    leader: str
    epoch: int
    count: int
    seq: int
    t: int
    why: str


@dataclass(frozen=True, slots=True)
class Echo:
    """The receiver's echo of the newest sample it took from the other side.

    ``t_origin`` is that sample's send time on the *sender's* clock, ``t_rx`` and ``t_tx``
    the receiver's receive time and the send time of the message carrying the echo, on the
    receiver's clock (all monotonic ns). With the time ``t_back`` at which the echo comes
    back: rtt = (t_back - t_origin) - (t_tx - t_rx), offset = ((t_rx - t_origin) + (t_tx - t_back)) / 2.
    """

    seq: int
    t_origin: int
    t_rx: int
    t_tx: int


@dataclass(frozen=True, slots=True)
class FollowerMeasured:
    """``sher/<robot>/measured``: the follower's state, published every cycle.

    A field read from a sensor is None (null on the wire) when that reading was refused
    this cycle: ``q``, ``tip``, ``rot`` (joints), ``fs``, ``fs_norm``, ``ftip``, ``depth``
    (FBG), ``wrench`` (handle sensor). Nothing on the wire is ever NaN.
    """

    seq: int
    t: int  # ns, follower monotonic clock
    mode: str
    state: str
    q: tuple[float, ...] | None  # 5 joint positions (m, m, m, rad, rad)
    q_dot: tuple[float, ...]  # 5 commanded joint rates
    tip: tuple[float, float, float] | None  # m, tip position in {S}
    rot: tuple[float, float, float] | None  # rad, rotation vector of R_spatial_body
    fs: tuple[float, float] | None  # N, sclera force x, y in {B}
    fs_norm: float | None  # N
    ftip: float | None  # N
    depth: float | None  # m
    wrench: tuple[float, ...] | None  # 6: handle force (N) and torque (Nm) in {B}
    adaptive: tuple[bool, bool]
    f_des: tuple[float, float]  # N, desired sclera force of the adaptive controller
    alpha: tuple[float, float]  # m/N, compliance estimate
    echo: Echo | None  # of the newest leader sample taken
    leader: str | None  # leader holding the engagement
    rejected: int  # all rejected inputs since start
    rejects: dict[str, int] | None  # by kind; None: not carried by this sample (unchanged since the last that was)
    lost: int  # servo_cr samples lost on the way (sequence gaps)
    cycle_us: float  # compute time of the last cycle
    misses: int  # deadline misses of the loop since start
    active: tuple[str, ...]  # QP limits active in the last cycle
    fault: str | None
    q_dot_applied: tuple[float, ...] | None = None  # 5 joint rates the backend applied (its clipping); None: none sent


@dataclass(frozen=True, slots=True)
class LeaderLatency:
    """Sliding-window latency figures of one node, ms (NaN before any sample)."""

    rtt_p50: float
    rtt_p99: float
    rtt_max: float
    one_way_p50: float
    offset: float  # remote clock minus local clock
    loss_pct: float  # of the other side's samples, in the window


@dataclass(frozen=True, slots=True)
class LeaderMeasured:
    """``sher/<robot>/leader/measured``: the leader's device and link state (about 100 Hz)."""

    seq: int
    t: int  # ns, leader monotonic clock
    leader: str
    engaged: bool
    clutch: bool
    scale: float
    p_device: tuple[float, float, float]  # m, stylus position in the device frame
    rot_device: tuple[float, float, float]  # rad, stylus rotation vector in the device frame
    buttons: tuple[bool, bool]
    haptic: tuple[float, float, float]  # N, force sent to the device, device frame
    latency: LeaderLatency
    epoch: int
