"""The joint checks of ``follower.reading_health``, compiled: one kernel call per cycle.

``CompiledReadingHealth`` is ``ReadingHealth`` with its state in one array allocated once
(``state``), which the reference's attributes read and write as views, so that the reference's
own code still runs the rare cases (the first reading, a repeated or back-stamped one, a long
gap) on the same state, and ``joints_step`` runs every other cycle: the drive model's
prediction, the leaky tracking, mismatch and unchanged-reading errors, the rest and its run-on,
the velocity error and the four bounds, in the reference's order. A fault comes back as a code
and a joint; the sentence is built only then, by the reference's words. The tests run every
reading-health test on both and compare the two over the fault traces.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import ReadingsConfig
from common.kernel_cache import njit
from common.kinematics import JointLimits
from common.readings import FbgReading, JointReading, WrenchReading
from follower.drive_model import travel_into
from follower.reading_health import FUTURE_TOLERANCE_S, JOINT_CHECKS, LATE_STEP_S, SETTLE_LAGS, ReadingHealth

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


def _time(index: int):
    def get(self):
        value = self._scalars[index]
        return None if math.isnan(value) else float(value)

    def set(self, value) -> None:
        self._scalars[index] = NONE if value is None else value

    return property(get, set)


class CompiledReadingHealth(ReadingHealth):
    """``ReadingHealth`` with the joint check of each ordinary cycle in one compiled call."""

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

    def __init__(self, cfg: ReadingsConfig, limits: JointLimits, drive_timeout_s: float) -> None:
        self._state = np.zeros((ROWS, N))
        self._scalars = np.zeros(SCALARS)
        self._inputs = np.zeros((3, N))  # q, q_dot, the command: copied in, so that no new signature is ever compiled
        self._peaks = _Peaks(self._scalars)
        super().__init__(cfg, limits, drive_timeout_s)
        state, scalars = self._state, self._scalars
        state[FROZEN_BOUND], state[MISMATCH_BOUND] = self._frozen_bound, self._mismatch_bound
        state[TRACKING_BOUND], state[VELOCITY_BOUND] = self._tracking_bound, self._velocity_bound
        state[MOVED], state[REST_BOUND], state[ACCEL] = self._moved, self._rest_bound, self._drive.accel
        scalars[LAG], scalars[DRIVE_TIMEOUT], scalars[LEAK_S] = self._drive.lag_s, drive_timeout_s, cfg.error_leak_s
        scalars[LATE_ENVELOPE] = float(cfg.late_step_envelope)
        scalars[VELOCITY_CYCLES] = cfg.velocity_error_cycles
        self._saturation_l = self._saturation.tolist()
        self.warm_up()

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel, on a copy of the state."""
        state, scalars = self._state.copy(), self._scalars.copy()
        scalars[T_CALL] = scalars[T_CALL_PREV] = 0.0
        inputs = self._inputs
        joints_step(state, scalars, 1e-3, 1e-3, inputs[0], inputs[1], inputs[2])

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

    # the FBG and handle checks: the reference's arithmetic on plain floats (two numpy expressions on 2 and 6
    # values cost more than the rest of these checks together)
    def fbg_against_handle(self, t: float, fbg: FbgReading, handle: WrenchReading) -> None:
        cfg = self.cfg
        dt = 0.0 if self._fbg_handle_t is None else max(t - self._fbg_handle_t, 0.0)
        self._fbg_handle_t = t
        a = 1.0 - math.exp(-dt / cfg.fbg_mismatch_filter_s) if dt > 0 else 1.0
        fx, fy = fbg.fs_body.tolist()
        hx, hy = handle.wrench_body.tolist()[:2]
        filtered = self._fbg_handle
        x, y = filtered.tolist()
        x, y = x + a * (fx + hx - x), y + a * (fy + hy - y)
        filtered[0], filtered[1] = x, y
        gap = math.hypot(x, y) - abs(fbg.ftip)
        if gap > cfg.fbg_mismatch_N:
            self._fbg_mismatch(gap)

    def handle(self, t: float, r: WrenchReading) -> None:
        self._handle_age(t, r)
        w = r.wrench_body
        values = w.tolist()
        for i, (x, rated) in enumerate(zip(values, self._saturation_l, strict=True)):
            if abs(x) >= rated:
                self._saturated(i, w)
        self._handle_frozen.check(r.t, tuple(values))

    def _raise(self, code: int, j: int, r: JointReading) -> None:
        """The reference's fault, in its words."""
        state = self._state
        if code == VELOCITY_ERROR:
            self._velocity_fault(r, state[V_PRED])
        name, what = JOINT_CHECKS[code - ENCODER_FROZEN]
        row, bound = _ROWS[name]
        self._bound_fault(name, j, state[row], state[bound], what)
