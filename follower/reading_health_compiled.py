"""The reading checks of ``follower.reading_health`` and ``follower.interfaces``, compiled: one
kernel call per cycle for the three readings.

``CompiledReadingHealth`` is ``ReadingHealth`` with its state in one array allocated once
(``state``), which the reference's attributes read and write as views, so that the reference's
own code still runs the rare cases (the first reading, a repeated or back-stamped one, a long
gap) on the same state, and ``joints_step`` runs every other cycle: the drive model's
prediction, the leaky tracking, mismatch and unchanged-reading errors, the rest and its run-on,
the velocity error and the four bounds, in the reference's order. A fault comes back as a code
and a joint; the sentence is built only then, by the reference's words. The tests run every
reading-health test on both and compare the two over the fault traces.

``readings_step`` takes one cycle's three readings together (packed into one block): each one's
checks alone (``ReadingChecks``: finite stamp, every value in its range), its age, the handle's
saturation, the FBG's and the handle's unchanged-value checks, the joints' ``joints_step`` and, in
the teleoperation modes, the FBG against the handle. A reading it cannot pass without the
reference's words (any refusal, any fault but the joints' and the mismatch's, the rare joint
cases) comes back as ``SLOW`` before it changed that reading's state: the reference then checks
it from the same state and raises what it raises.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import ReadingsConfig
from common.kernel_cache import njit
from common.kinematics import JointLimits
from common.readings import FbgReading, JointReading, WrenchReading
from follower.drive_model import travel_into
from follower.interfaces import FBG_DEPTH_RANGE_M, FBG_FORCE_RANGE_N, ReadingChecks, float_array
from follower.reading_health import (
    FUTURE_TOLERANCE_S,
    JOINT_CHECKS,
    LATE_STEP_S,
    MIN_REPEATS,
    SETTLE_LAGS,
    ReadingHealth,
    _Unchanged,
)  # fmt: skip

N = 5
# rows of ``state`` (5 each): what the reference keeps between cycles ...
V_PRED, TRACKING, MISMATCH, UNCHANGED, Q_MOVED, Q_REST, REST_ALLOW, CMD_PREV, PREV_Q, PREV_QDOT = range(10)
# ... the constants ...
FROZEN_BOUND, MISMATCH_BOUND, TRACKING_BOUND, VELOCITY_BOUND, MOVED, REST_BOUND, ACCEL = range(10, 17)
# ... and scratch (DRIFT: the drift at rest of the last check, for the message)
DRIFT, W_V1, W_PREDICTED, W_V1_LATE, W_PREDICTED_LATE, W_CMD_OLD = range(17, 23)
ROWS = 23
# the scalars
T_CALL, T_CALL_PREV, PREV_T, HAS_PREV, HAS_Q_MOVED, HAS_Q_REST, VELOCITY_OFF = range(7)
PEAK_FROZEN, PEAK_MISMATCH, PEAK_TRACKING, PEAK_VELOCITY, PEAK_DRIFT = range(7, 12)
LAG, DRIVE_TIMEOUT, LEAK_S, LATE_ENVELOPE, VELOCITY_CYCLES = range(12, 17)
SCALARS = 17
NONE = math.nan  # a time that is None in the reference

# joints_step's codes (0: the reading passed)
OK, VELOCITY_ERROR, ENCODER_FROZEN, VELOCITY_MISMATCH, TRACKING_ERROR, DRIFT_AT_REST = range(6)
# the rows of each of the reference's JOINT_CHECKS (value, bound); their codes follow its order
_ROWS = {"encoder_frozen": (UNCHANGED, FROZEN_BOUND), "velocity_mismatch": (MISMATCH, MISMATCH_BOUND),
         "tracking_error": (TRACKING, TRACKING_BOUND), "drift_at_rest": (DRIFT, REST_BOUND)}  # fmt: skip
PEAK_INDEX = {"encoder_frozen": PEAK_FROZEN, "velocity_mismatch": PEAK_MISMATCH, "tracking_error": PEAK_TRACKING,
              "velocity_error": PEAK_VELOCITY, "drift_at_rest": PEAK_DRIFT}  # fmt: skip


@njit(cache=True, nogil=True)
def _travel(state, scalars, v0, command, t_sent, t0, dt, v_out, travelled):
    """``ReadingHealth._travel``: the command holds until the drive's own timeout after it was sent."""
    accel, lag = state[ACCEL], scalars[LAG]
    held = dt if np.isnan(t_sent) else min(max(t_sent + scalars[DRIVE_TIMEOUT] - t0, 0.0), dt)
    for j in range(N):
        travelled[j] = 0.0
    single = np.zeros(N)
    if held < dt:
        part = np.zeros(N)
        travel_into(v0, command, held, accel, lag, single, part)
        coast = np.zeros(N)
        travel_into(single, np.zeros(N), dt - held, accel, lag, v_out, coast)
        for j in range(N):
            travelled[j] = part[j] + coast[j]
    else:
        travel_into(v0, command, held, accel, lag, v_out, travelled)


