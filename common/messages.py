"""Messages on the wire as frozen, validated dataclasses.

A message object that exists is valid: construction checks types, shapes, finiteness and
physical bounds and raises ``InvalidInput`` with the reason otherwise. The msgpack codec
(``common.codec``) builds these objects, so a decoded sample is checked by the same code.
Units are SI (m, rad, s); times are sender monotonic nanoseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.errors import InvalidInput
from common.fields import (  # noqa: F401 - the checks, importable from here as before
    MAX_ID_LENGTH,
    MAX_INT,
    MAX_TIME_NS,
    Layout,
    Wire,
    check_bool,
    check_float,
    check_id,
    check_int,
    check_vector,
    choice,
    columns,
    counts,
    flag,
    flags,
    floats_ok,
    id_ok,
    ident,
    integer,
    names,
    nested,
    number,
    shown,
    statistic,
    text,
    vector,
    wire,
)
from common.modes import MODE_NAMES

SCHEMA_VERSION = 3  # 3: each leader's scale, mode and reset requests on the sender's own key (docs/protocol.md);
# 2: measured carries null for a reading refused this cycle (no NaN on the wire); servo_cr, leader/measured
# and the leader's status keyed by the leader id, t0 required
SCALE_MIN, SCALE_MAX = 0.01, 1.0
MAX_INCREMENT_M = 0.01  # one sample never carries more than 10 mm of motion
MAX_CUMULATIVE_M = 0.5  # far beyond the robot's workspace
MAX_ROTATION_RAD = math.pi + 1e-6  # rotation vectors from a logarithm have norm <= pi
MAX_EPOCH = 2**53  # epochs count from a millisecond wall clock: one reaches 2^53 in 285,000 years
MAX_FAULT_CHARS = 512  # a fault's text in measured (a longer one is cut to this: see ``bounded_fault``)
STATES = ("idle", "following", "hold", "fault")
BIG = 1e6  # generous bound for monitored quantities (they are checked for finiteness)
AXES3 = ("x", "y", "z")
JOINT_NAMES = ("x", "y", "z", "rotation", "tilt")  # the robot model's joints (common.kinematics checks the URDF)
JOINTS = (("x", "m"), ("y", "m"), ("z", "m"), ("rot", "rad"), ("tilt", "rad"))  # (recording name, unit)
WRENCH = (("fx", "N"), ("fy", "N"), ("fz", "N"), ("tx", "Nm"), ("ty", "Nm"), ("tz", "Nm"))


def bounded_fault(text: str | None) -> str | None:
    """A fault's text as ``measured`` carries it: cut to ``MAX_FAULT_CHARS`` with an ellipsis (a
    longer one, e.g. several devices' faults joined, made every sample undecodable)."""
    if text is None or len(text) <= MAX_FAULT_CHARS:
        return text
    return text[: MAX_FAULT_CHARS - 3] + "..."


JOINT_RATES = tuple((j, f"{u}_s") for j, u in JOINTS)


