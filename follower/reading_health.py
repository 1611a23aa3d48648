"""Freshness and consistency of the sensor readings, checked every cycle (pure, no clock).

``ReadingChecks`` (``follower.interfaces``) looks at one reading alone (type, shape,
finiteness, range). ``ReadingHealth`` looks at readings over time, against each other and
against the commands the follower sent:

- joints: age of the reading (``joints_stale``); a joint whose reading does not change
  while the drive was commanded to move it (``encoder_frozen``: a frozen encoder or a
  stalled drive); positions that disagree with the reading's own velocities
  (``velocity_mismatch``: a jump, a counter reset); measured motion that departs from the
  motion the commands predict through a model of the drive's velocity loop
  (``tracking_error``, dVRK style: a runaway or stalled drive);
- FBG: age (``fbg_stale``), a value that has not changed at all over new samples spanning
  ``fbg_frozen_ms`` of their time stamps although the sensor's noise changes it every sample
  (``fbg_frozen``, ``_Unchanged``), and, while the hand
  is off the handle (teleoperation), the sclera force against the handle sensor, which then
  feels the same reaction (``fbg_mismatch``: a drifting or miscalibrated FBG);
- handle sensor: age (``handle_stale``), frozen value (``handle_frozen``), saturation
  (``handle_saturated``).

A stale or saturated reading is a rejection of that cycle (``InvalidInput``: the cycle
commands zero; a run of them faults); the other findings are accumulated over cycles and
fault at once (``SensorFault``). Bounds: ``control.readings`` in common/defaults.toml.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import ReadingsConfig
from common.errors import InvalidInput, SensorFault
from common.kinematics import JOINT_NAMES, JointLimits
from common.readings import FbgReading, JointReading, WrenchReading
from common.vec import any_nonzero
from follower.drive_model import DriveModel

FUTURE_TOLERANCE_S = 1e-3  # readings are stamped on the follower's clock; more than this ahead is a bad stamp


def _check_not_future(kind: str, age: float) -> None:
    """A reading stamped after the cycle that reads it: its age, and so every check on it, is meaningless."""
    if age < -FUTURE_TOLERANCE_S:
        raise InvalidInput(
            f"{kind}_future_stamp",
            f"{kind} reading is stamped {-1e3 * age:.1f} ms in the future: its clock is not the follower's.",
        )


LATE_STEP_S = 0.005  # readings further apart than this (2.5 Galil records, 5 cycles) are a late step of the loop
SETTLE_LAGS = 3.0  # a joint still moving when the drive model stops may run on its braking distance plus this many lags

MIN_REPEATS = 5  # a frozen value needs this many new samples besides the first, whatever their spacing
# the joint checks against their bounds, in the order they are tried, and what their sentences call the value
# (last: a jump at rest is named by the checks before it, velocity_mismatch, a creep by this one)
JOINT_CHECKS = (
    ("encoder_frozen", "of motion commanded while its reading did not change"),
    ("velocity_mismatch", "between its positions and its velocities"),
    ("tracking_error", "between measured and commanded motion"),
    ("drift_at_rest", "of motion while nothing was commanded"),
)


class _Unchanged:
    """A value that stays exactly the same over new samples, although its sensor's noise changes it
    every sample: a ``SensorFault`` once new samples spanning ``bound_s`` of their own stamps, at
    least ``MIN_REPEATS`` of them, carry the value of the first. Judged by the stamps, not by
    cycles: a loop running late sees fewer new samples, and the fault then comes no later (but for
    the repeats: a loop reading every 10 ms finds it after 50 ms). A sample read twice (the same
    stamp) counts once; a stamp that goes back, or is not a number, is a fault of its own
    (``<sensor>_stamp``). Channels are compared together: one channel frozen while another stays
    noisy, or a value alternating between two, is not found here."""

    def __init__(self, kind: str, what: str, bound_s: float, stamp_kind: str) -> None:
        self.kind, self.what, self.bound_s, self.stamp_kind = kind, what, bound_s, stamp_kind
        self.reset()

    def reset(self) -> None:
        self.t: float | None = None
        self.value: tuple | None = None
        self.since = 0.0
        self.repeats = 0

    def check(self, t: float, value: tuple) -> None:
        if t == self.t:
            return
        t = float(t)  # (a numpy scalar would show in the message as one)
        if not math.isfinite(t) or (self.t is not None and t < self.t):  # (a NaN stamp would never equal again)
            raise SensorFault(
                self.stamp_kind,
                f"{self.what} stamped {t!r} s after one stamped {self.t!r} s: its time stamps cannot be trusted",
            )
        self.t = t
        if value != self.value:
            self.value, self.since, self.repeats = value, t, 0
            return
        self.repeats += 1
        span = t - self.since
        if span >= self.bound_s and self.repeats >= MIN_REPEATS:
            raise SensorFault(
                self.kind,
                f"{self.what} unchanged over {1e3 * span:.1f} ms of its samples ({self.repeats} new ones; bound "
                f"{1e3 * self.bound_s:g} ms); its noise changes it every sample",
            )


def _worst_ratio(values: list[float], bounds: list[float]) -> float:
    """max |value_j| / bound_j (0 for none), a Python float. A NaN ratio is not counted: it never was
    by the over-bound checks; the peaks now keep the other joints' ratios beside one (numpy's max
    dropped the whole sample). Lengths must agree (strict ``zip``: a short array fails loudly, as
    numpy's broadcast did). Plain floats: a numpy reduction on 5 values costs several us, every cycle."""
    worst = 0.0
    for v, b in zip(values, bounds, strict=True):
        r = abs(v) / b
        if r > worst:
            worst = r
    return float(worst)


class ReadingHealth:
    """State of the over-time checks; ``reset`` forgets it (after a fault reset or a long gap)."""

    def __init__(self, cfg: ReadingsConfig, limits: JointLimits, drive_timeout_s: float) -> None:
        """``drive_timeout_s``: the drive's own command timeout (no new command for this long and it
        ramps to zero): the robot backend's ``command_timeout_s``."""
        self.cfg = cfg
        p = limits.prismatic
        self._frozen_bound = np.where(p, cfg.encoder_frozen_m, cfg.encoder_frozen_rad)
        self._mismatch_bound = np.where(p, cfg.velocity_mismatch_m, cfg.velocity_mismatch_rad)
        self._tracking_bound = np.where(p, cfg.tracking_error_m, cfg.tracking_error_rad)
        self._velocity_bound = np.where(p, cfg.velocity_error_m_s, cfg.velocity_error_rad_s)
        self._velocity_bound_l = self._velocity_bound.tolist()
        self._drive = DriveModel.from_config(cfg, limits)
        self._units = ["m" if x else "rad" for x in p.tolist()]
        self._joint_stale_s = cfg.joint_stale_ms * 1e-3
        self._handle_stale_s = cfg.handle_stale_ms * 1e-3
        self._gap_s = cfg.resync_gap_ms * 1e-3
        self._drive_timeout_s = drive_timeout_s
        self._fbg_frozen = _Unchanged("fbg_frozen", "FBG value", cfg.fbg_frozen_ms * 1e-3, "fbg_stamp")
        self._handle_frozen = _Unchanged("handle_frozen", "handle wrench", cfg.handle_frozen_ms * 1e-3, "handle_stamp")
        self._moved = np.where(p, cfg.encoder_moved_m, cfg.encoder_moved_rad)
        self._rest_bound = np.where(p, cfg.rest_drift_m, cfg.rest_drift_rad)
        self._saturation = np.array([*cfg.handle_saturation_N, *(cfg.handle_saturation_Nm,) * 3])
        self.peaks = {"encoder_frozen": 0.0, "velocity_mismatch": 0.0, "tracking_error": 0.0, "velocity_error": 0.0,
                      "drift_at_rest": 0.0}  # fmt: skip
        self.reset()

    def reset(self) -> None:
        self._prev: JointReading | None = None
        self._t_call: float | None = None  # when the previous check ran: a command was sent right after it
        self._v_pred = np.zeros(5)  # the drive's velocity predicted from the commands
        self._tracking = np.zeros(5)  # measured minus predicted displacement (leaky)
        self._mismatch = np.zeros(5)  # measured displacement minus the reading's integrated velocity (leaky)
        self._unchanged = np.zeros(5)  # commanded displacement since each joint's reading last moved
        self._q_moved: np.ndarray | None = None  # each joint's reading when it last moved by encoder_moved
        self._q_rest: np.ndarray | None = None  # the positions when the drive came to rest (zero commanded)
        self._rest_allow = np.zeros(5)  # signed run-on granted to each joint from where it came to rest
        self._cmd_prev = np.zeros(5)  # the command sent before the one applied over the current step
        self._t_call_prev: float | None = None  # when that one was sent
        self._velocity_off = 0  # consecutive readings whose velocity is off the predicted one
        self._fbg_frozen.reset()
        self._handle_frozen.reset()
        self._fbg_handle = np.zeros(2)  # low-passed fs + handle force, x and y of {B}
        self._fbg_handle_t: float | None = None

    # ----------------------------------------------------------------- joints
    def joints(self, t: float, r: JointReading, q_dot_cmd: np.ndarray) -> None:
        """Check the joint reading of the cycle at ``t``; ``q_dot_cmd`` is the command sent
        after the previous reading (applied since). Raises ``InvalidInput`` (this reading is
        not usable) or ``SensorFault`` (the joint sensing or drive is faulty)."""
        age = t - r.t
        if age > self._joint_stale_s:
            raise InvalidInput(
                "joints_stale",
                f"joint reading is {1e3 * age:.1f} ms old (bound {self.cfg.joint_stale_ms:g} ms): the drive "
                "or its encoders stopped reporting.",
            )
        _check_not_future("joints", age)
        t_sent_prev, t_sent, self._t_call = self._t_call_prev, self._t_call, t
        self._t_call_prev = t_sent
        cmd_prev, self._cmd_prev = self._cmd_prev, np.array(q_dot_cmd, dtype=float)
        prev, self._prev = self._prev, r
        if prev is None:
            self._q_moved = r.q.copy()
            return
        dt = r.t - prev.t
        if dt <= 0.0:  # the same sample again: nothing new to compare, unless it is not the same
            self._prev = prev
            if dt < 0.0 or not np.array_equal(r.q, prev.q):
                raise SensorFault(
                    "joint_stamp",
                    f"joint reading stamped {1e3 * (r.t - prev.t):.3f} ms after the previous one but with other "
                    "positions: its time stamps cannot be trusted",
                )
            return
        if dt > self._gap_s:  # a long gap (stalled loop: the loop guard's business): start afresh, but
            # not across a jump: positions must still agree with the velocities at both ends, give or take
            # what the acceleration limit allows in between (a dt^2 / 4)
            drift = np.abs(r.q - prev.q - 0.5 * (prev.q_dot + r.q_dot) * dt)
            allowed = self._mismatch_bound + self._trapezoid_slack(r.q_dot - prev.q_dot, dt)
            if (drift > allowed).any():
                j = int(np.argmax(drift / allowed))
                scale, unit = (1e3, "mm") if self._units[j] == "m" else (1e3, "mrad")
                raise SensorFault(
                    "velocity_mismatch",
                    f"joint {JOINT_NAMES[j]}: {scale * drift[j]:.3f} {unit} between its positions and its velocities "
                    f"over a {1e3 * dt:.0f} ms gap (bound {scale * allowed[j]:.3f} {unit})",
                )
            # at rest before the gap and nothing commanded across it: still at rest, from the same place
            still = self._q_rest is not None and not q_dot_cmd.any()
            self._v_pred = np.zeros(5) if still else r.q_dot.copy()
            self._tracking[:] = self._mismatch[:] = self._unchanged[:] = 0.0
            self._velocity_off = 0
            self._q_moved = r.q.copy()
            if still:
                self._check("drift_at_rest", self._rest_drift(r.q), self._rest_bound,
                            "of motion while nothing was commanded, across a gap between readings")  # fmt: skip
            else:
                self._q_rest = None
            return
        cfg = self.cfg
        dq = r.q - prev.q
        # the drive's velocity loop: first order with lag tau and an acceleration limit
        v0 = self._v_pred
        v1, predicted = self._travel(v0, q_dot_cmd, t_sent, prev.t, dt)
        self._v_pred = v1
        leak = math.exp(-dt / cfg.error_leak_s)
        self._tracking = leak * self._tracking + (dq - predicted)
        # the positions against the trapezoid of the velocities at both ends, corrected by the drive model's own
        # departure from its trapezoid over this step: over a late cycle (the follower stalled 20 ms in a
        # reversal) a real motion is not a straight ramp; over one model step (the nominal rate) the correction
        # is zero, so nothing is granted that a faulty encoder could bank step after step. Over a late step in
        # which the command changed, when the new one reached the drive is not known (a loaded PC: it may come
        # at the step's end, the stage running on where the model stops): any correction between the model's
        # under the new command from the start and under the previous one throughout is taken
        off_trapezoid = dq - 0.5 * (prev.q_dot + r.q_dot) * dt
        curvature = predicted - 0.5 * (v0 + v1) * dt
        if dt > LATE_STEP_S and cfg.late_step_envelope:  # (a drive whose commands may come tens of ms late)
            slack = self._trapezoid_slack(r.q_dot - prev.q_dot, dt)
            explained = np.clip(off_trapezoid, -slack, slack)
        elif dt > LATE_STEP_S and not np.array_equal(cmd_prev, q_dot_cmd):
            v1_late, predicted_late = self._travel(v0, cmd_prev, t_sent_prev, prev.t, dt)
            curvature_late = predicted_late - 0.5 * (v0 + v1_late) * dt
            explained = np.clip(off_trapezoid, np.minimum(curvature, curvature_late),
                                np.maximum(curvature, curvature_late))  # fmt: skip
        else:
            explained = curvature
        self._mismatch = leak * self._mismatch + (off_trapezoid - explained)
        # a joint "moved" once its reading is encoder_moved away from where it last moved: a frozen
        # encoder that dithers by a count or two does not count as moving
        moved = np.abs(r.q - self._q_moved) >= self._moved
        self._q_moved = np.where(moved, r.q, self._q_moved)
        # signed: a command going back and forth (tremor) about a still reading is not motion unseen
        self._unchanged = np.where(moved, 0.0, leak * self._unchanged + predicted)
        # at rest (nothing commanded, the modelled drive stopped): no leak, the stage must stay put. A joint still
        # moving when the rest starts (the stop reached the drive late) may run on, in its direction of motion,
        # as far as it brakes from its measured speed within the acceleration limit and a few lags (that speed
        # at most velocity_error's bound: a reading claiming more is that fault within a few cycles)
        # (plain floats: a numpy reduction on 5 values costs several us, and this runs every cycle)
        at_rest = not any_nonzero(q_dot_cmd) and all(
            abs(v) / b < 1e-3 for v, b in zip(v1.tolist(), self._velocity_bound_l, strict=True))  # fmt: skip
        if not at_rest:
            self._q_rest = None
        elif self._q_rest is None:
            self._q_rest = r.q.copy()
            speed = np.minimum(np.abs(r.q_dot), self._velocity_bound)
            braking = speed / (2.0 * self._drive.accel) + SETTLE_LAGS * self._drive.lag_s
            self._rest_allow = np.sign(r.q_dot) * speed * braking
        worst = _worst_ratio((r.q_dot - v1).tolist(), self._velocity_bound_l)
        self.peaks["velocity_error"] = max(self.peaks["velocity_error"], worst)
        self._velocity_off = self._velocity_off + 1 if worst > 1.0 else 0
        if self._velocity_off >= cfg.velocity_error_cycles:
            self._velocity_fault(r, v1)
        drift = np.zeros(5) if self._q_rest is None else self._rest_drift(r.q)
        values = (self._unchanged, self._mismatch, self._tracking, drift)  # in JOINT_CHECKS' order
        bounds = (self._frozen_bound, self._mismatch_bound, self._tracking_bound, self._rest_bound)
        for (name, what), value, bound in zip(JOINT_CHECKS, values, bounds, strict=True):
            self._check(name, value, bound, what)

    def _velocity_fault(self, r: JointReading, v1: np.ndarray) -> None:
        """``tracking_error``: the reading's velocities off the modelled drive's for too many cycles."""
        j = int(np.argmax(np.abs(r.q_dot - v1) / self._velocity_bound))
        unit = "mm/s" if self._units[j] == "m" else "mrad/s"
        raise SensorFault(
            "tracking_error",
            f"joint {JOINT_NAMES[j]}: velocity {1e3 * r.q_dot[j]:.2f} {unit} against {1e3 * v1[j]:.2f} {unit} "
            f"commanded for {self._velocity_off} cycles (bound {1e3 * self._velocity_bound[j]:g} {unit})",
        )

    def _check(self, name: str, value: np.ndarray, bound: np.ndarray, what: str) -> None:
        """The peak of ``|value| / bound`` kept; ``SensorFault(name)`` for the first joint beyond its bound."""
        worst = _worst_ratio(value.tolist(), bound.tolist())
        self.peaks[name] = max(self.peaks[name], worst)
        if worst > 1.0:
            self._bound_fault(name, int(np.argmax(np.abs(value) / bound > 1.0)), value, bound, what)

    def _bound_fault(self, name: str, j: int, value: np.ndarray, bound: np.ndarray, what: str) -> None:
        scale, unit = (1e3, "mm") if self._units[j] == "m" else (1e3, "mrad")
        raise SensorFault(
            name,
            f"joint {JOINT_NAMES[j]}: {scale * abs(value[j]):.3f} {unit} {what} (bound {scale * bound[j]:.3f} {unit})",
        )

    def _travel(
        self, v0: np.ndarray, command: np.ndarray, t_sent: float | None, t0: float, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The modelled drive's velocity and displacement ``dt`` after ``t0`` from ``v0`` under
        ``command``, sent at ``t_sent``: it holds until the drive's own timeout after it was sent (a
        stalled loop sends none), then zero."""
        held = dt if t_sent is None else min(max(t_sent + self._drive_timeout_s - t0, 0.0), dt)
        v1, travelled = self._drive.travel(v0, command, held)
        if held < dt:
            v1, coasting = self._drive.travel(v1, np.zeros_like(v1), dt - held)
            travelled = travelled + coasting
        return v1, travelled

    def _rest_drift(self, q: np.ndarray) -> np.ndarray:
        """Motion since the joints came to rest, less the run-on granted in each one's direction of motion."""
        drift = q - self._q_rest
        allow = self._rest_allow
        return np.where(drift * allow > 0.0, np.sign(drift) * np.maximum(np.abs(drift) - np.abs(allow), 0.0), drift)

    def _trapezoid_slack(self, dv: np.ndarray, dt: float) -> np.ndarray:
        """The most a motion whose acceleration stays within the drive's limit ``a`` can travel
        more or less than the trapezoid of its end velocities over ``dt``, for an end-to-end change
        ``dv``: (a^2 dt^2 - dv^2) / 4a (a triangle of velocity between the ends; 0 when the whole
        interval is needed to change by ``dv``)."""
        a = self._drive.accel
        return np.maximum(a * a * dt * dt - dv * dv, 0.0) / (4.0 * a)

    # ----------------------------------------------------------------- FBG
    def fbg(self, t: float, r: FbgReading, stale_s: float) -> None:
        """Age and frozen value of the FBG reading (``stale_s``: its age bound)."""
        age = t - r.t
        if age > stale_s:
            raise InvalidInput("fbg_stale", f"FBG reading is {1e3 * age:.1f} ms old (bound {1e3 * stale_s:g} ms).")
        _check_not_future("fbg", age)
        self._fbg_frozen.check(r.t, (*r.fs_body.tolist(), r.ftip, r.depth))

    def fbg_against_handle(self, t: float, fbg: FbgReading, handle: WrenchReading) -> None:
        """With the hand off the handle, the handle sensor feels the tissue's reaction: its
        lateral force must cancel the FBG's sclera force, up to the tip force."""
        cfg = self.cfg
        dt = 0.0 if self._fbg_handle_t is None else max(t - self._fbg_handle_t, 0.0)
        self._fbg_handle_t = t
        a = 1.0 - math.exp(-dt / cfg.fbg_mismatch_filter_s) if dt > 0 else 1.0
        self._fbg_handle += a * (fbg.fs_body + handle.wrench_body[:2] - self._fbg_handle)
        gap = float(np.hypot(*self._fbg_handle)) - abs(fbg.ftip)
        if gap > cfg.fbg_mismatch_N:
            self._fbg_mismatch(gap)

    def _fbg_mismatch(self, gap: float) -> None:
        raise SensorFault(
            "fbg_mismatch",
            f"FBG sclera force and handle sensor disagree by {1e3 * gap:.1f} mN "
            f"(bound {1e3 * self.cfg.fbg_mismatch_N:g} mN): a drifting or miscalibrated sensor",
        )

    # ----------------------------------------------------------------- handle
    def handle(self, t: float, r: WrenchReading) -> None:
        """Age, saturation and frozen value of the handle wrench."""
        self._handle_age(t, r)
        w = r.wrench_body
        over = np.abs(w) >= self._saturation
        if over.any():
            self._saturated(int(np.argmax(over)), w)
        self._handle_frozen.check(r.t, tuple(w.tolist()))

    def _handle_age(self, t: float, r: WrenchReading) -> None:
        age = t - r.t
        if age > self._handle_stale_s:
            raise InvalidInput(
                "handle_stale", f"handle wrench is {1e3 * age:.1f} ms old (bound {self.cfg.handle_stale_ms:g} ms)."
            )
        _check_not_future("handle", age)

    def _saturated(self, i: int, w: np.ndarray) -> None:
        axis = ("fx", "fy", "fz", "tx", "ty", "tz")[i]
        raise InvalidInput(
            "handle_saturated",
            f"handle sensor saturated on {axis} ({w[i]:.4g}, rated {self._saturation[i]:g}): the force is unknown.",
        )