@njit(cache=True, nogil=True)
def _worst_ratio(value, bound):
    worst = 0.0
    for j in range(N):
        r = abs(value[j]) / bound[j]
        if r > worst:
            worst = r
    return worst


@njit(cache=True, nogil=True)
def _first_over(value, bound):
    for j in range(N):
        if abs(value[j]) / bound[j] > 1.0:
            return j
    return 0


@njit(cache=True, nogil=True)
def joints_step(state, scalars, t, r_t, q, q_dot, q_dot_cmd):
    """``ReadingHealth.joints`` after its first reading, for a new reading less than the resync gap
    after the previous one (the caller checks: ``0 < r_t - prev_t <= gap``). Returns (code, joint)."""
    t_sent_prev = scalars[T_CALL_PREV]
    t_sent = scalars[T_CALL]
    scalars[T_CALL] = t
    scalars[T_CALL_PREV] = t_sent
    cmd_old = state[W_CMD_OLD]
    for j in range(N):
        cmd_old[j] = state[CMD_PREV, j]
        state[CMD_PREV, j] = q_dot_cmd[j]
    prev_t = scalars[PREV_T]
    dt = r_t - prev_t
    prev_q = state[PREV_Q].copy()
    prev_q_dot = state[PREV_QDOT].copy()
    scalars[PREV_T] = r_t
    for j in range(N):
        state[PREV_Q, j] = q[j]
        state[PREV_QDOT, j] = q_dot[j]
    v0 = state[V_PRED].copy()
    v1, predicted = state[W_V1], state[W_PREDICTED]
    _travel(state, scalars, v0, q_dot_cmd, t_sent, prev_t, dt, v1, predicted)
    for j in range(N):
        state[V_PRED, j] = v1[j]
    leak = math.exp(-dt / scalars[LEAK_S])
    command_changed = False
    for j in range(N):
        command_changed = command_changed or cmd_old[j] != q_dot_cmd[j]
    late = dt > LATE_STEP_S
    if late and scalars[LATE_ENVELOPE] == 0.0 and command_changed:
        _travel(state, scalars, v0, cmd_old, t_sent_prev, prev_t, dt, state[W_V1_LATE], state[W_PREDICTED_LATE])
    a_max = state[ACCEL]
    for j in range(N):
        dq = q[j] - prev_q[j]
        state[TRACKING, j] = leak * state[TRACKING, j] + (dq - predicted[j])
        off_trapezoid = dq - 0.5 * (prev_q_dot[j] + q_dot[j]) * dt
        curvature = predicted[j] - 0.5 * (v0[j] + v1[j]) * dt
        if late and scalars[LATE_ENVELOPE] != 0.0:
            dv = q_dot[j] - prev_q_dot[j]
            a = a_max[j]
            slack = max(a * a * dt * dt - dv * dv, 0.0) / (4.0 * a)
            explained = min(max(off_trapezoid, -slack), slack)
        elif late and command_changed:
            curvature_late = state[W_PREDICTED_LATE, j] - 0.5 * (v0[j] + state[W_V1_LATE, j]) * dt
            explained = min(max(off_trapezoid, min(curvature, curvature_late)), max(curvature, curvature_late))
        else:
            explained = curvature
        state[MISMATCH, j] = leak * state[MISMATCH, j] + (off_trapezoid - explained)
        moved = abs(q[j] - state[Q_MOVED, j]) >= state[MOVED, j]
        if moved:
            state[Q_MOVED, j] = q[j]
            state[UNCHANGED, j] = 0.0
        else:
            state[UNCHANGED, j] = leak * state[UNCHANGED, j] + predicted[j]
    at_rest = True
    for j in range(N):
        at_rest = at_rest and q_dot_cmd[j] == 0.0 and abs(v1[j]) / state[VELOCITY_BOUND, j] < 1e-3
    if not at_rest:
        scalars[HAS_Q_REST] = 0.0
    elif scalars[HAS_Q_REST] == 0.0:
        scalars[HAS_Q_REST] = 1.0
        for j in range(N):
            state[Q_REST, j] = q[j]
            speed = min(abs(q_dot[j]), state[VELOCITY_BOUND, j])
            braking = speed / (2.0 * a_max[j]) + SETTLE_LAGS * scalars[LAG]
            state[REST_ALLOW, j] = np.sign(q_dot[j]) * speed * braking
    error = state[W_CMD_OLD]  # (no longer needed) the velocity error
    for j in range(N):
        error[j] = q_dot[j] - v1[j]
    worst = _worst_ratio(error, state[VELOCITY_BOUND])
    scalars[PEAK_VELOCITY] = max(scalars[PEAK_VELOCITY], worst)
    scalars[VELOCITY_OFF] = scalars[VELOCITY_OFF] + 1.0 if worst > 1.0 else 0.0
    if scalars[VELOCITY_OFF] >= scalars[VELOCITY_CYCLES]:
        return VELOCITY_ERROR, 0
    drift = state[DRIFT]
    for j in range(N):
        if scalars[HAS_Q_REST] == 0.0:
            drift[j] = 0.0
        else:
            d = q[j] - state[Q_REST, j]
            allow = state[REST_ALLOW, j]
            drift[j] = np.sign(d) * max(abs(d) - abs(allow), 0.0) if d * allow > 0.0 else d
    for code, row, bound, peak in (
        (ENCODER_FROZEN, UNCHANGED, FROZEN_BOUND, PEAK_FROZEN),
        (VELOCITY_MISMATCH, MISMATCH, MISMATCH_BOUND, PEAK_MISMATCH),
        (TRACKING_ERROR, TRACKING, TRACKING_BOUND, PEAK_TRACKING),
        (DRIFT_AT_REST, DRIFT, REST_BOUND, PEAK_DRIFT),
    ):
        worst = _worst_ratio(state[row], state[bound])
        scalars[peak] = max(scalars[peak], worst)
        if worst > 1.0:
            return code, _first_over(state[row], state[bound])
    return OK, 0