@dataclass(frozen=True, slots=True)
class ServoCr:
    """``sher/<robot>/servo_cr/<leader>``: one scaled pose increment from the leader (CRTK servo_cr).

    ``dp``/``dr`` are this sample's translation (m) and rotation vector (rad) in the
    follower's spatial frame {S}; ``cp``/``cr`` are the cumulative increment since the epoch
    began (``cr`` the rotation vector of the composed rotation). The follower tracks the
    cumulative value, so a lost sample loses no motion and a duplicate adds none. ``t0`` is
    the sender time at which this epoch was engaged.
    """

    leader: str = wire(
        ident(),
        "the sender's leader id, equal to the key's last segment (else the sample is dropped, `wire:leader_mismatch`)",
        columns=("leader_id",),
    )
    epoch: int = wire(
        integer(MAX_EPOCH),
        "engage epoch: a new, larger number on every engage and clutch release, "
        "at most 2^53 (start from the wall clock in ms)",
        columns=("leader_epoch",),
    )
    seq: int = wire(integer(), "sequence number, +1 per sample (over the sender's whole run)", columns=("leader_seq",))
    t: int = wire(
        integer(MAX_TIME_NS),
        "sender monotonic time at which the sample was sent (at most 2^62)",
        "ns",
        columns=("leader_t_s",),
        cell="{x} / 1e9",
    )
    t0: int = wire(
        integer(MAX_TIME_NS),
        "sender time at which this epoch began (at most `t`)",
        "ns",
        unrecorded="the epoch's engage time: leader_epoch and leader_t_s place the sample",
    )
    engaged: bool = wire(
        flag(),
        "operator present and not clutched: motion is to be followed",
        columns=("leader_engaged",),
        cell="int({x})",
    )
    scale: float = wire(number(SCALE_MIN, SCALE_MAX), "motion scale in effect, [0.01, 1]", columns=("scale",))
    dp: tuple[float, float, float] = wire(
        vector(3, MAX_INCREMENT_M),
        "translation of this sample, in `{S}` (norm at most 0.01)",
        "m",
        columns=columns("dp_{}_m", AXES3),
    )
    dr: tuple[float, float, float] = wire(
        vector(3, MAX_ROTATION_RAD),
        "rotation vector of this sample, in `{S}`",
        "rad",
        unrecorded="the rotation is recorded cumulative (cr_*)",
    )
    cp: tuple[float, float, float] = wire(
        vector(3, MAX_CUMULATIVE_M),
        "cumulative translation since the epoch began, in `{S}` (norm at most 0.5)",
        "m",
        columns=columns("cp_{}_m", AXES3),
    )
    cr: tuple[float, float, float] = wire(
        vector(3, MAX_ROTATION_RAD),
        "rotation vector of the cumulative rotation since the epoch began, in `{S}` (norm at most π)",
        "rad",
        columns=columns("cr_{}_rad", AXES3),
    )
    v: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if not self.plainly_valid():
            self.check()

    def plainly_valid(self) -> bool:
        """Every valid sample, decoded or built by the leader, in one test without conversion or message:
        True only where ``check`` would pass and change nothing (tests/test_messages.py tries it)."""
        return self.v == SCHEMA_VERSION and _servo_fields_ok(self) and self.t0 <= self.t

    @staticmethod
    def motion_ok(dp: object, dr: object, cp: object, cr: object) -> bool:
        """The increments and the cumulative motion are tuples of 3 floats within what one sample
        may carry (``check``'s bounds; the leader's core tests its motion with it before sending)."""
        return _servo_motion_ok(dp, dr, cp, cr)

    def check(self) -> None:
        """Every field's check, with the reason of a refusal; numbers given as ints or lists are converted."""
        k = "servo_cr"
        if self.v != SCHEMA_VERSION:
            raise InvalidInput(k, f"schema version {shown(self.v)} is not the supported {SCHEMA_VERSION}.")
        for e in SERVO_CR.own:
            object.__setattr__(self, e.name, e.spec.kind.check(k, e.key, getattr(self, e.name)))
        if self.t0 > self.t:
            raise InvalidInput(k, f"'t0' = {self.t0} is outside [0, {self.t}].")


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
    On the wire ``t_origin`` is named for the clock it is on (``t_follower`` in ``servo_cr``,
    ``t_leader`` in ``measured``).
    """

    seq: int = wire(integer(), "the echoed sample's seq")
    t_origin: int = wire(integer(MAX_TIME_NS), "the echoed sample's t (sender clock)", "ns")
    t_rx: int = wire(integer(MAX_TIME_NS), "when the receiver took it (receiver clock)", "ns")
    t_tx: int = wire(integer(MAX_TIME_NS), "when the message carrying the echo was sent (receiver clock)", "ns")


@dataclass(frozen=True, slots=True)
class FollowerMeasured:
    """``sher/<robot>/measured``: the follower's state, published every cycle.

    A field read from a sensor is None (null on the wire) when that reading was refused
    this cycle: ``q``, ``tip``, ``rot`` (joints), ``fs``, ``fs_norm``, ``ftip``, ``depth``
    (FBG), ``wrench`` (handle sensor). Nothing on the wire is ever NaN.
    """

    seq: int = wire(integer(), "sequence number, +1 per cycle", columns=("seq",))
    t: int = wire(integer(), "follower monotonic time of the readings", "ns", columns=("t_s",), cell="{x} / 1e9")
    mode: str = wire(choice(MODE_NAMES), "control mode (the four names above)", columns=("mode",))
    state: str = wire(choice(STATES), "`idle`, `following`, `hold` or `fault`", columns=("state",))
    q: tuple[float, ...] | None = wire(
        vector(5, BIG),
        "joint positions: stages x, y, z, rotation, tilt",
        "m, m, m, rad, rad",
        nullable=True,
        columns=tuple(f"q_{j}_{u}" for j, u in JOINTS),
        plot=tuple(f"joints/{n}" for n in JOINT_NAMES),
    )
    q_dot: tuple[float, ...] = wire(
        vector(5, BIG),
        "joint velocity command of this cycle",
        "m/s, rad/s",
        columns=tuple(f"qdot_{j}_{u}" for j, u in JOINT_RATES),
    )
    tip: tuple[float, float, float] | None = wire(
        vector(3, BIG), "tip position in `{S}`", "m", nullable=True, columns=columns("tip_{}_m", AXES3)
    )
    rot: tuple[float, float, float] | None = wire(
        vector(3, 4.0),
        "rotation vector of the tool orientation (`{B}` and `{T}`) in `{S}`",
        "rad",
        nullable=True,
        columns=columns("rot_{}_rad", AXES3),
    )
    fs: tuple[float, float] | None = wire(
        vector(2, BIG),
        "sclera force x, y in `{B}` (force the tool applies to the sclera)",
        "N",
        nullable=True,
        columns=("fs_x_N", "fs_y_N"),
        plot=("forces/sclera_mN/x", "forces/sclera_mN/y"),
        plot_scale=1e3,
    )
    fs_norm: float | None = wire(
        number(0.0, BIG),
        "norm of `fs`",
        "N",
        nullable=True,
        columns=("fs_norm_N",),
        plot=("forces/sclera_mN/norm",),
        plot_scale=1e3,
    )
    ftip: float | None = wire(
        number(-BIG, BIG),
        "tip force (FBG)",
        "N",
        nullable=True,
        columns=("ftip_N",),
        plot=("forces/tip_mN",),
        plot_scale=1e3,
    )
    depth: float | None = wire(
        number(-BIG, BIG),
        "insertion depth (shaft length inside the eye)",
        "m",
        nullable=True,
        columns=("depth_m",),
        plot=("depth_mm",),
        plot_scale=1e3,
    )
    wrench: tuple[float, ...] | None = wire(
        vector(6, BIG),
        "handle force and torque at and in `{B}`",
        "N, N·m",
        nullable=True,
        columns=tuple(f"handle_{c}_{u}" for c, u in WRENCH),
    )
    adaptive: tuple[bool, bool] = wire(
        flags(2), "adaptive sclera force control active on x, y", columns=("adaptive_x", "adaptive_y"), cell="int({x})"
    )
    f_des: tuple[float, float] = wire(
        vector(2, BIG),
        "desired sclera force of the adaptive controller (0 where "
        'inactive; with `control.adaptive.activation = "norm"`, f_d times the force\'s '
        "direction)",
        "N",
        columns=("fdes_x_N", "fdes_y_N"),
        plot=("adaptive/f_des_x_mN", "adaptive/f_des_y_mN"),
        plot_scale=1e3,
    )
    alpha: tuple[float, float] = wire(
        vector(2, BIG),
        "tissue compliance estimate, x and y",
        "m/N",
        columns=("alpha_x_m_per_N", "alpha_y_m_per_N"),
        plot=("adaptive/alpha_x_mm_per_N", "adaptive/alpha_y_mm_per_N"),
        plot_scale=1e3,
    )
    echo: Echo | None = wire(
        nested(Layout(Echo, "measured", keys={"t_origin": "t_leader"})),
        "echo of the newest sample of the engaged (else last heard) leader: `seq`, `t_leader` "
        "(its `t`), `t_rx` (follower receive time), `t_tx` (follower send time), follower clock, "
        "ns (each at most 2^62)",
        nullable=True,
        unrecorded="the latency it gives is the leader's rtt_p50_s and one_way_p50_s",
    )
    leader: str | None = wire(
        ident(), "leader holding the engagement", nullable=True, unrecorded="the leader_id of the servo_cr taken is"
    )
    rejected: int = wire(
        integer(), "inputs rejected since start, all kinds", columns=("rejected",), plot=("follower/rejected",)
    )
    rejects: dict[str, int] | None = wire(
        counts(),
        "rejections by kind, carried when the table changed since the last sample that carried it, at least "
        "every 100 ms, and by a stopping follower's last sample; absent otherwise (the last table carried holds: its "
        "total is this sample's `rejected` whenever the sample that carried a change arrived) (`joints`, `fbg`, "
        "`handle`, `joints_stale`, `fbg_stale`, `fbg_frozen`, `handle_saturated`, `foreign_leader`, `stale_engage`, "
        "`old_epoch`, `stale_seq`, `wire:servo_cr`, `wire:follower/mode`, ...)",
        default=None,
        omit_none=True,
        unrecorded="by kind, carried at 10 Hz; the total is rejected",
    )
    lost: int = wire(
        integer(),
        "`servo_cr` samples of the engaged leader lost on the way (sequence gaps)",
        columns=("servo_lost",),
        plot=("follower/servo_lost",),
    )
    cycle_us: float = wire(
        number(0.0, BIG),
        "compute time of this cycle",
        "µs",
        columns=("cycle_time_s",),
        cell="{x} / 1e6",
        plot=("follower/cycle_us",),
    )
    misses: int = wire(
        integer(),
        "deadline misses of the loop since start (a cycle starting more than one period late)",
        columns=("deadline_misses",),
        plot=("follower/deadline_misses",),
    )
    active: tuple[str, ...] = wire(
        names(),
        "limits active in the QP this cycle: `<joint>.upper.position` / `<joint>.lower.position` (a joint "
        "position limit: that part of the motion is dropped), `<joint>.velocity` and `tip_speed` (the motion is "
        "shortened along its own direction), `acceleration` (shortened while the joints catch up, or, where a joint "
        "braking at its own limit would bend the motion into the eye, moved towards the straight line from the "
        "measured joint velocities to the answer), `insertion` (with a joint at a position limit, the answer held back "
        "so as not to go further into the eye than the asked motion)",
        unrecorded="names of the QP's active limits: the joint rates that follow from them are recorded",
    )
    fault: str | None = wire(
        text(MAX_FAULT_CHARS),
        "why the follower is in fault: `<kind>: <sentence>` (kinds below; "
        "a device's own fault starts with its name, e.g. `galil: joint z (axis C) at its forward "
        "limit (switch or FL)`)",
        nullable=True,
        columns=("fault",),
    )
    q_dot_applied: tuple[float, ...] | None = wire(
        vector(5, BIG),
        "what the robot backend applied of it (its own clipping, zero when its drives are off or "
        "faulted); nil when no command was sent this cycle (a stalled cycle the loop guard stopped)",
        "m/s, rad/s",
        nullable=True,
        default=None,
        optional=True,
        columns=tuple(f"qdot_applied_{j}_{u}" for j, u in JOINT_RATES),
    )


@dataclass(frozen=True, slots=True)
class LeaderLatency:
    """Sliding-window latency figures of one node, ms (NaN before any sample)."""

    rtt_p50: float = wire(
        statistic(), "round trip, median", "ms", name="rtt_p50_ms", columns=("rtt_p50_s",), cell="ms_to_s({x})"
    )
    rtt_p99: float = wire(statistic(), "round trip, 99th percentile", "ms", name="rtt_p99_ms", unrecorded="p50s only")
    rtt_max: float = wire(statistic(), "round trip, largest", "ms", name="rtt_max_ms", unrecorded="p50s only")
    one_way_p50: float = wire(
        statistic(), "one way, median", "ms", name="one_way_p50_ms", columns=("one_way_p50_s",), cell="ms_to_s({x})"
    )
    offset: float = wire(statistic(), "remote clock minus local clock", "ms", name="offset_ms", unrecorded="p50s only")
    loss_pct: float = wire(
        statistic(),
        "of the other side's samples, in the window",
        "%",
        name="loss_pct",
        unrecorded="servo_lost is the follower's count",
    )


@dataclass(frozen=True, slots=True)
class LeaderMeasured:
    """``sher/<robot>/leader/measured``: the leader's device and link state (about 100 Hz)."""

    seq: int = wire(integer(), "sequence number", unrecorded="the follower's seq orders the row")
    t: int = wire(integer(), "leader monotonic time", "ns", unrecorded="the follower's t_s stamps the row")
    leader: str = wire(ident(), "leader id", unrecorded="leader_id")
    engaged: bool = wire(flag(), "operator-present button held", unrecorded="leader_engaged")
    clutch: bool = wire(flag(), "clutch button held", columns=("clutch",), cell="int({x})")
    scale: float = wire(
        number(SCALE_MIN, SCALE_MAX), "motion scale in effect", unrecorded="scale (of the servo_cr taken)"
    )
    p_device: tuple[float, float, float] = wire(
        vector(3, BIG),
        "stylus position, device frame",
        "m",
        unrecorded="the follower's tip and the servo_cr's cp are the motion",
    )
    rot_device: tuple[float, float, float] = wire(
        vector(3, 4.0), "stylus rotation vector, device frame", "rad", unrecorded="cr"
    )
    buttons: tuple[bool, bool] = wire(
        flags(2), "Omni buttons 1 (operator present) and 2 (clutch)", unrecorded="clutch and leader_engaged"
    )
    haptic: tuple[float, float, float] = wire(
        vector(3, BIG), "force rendered on the stylus, device frame", "N", columns=columns("haptic_{}_N", AXES3)
    )
    latency: LeaderLatency = wire(
        nested(Layout(LeaderLatency, "leader/measured")),
        "`rtt_p50_ms`, `rtt_p99_ms`, "
        "`rtt_max_ms`, `one_way_p50_ms`, `offset_ms`, `loss_pct` (NaN before the first "
        "echo; recomputed at most every 100 ms)",
        "ms, %",
    )
    epoch: int = wire(integer(), "current epoch", unrecorded="leader_epoch")