# ----------------------------------------------------------------- the three readings of a cycle in one call
# slots of the block the caller packs (T: the cycle's time; JT, FT, HT: the readings' stamps, NaN when the
# reading is not of the types the kernel takes, so that the reference checks it)
B_T, B_JT, B_Q, B_QD, B_CMD, B_FT, B_FS, B_FTIP, B_DEPTH, B_HT, B_W = 0, 1, 2, 7, 12, 17, 18, 20, 21, 22, 23
BLOCK = 29
# the side state: the FBG's (4 values) and the handle's (6) unchanged-value checks, each [T, HAS_T, SINCE,
# REPEATS, HAS_VALUE, values...] as ``_Unchanged`` keeps them, and the FBG against handle filter ...
U_T, U_HAS_T, U_SINCE, U_REPEATS, U_HAS_VALUE, U_VALUE = range(6)
FBG_U, HANDLE_U = 0, 9
FH_X, FH_Y, FH_T, FH_GAP = 20, 21, 22, 23  # (FH_T NaN: None; FH_GAP: the mismatch found, for the message)
# ... and the constants
FBG_FROZEN_S, HANDLE_FROZEN_S, JOINT_STALE_S, HANDLE_STALE_S, GAP_S, MISMATCH_N, MISMATCH_FILTER_S = range(24, 31)
SATURATION = 31  # 6 values
SIDE = 37
SLOW = -1  # a reading the reference must check (it has not been touched)
FBG_MISMATCH = 1
# readings_step's codes array: the joints' code and joint, the FBG's, the handle's, the FBG against the handle's
C_JOINTS, C_JOINT, C_FBG, C_HANDLE, C_FBG_HANDLE = range(5)


@njit(cache=True, nogil=True)
def _in_range(block, limits, start, n):
    """``follower.interfaces``' range checks (NaN fails)."""
    for i in range(start, start + n):
        if not limits[0, i] <= block[i] <= limits[1, i]:
            return False
    return True


@njit(cache=True, nogil=True)
def _unchanged_step(side, u, block, start, n, t, bound_s):
    """``_Unchanged.check`` of the values ``block[start:start + n]`` stamped ``t``; ``SLOW``, having
    changed nothing, where the reference raises."""
    has_t = side[u + U_HAS_T] != 0.0
    if has_t and t == side[u + U_T]:
        return OK
    if has_t and t < side[u + U_T]:
        return SLOW
    same = side[u + U_HAS_VALUE] != 0.0
    if same:
        for i in range(n):
            if block[start + i] != side[u + U_VALUE + i]:
                same = False
                break
    if same:
        repeats = side[u + U_REPEATS] + 1.0
        if t - side[u + U_SINCE] >= bound_s and repeats >= MIN_REPEATS:
            return SLOW
        side[u + U_REPEATS] = repeats
    else:
        for i in range(n):
            side[u + U_VALUE + i] = block[start + i]
        side[u + U_HAS_VALUE] = 1.0
        side[u + U_SINCE] = t
        side[u + U_REPEATS] = 0.0
    side[u + U_T] = t
    side[u + U_HAS_T] = 1.0
    return OK


@njit(cache=True, nogil=True)
def readings_step(state, scalars, side, limits, block, codes, tele, fbg_stale_s):
    """The checks of one cycle's joint, FBG and handle readings (``block``); ``codes`` gets each
    one's outcome (``C_*``). Returns whether any is not OK (then the caller looks at ``codes``)."""
    t = block[B_T]
    joints = SLOW
    codes[C_JOINT] = 0
    jt = block[B_JT]
    if np.isfinite(jt) and _in_range(block, limits, B_Q, 10):
        age = t - jt
        dt = jt - scalars[PREV_T]
        ordinary = scalars[HAS_PREV] != 0.0 and 0.0 < dt <= side[GAP_S]
        if ordinary and -FUTURE_TOLERANCE_S <= age <= side[JOINT_STALE_S]:
            joints, codes[C_JOINT] = joints_step(state, scalars, t, jt, block[B_Q:B_Q + N], block[B_QD:B_QD + N],
                                                 block[B_CMD:B_CMD + N])  # fmt: skip
    fbg = SLOW
    ft = block[B_FT]
    if np.isfinite(ft) and _in_range(block, limits, B_FS, 4):
        age = t - ft
        if -FUTURE_TOLERANCE_S <= age <= fbg_stale_s:
            fbg = _unchanged_step(side, FBG_U, block, B_FS, 4, ft, side[FBG_FROZEN_S])
    handle = SLOW
    ht = block[B_HT]
    if np.isfinite(ht) and _in_range(block, limits, B_W, 6):
        age = t - ht
        if -FUTURE_TOLERANCE_S <= age <= side[HANDLE_STALE_S]:
            saturated = False
            for i in range(6):
                saturated = saturated or abs(block[B_W + i]) >= side[SATURATION + i]
            if not saturated:
                handle = _unchanged_step(side, HANDLE_U, block, B_W, 6, ht, side[HANDLE_FROZEN_S])
    both = OK
    if tele and (fbg != OK or handle != OK):
        both = SLOW  # the reference's, once it knows whether both readings passed
    elif tele:  # ``ReadingHealth.fbg_against_handle``
        dt = 0.0 if np.isnan(side[FH_T]) else max(t - side[FH_T], 0.0)
        side[FH_T] = t
        a = 1.0 - math.exp(-dt / side[MISMATCH_FILTER_S]) if dt > 0 else 1.0
        x, y = side[FH_X], side[FH_Y]
        x, y = x + a * (block[B_FS] + block[B_W] - x), y + a * (block[B_FS + 1] + block[B_W + 1] - y)
        side[FH_X], side[FH_Y] = x, y
        gap = np.hypot(x, y) - abs(block[B_FTIP])
        if gap > side[MISMATCH_N]:
            side[FH_GAP] = gap
            both = FBG_MISMATCH
    codes[C_JOINTS], codes[C_FBG], codes[C_HANDLE], codes[C_FBG_HANDLE] = joints, fbg, handle, both
    return joints != OK or fbg != OK or handle != OK or both != OK