SERVO_ECHO = Layout(Echo, "servo_cr", keys={"t_origin": "t_follower"})
SERVO_CR = Layout(ServoCr, "servo_cr", SCHEMA_VERSION, args=("t", "t0"), checks_itself=True, extra={
    "echo": Wire(nested(SERVO_ECHO), "echo of the newest `measured` taken: `seq`, `t_follower` (its `t`), `t_rx`, "
                 "`t_tx` (leader clock, ns; each time at most 2^62)", nullable=True, default=None,
                 unrecorded="the leader's round trip from it is rtt_p50_s")})  # fmt: skip
MEASURED = Layout(FollowerMeasured, "measured", SCHEMA_VERSION, args=("echo",))
LEADER_MEASURED = Layout(LeaderMeasured, "leader/measured", SCHEMA_VERSION)
_servo_fields_ok = SERVO_CR.object_test(())
_servo_motion_ok = SERVO_CR.object_test(("dp", "dr", "cp", "cr"))

LAYOUTS = {  # each message's table in docs/protocol.md, under the heading of its key
    "sher/<robot>/servo_cr/<leader-id>": SERVO_CR,
    "sher/<robot>/measured": MEASURED,
    "sher/<robot>/leader/measured/<leader-id>": LEADER_MEASURED,
}


def field_table(doc: str, key: str) -> tuple[int, int, list[str]]:
    """Where the field table under ``### `key``` sits in ``doc`` (start and end offsets) and its rows."""
    start = doc.index(f"### `{key}`")
    header = doc.index("\n| field |", start) + 1
    first = doc.index("\n", doc.index("\n", header) + 1) + 1  # (after the header and the separator)
    end = first
    while doc.startswith("|", end):
        end = doc.index("\n", end) + 1
    return first, end, doc[first:end].splitlines()


def write_tables(path: str = "docs/protocol.md") -> bool:
    """Rewrites the messages' field tables in docs/protocol.md from their declarations; True if changed."""
    with open(path, encoding="utf-8") as f:
        doc = before = f.read()
    for key, layout in LAYOUTS.items():
        first, end, _ = field_table(doc, key)
        doc = doc[:first] + "\n".join(layout.doc_rows()) + "\n" + doc[end:]
    if doc != before:
        with open(path, "w", encoding="utf-8") as f:
            f.write(doc)
    return doc != before


if __name__ == "__main__":  # python -m common.messages: the protocol's tables from the declarations
    print("docs/protocol.md " + ("rewritten" if write_tables() else "already matches the declarations"))