class _Peaks(dict):
    """``ReadingHealth.peaks`` kept in the packed scalars (which the kernel updates): read through
    ``CompiledReadingHealth.peaks``, which refreshes it; a write goes to both."""

    def __init__(self, scalars: np.ndarray) -> None:
        super().__init__()
        self._s = scalars

    def refresh(self) -> _Peaks:
        for name, i in PEAK_INDEX.items():
            dict.__setitem__(self, name, float(self._s[i]))
        return self

    def __setitem__(self, name: str, value: float) -> None:
        self._s[PEAK_INDEX[name]] = value
        dict.__setitem__(self, name, float(value))


def _row(index: int, flag: int | None = None):
    """A reference attribute kept in row ``index`` of the packed state (None when ``flag`` is 0)."""

    def get(self):
        if flag is not None and self._scalars[flag] == 0.0:
            return None
        return self._state[index]

    def set(self, value) -> None:
        if flag is not None:
            self._scalars[flag] = 0.0 if value is None else 1.0
        if value is not None:
            self._state[index] = value

    return property(get, set)


def _time(index: int, packed: str = "_scalars"):
    def get(self):
        value = getattr(self, packed)[index]
        return None if math.isnan(value) else float(value)

    def set(self, value) -> None:
        getattr(self, packed)[index] = NONE if value is None else value

    return property(get, set)


def _reading_limits(checks: ReadingChecks) -> np.ndarray:
    """The block's (low, high) per slot: ``ReadingChecks``' ranges (the stamps' finiteness is checked apart)."""
    limits = np.empty((2, BLOCK))
    limits[0], limits[1] = -np.inf, np.inf
    for start, low, high in ((B_Q, checks.q_low, checks.q_high), (B_QD, checks.q_dot_low, checks.q_dot_high),
                             (B_FS, checks.fs_low, checks.fs_high),
                             (B_FTIP, (-FBG_FORCE_RANGE_N,), (FBG_FORCE_RANGE_N,)),
                             (B_DEPTH, (-FBG_DEPTH_RANGE_M,), (FBG_DEPTH_RANGE_M,)),
                             (B_W, checks.wrench_low, checks.wrench_high)):  # fmt: skip
        limits[0, start:start + len(low)], limits[1, start:start + len(high)] = low, high
    return limits


def _fits(a: object, n: int) -> bool:
    """A plain ``follower.interfaces.float_array``, which the block takes exactly (float64 holds every float32)."""
    return type(a) is np.ndarray and float_array(a, n)


def _slot(offset: int, kind: type):
    """An ``_Unchanged`` attribute kept at ``side[at + offset]``, read back as ``kind``."""

    def get(self):
        return kind(self._side[self._at + offset])

    def set(self, value) -> None:
        self._side[self._at + offset] = value

    return property(get, set)


class _PackedUnchanged(_Unchanged):
    """``_Unchanged`` with its state in ``side[at:at + 5 + n]`` (which ``readings_step`` updates)."""

    def __init__(self, like: _Unchanged, side: np.ndarray, at: int, n: int) -> None:
        self._side, self._at, self._n = side, at, n
        super().__init__(like.kind, like.what, like.bound_s, like.stamp_kind)

    @property
    def t(self) -> float | None:
        side, at = self._side, self._at
        return float(side[at + U_T]) if side[at + U_HAS_T] != 0.0 else None

    @t.setter
    def t(self, value: float | None) -> None:
        side, at = self._side, self._at
        side[at + U_HAS_T] = 0.0 if value is None else 1.0
        side[at + U_T] = 0.0 if value is None else value

    @property
    def value(self) -> tuple | None:
        side, at = self._side, self._at
        return tuple(side[at + U_VALUE:at + U_VALUE + self._n].tolist()) if side[at + U_HAS_VALUE] != 0.0 else None

    @value.setter
    def value(self, value: tuple | None) -> None:
        side, at = self._side, self._at
        side[at + U_HAS_VALUE] = 0.0 if value is None else 1.0
        if value is not None:
            side[at + U_VALUE:at + U_VALUE + self._n] = value

    since = _slot(U_SINCE, float)
    repeats = _slot(U_REPEATS, int)


class CompiledReadingHealth(ReadingHealth):
    """``ReadingHealth`` with the checks of an ordinary cycle's three readings in one compiled call
    (``readings``); its own methods, run on the packed state, check the rest."""

    _v_pred = _row(V_PRED)
    _tracking = _row(TRACKING)
    _mismatch = _row(MISMATCH)
    _unchanged = _row(UNCHANGED)
    _q_moved = _row(Q_MOVED, HAS_Q_MOVED)
    _q_rest = _row(Q_REST, HAS_Q_REST)
    _rest_allow = _row(REST_ALLOW)
    _cmd_prev = _row(CMD_PREV)
    _t_call = _time(T_CALL)
    _t_call_prev = _time(T_CALL_PREV)

    _fbg_handle = property(lambda self: self._side[FH_X:FH_Y + 1], lambda self, v: self._side.__setitem__(
        slice(FH_X, FH_Y + 1), v))  # fmt: skip
    _fbg_handle_t = _time(FH_T, "_side")

    def __init__(self, cfg: ReadingsConfig, limits: JointLimits, drive_timeout_s: float) -> None:
        self._state = np.zeros((ROWS, N))
        self._scalars = np.zeros(SCALARS)
        self._side = np.zeros(SIDE)
        self._inputs = np.zeros((3, N))  # q, q_dot, the command: copied in, so that no new signature is ever compiled
        self._block = np.zeros(BLOCK)  # (the same, for ``readings``)
        self._codes = np.zeros(5, dtype=np.int64)
        self._peaks = _Peaks(self._scalars)
        super().__init__(cfg, limits, drive_timeout_s)
        side = self._side
        self._fbg_frozen = _PackedUnchanged(self._fbg_frozen, side, FBG_U, 4)
        self._handle_frozen = _PackedUnchanged(self._handle_frozen, side, HANDLE_U, 6)
        side[FBG_FROZEN_S], side[HANDLE_FROZEN_S] = self._fbg_frozen.bound_s, self._handle_frozen.bound_s
        side[JOINT_STALE_S], side[HANDLE_STALE_S], side[GAP_S] = self._joint_stale_s, self._handle_stale_s, self._gap_s
        side[MISMATCH_N], side[MISMATCH_FILTER_S] = cfg.fbg_mismatch_N, cfg.fbg_mismatch_filter_s
        side[SATURATION:SATURATION + 6] = self._saturation
        self._limits = _reading_limits(ReadingChecks(limits))
        state, scalars = self._state, self._scalars
        state[FROZEN_BOUND], state[MISMATCH_BOUND] = self._frozen_bound, self._mismatch_bound
        state[TRACKING_BOUND], state[VELOCITY_BOUND] = self._tracking_bound, self._velocity_bound
        state[MOVED], state[REST_BOUND], state[ACCEL] = self._moved, self._rest_bound, self._drive.accel
        scalars[LAG], scalars[DRIVE_TIMEOUT], scalars[LEAK_S] = self._drive.lag_s, drive_timeout_s, cfg.error_leak_s
        scalars[LATE_ENVELOPE] = float(cfg.late_step_envelope)
        scalars[VELOCITY_CYCLES] = cfg.velocity_error_cycles
        self.warm_up()

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel, on a copy of the state."""
        state, scalars = self._state.copy(), self._scalars.copy()
        scalars[T_CALL] = scalars[T_CALL_PREV] = 0.0
        inputs = self._inputs
        joints_step(state, scalars, 1e-3, 1e-3, inputs[0], inputs[1], inputs[2])
        readings_step(state, scalars, self._side.copy(), self._limits, self._block.copy(), self._codes.copy(), True,
                      0.0)  # fmt: skip

    def readings(self, t: float, joints: JointReading, fbg: FbgReading, handle: WrenchReading,
                 q_dot_cmd: np.ndarray, tele: bool, fbg_stale_s: float) -> bool:  # fmt: skip
        """The checks of the cycle at ``t`` on its three readings (``ReadingChecks`` and this class's),
        in one call: False if all three passed (and, in teleoperation, the FBG against the handle).
        Else ``codes`` says, per reading, OK, ``SLOW`` (check it the reference's way: nothing of it was
        touched) or the fault found (the joints' ``joints_step`` code and joint, ``FBG_MISMATCH``). A
        reading not of the exact types the kernel takes (a float stamp, float arrays of the right
        shapes) goes the reference's way too."""
        b = self._block
        b[B_T] = t
        if (type(joints) is JointReading and isinstance(joints.t, float) and _fits(joints.q, N)
                and _fits(joints.q_dot, N)):  # fmt: skip
            b[B_JT] = joints.t
            b[B_Q:B_Q + N] = joints.q
            b[B_QD:B_QD + N] = joints.q_dot
        else:
            b[B_JT] = math.nan
        b[B_CMD:B_CMD + N] = q_dot_cmd
        if (type(fbg) is FbgReading and isinstance(fbg.t, float) and _fits(fbg.fs_body, 2)
                and isinstance(fbg.ftip, float) and isinstance(fbg.depth, float)):  # fmt: skip
            b[B_FT] = fbg.t
            b[B_FS:B_FS + 2] = fbg.fs_body
            b[B_FTIP], b[B_DEPTH] = fbg.ftip, fbg.depth
        else:
            b[B_FT] = math.nan
        if type(handle) is WrenchReading and isinstance(handle.t, float) and _fits(handle.wrench_body, 6):
            b[B_HT] = handle.t
            b[B_W:B_W + 6] = handle.wrench_body
        else:
            b[B_HT] = math.nan
        return readings_step(self._state, self._scalars, self._side, self._limits, b, self._codes, tele, fbg_stale_s)

    @property
    def codes(self) -> list[int]:
        """The outcome per reading of the last ``readings`` (indexed by ``C_*``)."""
        return self._codes.tolist()

    def joint_fault(self, code: int, j: int, r: JointReading) -> None:
        """Raise the fault ``readings`` found in the joints (a ``joints_step`` code), in the reference's words."""
        self._raise(code, j, r)

    def fbg_mismatch(self) -> None:
        """Raise the FBG against handle mismatch ``readings`` found."""
        self._fbg_mismatch(float(self._side[FH_GAP]))

    # the reference's other attributes, in the packed state too
    @property
    def peaks(self) -> dict[str, float]:
        return self._peaks.refresh()

    @peaks.setter
    def peaks(self, values: dict[str, float]) -> None:
        for name, value in values.items():
            self._peaks[name] = value

    @property
    def _prev(self) -> JointReading | None:
        if self._scalars[HAS_PREV] == 0.0:
            return None
        return JointReading(t=float(self._scalars[PREV_T]), q=self._state[PREV_Q].copy(),
                            q_dot=self._state[PREV_QDOT].copy())  # fmt: skip

    @_prev.setter
    def _prev(self, r: JointReading | None) -> None:
        self._scalars[HAS_PREV] = 0.0 if r is None else 1.0
        if r is not None:
            self._scalars[PREV_T] = r.t
            self._state[PREV_Q], self._state[PREV_QDOT] = r.q, r.q_dot

    @property
    def _velocity_off(self) -> int:
        return int(self._scalars[VELOCITY_OFF])

    @_velocity_off.setter
    def _velocity_off(self, value: int) -> None:
        self._scalars[VELOCITY_OFF] = value

    def joints(self, t: float, r: JointReading, q_dot_cmd: np.ndarray) -> None:
        scalars = self._scalars
        dt = r.t - scalars[PREV_T]
        age = t - r.t
        ordinary = scalars[HAS_PREV] != 0.0 and 0.0 < dt <= self._gap_s
        if not (ordinary and -FUTURE_TOLERANCE_S <= age <= self._joint_stale_s):
            # the rare cases (the first reading, one repeated or stamped back, a long gap) and every refusal of a
            # reading's age, as the reference writes them (none of them reaches the reference's ordinary path, whose
            # locals would alias the packed state's rows)
            return super().joints(t, r, q_dot_cmd)
        inputs = self._inputs  # the kernel always sees the same types: a backend's arrays may be read-only or float32
        inputs[0], inputs[1], inputs[2] = r.q, r.q_dot, q_dot_cmd
        code, j = joints_step(self._state, scalars, float(t), float(r.t), inputs[0], inputs[1], inputs[2])
        if code != OK:
            self._raise(code, j, r)

    def _raise(self, code: int, j: int, r: JointReading) -> None:
        """The reference's fault, in its words."""
        state = self._state
        if code == VELOCITY_ERROR:
            self._velocity_fault(r, state[V_PRED])
        name, what = JOINT_CHECKS[code - ENCODER_FROZEN]
        row, bound = _ROWS[name]
        self._bound_fault(name, j, state[row], state[bound], what)
