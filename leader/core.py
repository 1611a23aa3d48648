"""The leader's pure core: engage and clutch, scaling and registration, haptics, latency.

Per cycle: read the device sample, decide whether motion is transmitted (operator present
and not clutched), and build the ``servo_cr`` sample: the cumulative increment since the
epoch began, in the follower's frame {S}:

    cp = cp_base + s R_reg (p_dev - p_anchor)
    R_cum = exp(s_rot log(R_reg R_dev R_anchor^T R_reg^T)) R_base,   cr = log(R_cum)

Every engage and clutch release starts a new epoch (the follower re-anchors); a scale change
re-anchors the device without a new epoch (``cp_base``/``R_base`` take the value reached),
so the commanded motion is continuous: nothing jumps. The returned sclera force is rendered
on the device, clamped to the Omni's continuous force, faded out when the follower's
samples are stale and zero unless engaged. Only a plausible force is rendered: follower
samples are taken in seq order (a lower seq only once the held one is older than the fade),
and a sclera force above ``security.force_max_N``, or one that changed faster than
``security.force_rate_N_s`` (plus a margin) since the previous rendered one, is not rendered:
a spoofed ``measured`` cannot push the surgeon's hand (docs/security.md).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from common import events as ev
from common.config import LeaderConfig, SecurityConfig, load_config
from common.events import CoreEvent, Kind
from common.latency import LatencyWindow
from common.messages import SCALE_MAX, SCALE_MIN, Echo, FollowerMeasured, LeaderLatency, LeaderMeasured, ServoCr
from common.vec import norm, rpy_matrix
from leader.device import DeviceSample

LATENCY_REFRESH_NS = 100_000_000  # leader/measured carries a latency summary at most this old


class LeaderOutput(NamedTuple):
    servo: ServoCr  # the sample to send this cycle
    echo: Echo | None  # echo of the newest follower sample, sent with it
    haptic_device: np.ndarray  # (3,) N, force rendered on the device
    transmitting: bool
    events: tuple[CoreEvent, ...]


ROTATION_TOLERANCE = 1e-6  # a device orientation further than this from orthonormal is not a rotation
POSE_DTYPES = (np.dtype(np.float64), np.dtype(np.float32))  # native byte order
# A hand on the stylus moves and turns slower than this; a sample further from the previous one than
# these rates over the time between them (at most JUMP_DT_MAX_S) plus the margins is a glitch.
DEVICE_SPEED_MAX_M_S, DEVICE_JUMP_MARGIN_M = 3.0, 0.015
DEVICE_TURN_MAX_RAD_S, DEVICE_JUMP_MARGIN_RAD = 40.0, 0.1
JUMP_DT_MAX_S = 0.01
DEVICE_SETTLE_NS = 100_000_000  # after a refused sample, the device must be good this long before motion resumes
JUMPED = "it moved further than a hand can since the previous sample"


def device_pose(device: DeviceSample) -> tuple[str | None, tuple[list, list] | None]:
    """(None, the pose as lists p, R) if a device sample is a pose (p: 3 finite numbers, R: a
    rotation matrix), else (why not, None).

    A driver's glitch (a zeroed transform, NaN, a reflection) would otherwise become a rotation
    of up to half a turn in the increments sent: the logarithm of a matrix that is not a rotation
    is whatever its formula makes of it."""
    p, R = device.p_device, device.R_device
    if not (p.__class__ is np.ndarray and p.shape == (3,) and R.__class__ is np.ndarray and R.shape == (3, 3)):
        return "the pose must be a 3-vector and a 3x3 matrix", None
    if not (p.dtype in POSE_DTYPES and R.dtype in POSE_DTYPES):  # (float16 made measured() raise; big-endian NaN)
        return "the pose must hold float32 or float64 numbers in the machine's byte order", None
    (x, y, z), (a, b, c) = p.tolist(), R.tolist()
    values = (x, y, z, *a, *b, *c)
    if not all(math.isfinite(v) for v in values):
        return "it holds a value that is not a finite number", None
    tol = ROTATION_TOLERANCE
    dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]  # noqa: E731
    if not (abs(dot(a, a) - 1) <= tol and abs(dot(b, b) - 1) <= tol and abs(dot(c, c) - 1) <= tol
            and abs(dot(a, b)) <= tol and abs(dot(a, c)) <= tol and abs(dot(b, c)) <= tol):  # fmt: skip
        return "its orientation is not orthonormal", None
    cross = (b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0])
    if dot(a, cross) <= 0.0:
        return "its orientation is a reflection, not a rotation", None
    return None, ((x, y, z), (a, b, c))


def device_jump(previous: tuple[int, list, list] | None, t_ns: int, p: list, R: list) -> str | None:
    """Why a pose (``p``, ``R`` as lists, at ``t_ns``) is not one a hand can reach from the
    ``previous`` one (t_ns, p, R), or None. A position glitch of centimetres, or an orientation
    read transposed (a valid rotation, a turn away), would otherwise be sent as one increment."""
    if previous is None:
        return None
    t0, p0, R0 = previous
    dt = min(max((t_ns - t0) * 1e-9, 0.0), JUMP_DT_MAX_S)
    moved = math.dist(p, p0)
    # the angle of R0^T R: trace(R0^T R) is the sum of the elementwise products
    trace = sum(u * v for row, row0 in zip(R, R0) for u, v in zip(row, row0))
    turned = math.acos(min(max(0.5 * (trace - 1.0), -1.0), 1.0))
    if (
        moved > DEVICE_SPEED_MAX_M_S * dt + DEVICE_JUMP_MARGIN_M
        or turned > DEVICE_TURN_MAX_RAD_S * dt + DEVICE_JUMP_MARGIN_RAD
    ):
        return f"{JUMPED} ({moved * 1e3:.1f} mm and {turned:.2f} rad in {dt * 1e3:.1f} ms)"
    return None


class LeaderCore:
    def __init__(
        self, cfg: LeaderConfig, leader_id: str, epoch_base: int, security: SecurityConfig | None = None
    ) -> None:
        """``epoch_base``: first epoch number minus one; take it from the wall clock (ms) so a
        restarted leader's epochs are always newer than the ones the follower has seen.
        ``security``: the force plausibility bounds (default: those of the defaults file)."""
        self.cfg = cfg
        self.security = security if security is not None else load_config().security
        self.rejected: Counter[str] = Counter()
        self._force: tuple[tuple[float, float], tuple[float, float, float], str | None, int] | None = None
        self.leader_id = leader_id
        self.scale = cfg.scale
        self.R_reg = rpy_matrix(cfg.registration_rpy_deg)
        self.epoch = epoch_base
        self.seq = 0
        self.transmitting = False
        self.latency = LatencyWindow(cfg.latency_window)
        self._latency_published: tuple[int, LeaderLatency] | None = None  # (when, summary) for leader/measured
        self.follower: FollowerMeasured | None = None
        self.follower_rx_ns = 0
        self.refused: str | None = None  # why the follower does not take our samples
        self._t0_ns = 0
        self._zero_motion(np.zeros(3), np.eye(3))
        self._device: DeviceSample | None = None
        self._device_problem: str | None = None  # why a device sample was refused, until it settled (None: good)
        self._settle_until_ns = 0  # no motion before this: the device was refused until DEVICE_SETTLE_NS before
        self._previous_pose: tuple[int, list, list] | None = None  # the last sample that was a pose: t_ns, p, R
        self._haptic = np.zeros(3)
        self._pending_scale: float | None = None

    # ----------------------------------------------------------------- requests
    def request_scale(self, scale: float) -> None:
        """Take a new motion scale at the next cycle (re-anchors, no jump)."""
        if not SCALE_MIN <= scale <= SCALE_MAX:
            raise ValueError(f"scale {scale} is outside [{SCALE_MIN}, {SCALE_MAX}]")
        self._pending_scale = float(scale)

    def take_follower(self, measured: FollowerMeasured, t_rx_ns: int) -> None:
        """The newest follower sample, received at ``t_rx_ns`` (leader clock)."""
        held = self.follower
        if held is not None and measured.seq == held.seq:
            return
        expiry_ns = (self.cfg.haptic_stale_ms + self.cfg.haptic_fade_ms) * 1e6
        if held is not None and measured.seq < held.seq and t_rx_ns - self.follower_rx_ns < expiry_ns:
            self.rejected["measured_order"] += 1  # reordered, or behind a spoofed seq until it fades
            return
        if measured.echo is not None and measured.echo.seq <= self.seq:
            self.latency.add_echo(measured.echo, t_rx_ns)
        self.follower, self.follower_rx_ns = measured, t_rx_ns
        if measured.fs is None or measured.rot is None:  # no valid sclera force this cycle: render nothing
            self._force = None
        elif self._force_plausible(measured, t_rx_ns, expiry_ns):
            self._force = (measured.fs, measured.rot, measured.leader, t_rx_ns)
        else:
            self.rejected["measured_force"] += 1

    def _force_plausible(self, m: FollowerMeasured, t_rx_ns: int, expiry_ns: float) -> bool:
        sec = self.security
        fx, fy = m.fs
        size = math.hypot(fx, fy)
        if not size <= sec.force_max_N:  # NaN (a rejected reading) fails too
            return False
        held = self._force
        if held is None or t_rx_ns - held[3] >= expiry_ns:
            return True  # nothing recent to compare with: the fade-in is the bound
        (hx, hy), dt_s = held[0], max(t_rx_ns - held[3], 0) * 1e-9
        return math.hypot(fx - hx, fy - hy) <= sec.force_rate_N_s * dt_s + sec.force_margin_N

    # ----------------------------------------------------------------- the cycle
    def step(
        self, t_ns: int, device: DeviceSample, follower: tuple[FollowerMeasured, int] | None = None,
        scale_request: float | None = None,
    ) -> LeaderOutput:  # fmt: skip
        """One cycle at ``t_ns`` on the device's sample; ``follower``, the newest follower sample
        and its receive time (ns), and ``scale_request`` are taken first (``take_follower``,
        ``request_scale``): with them the inputs replay the cycle exactly."""
        if follower is not None:
            self.take_follower(*follower)
        if scale_request is not None:
            self.request_scale(scale_request)
        events: list[CoreEvent] = []
        problem = self._check_device(t_ns, device)
        if problem is not None:
            self._refuse_device(t_ns, problem, events)
        elif self._device_problem is not None and t_ns >= self._settle_until_ns:
            self._device_problem = None
        want = self._device_problem is None and device.engage and not device.clutch
        if want and not self.transmitting:
            self._begin_epoch(t_ns, device)
            events.append(CoreEvent(Kind.ENGAGE, ev.BUTTON, f"engage: epoch {self.epoch}"))
        elif not want and self.transmitting:
            self.transmitting = False
            kind = Kind.CLUTCH if device.engage else Kind.RELEASE
            events.append(CoreEvent(kind, ev.BUTTON, kind.value))
        if self._pending_scale is not None:
            if self.transmitting:
                self._rebase(device)
            events.append(CoreEvent(Kind.SCALE, ev.REQUEST, f"scale {self.scale:g} -> {self._pending_scale:g}"))
            self.scale, self._pending_scale = self._pending_scale, None
        if self.transmitting:
            held = (self._cp.copy(), self._cr.copy(), self._R_cum.copy())
            dp, dr = self._pose(device)
            if not ServoCr.motion_ok(dp, dr, tuple(self._cp.tolist()), tuple(self._cr.tolist())):
                self._restore_motion(*held)
                self._refuse_device(t_ns, "the motion it makes is more than one servo_cr sample may carry", events)
                dp, dr = self._pose(device)
        else:
            dp, dr = self._pose(device)
        self.seq += 1
        servo = ServoCr(
            leader=self.leader_id,
            epoch=max(self.epoch, 0),
            seq=self.seq,
            t=t_ns,
            t0=min(self._t0_ns, t_ns),
            engaged=self.transmitting,
            scale=self.scale,
            dp=dp,
            dr=dr,
            cp=tuple(self._cp.tolist()),
            cr=tuple(self._cr.tolist()),
        )
        if problem is None:
            self._device = device
        self._haptic = self._haptic_force(t_ns)
        self._check_refusal()
        echo = None
        if self.follower is not None:
            echo = Echo(seq=self.follower.seq, t_origin=self.follower.t, t_rx=self.follower_rx_ns, t_tx=t_ns)
        return LeaderOutput(servo, echo, self._haptic, self.transmitting, tuple(events))

    def _check_device(self, t_ns: int, device: DeviceSample) -> str | None:
        """Why the device sample is not a pose, or not one a hand can reach from the previous pose
        while transmitting (``device_pose``, ``device_jump``); None if it is good. A pose becomes
        the previous one, a jumped one too (the device stays where it jumped: no second refusal)."""
        problem, lists = device_pose(device)
        if problem is None:
            pose = (t_ns, *lists)
            if self.transmitting and device.engage and not device.clutch:  # (otherwise nothing moves: a new
                # epoch anchors wherever the device then is)
                problem = device_jump(self._previous_pose, *pose)
            self._previous_pose = pose
        return problem

    def release_sample(self, t_ns: int) -> ServoCr | None:
        """A last sample with ``engaged`` false, so the follower holds at once (shutdown)."""
        if not self.transmitting:
            return None
        self.transmitting = False
        self.seq += 1
        return ServoCr(
            leader=self.leader_id, epoch=max(self.epoch, 0), seq=self.seq, t=t_ns, t0=min(self._t0_ns, t_ns),
            engaged=False, scale=self.scale, dp=(0.0, 0.0, 0.0), dr=(0.0, 0.0, 0.0),
            cp=tuple(self._cp.tolist()), cr=tuple(self._cr.tolist()),
        )  # fmt: skip

    def measured(self, t_ns: int, seq: int) -> LeaderMeasured:
        """The ``leader/measured`` sample describing this leader now."""
        d = self._device
        p = d.p_device if d is not None else np.zeros(3)
        rot = pin.log3(d.R_device) if d is not None else np.zeros(3)
        return LeaderMeasured(
            seq=seq,
            t=t_ns,
            leader=self.leader_id,
            engaged=bool(d.engage) if d is not None else False,
            clutch=bool(d.clutch) if d is not None else False,
            scale=self.scale,
            p_device=tuple(p.tolist()),
            rot_device=tuple(rot.tolist()),
            buttons=(bool(d.engage), bool(d.clutch)) if d is not None else (False, False),
            haptic=tuple(self._haptic.tolist()),
            latency=self._latency_summary(t_ns),
            epoch=max(self.epoch, 0),
        )

    # ----------------------------------------------------------------- helpers
    def _pose(self, device: DeviceSample) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The pose mapping of the module docstring (cp, R_cum, cr, while transmitting), and the
        increments (dp, dr) since the last sample sent, which they become."""
        if self.transmitting:
            self._cp = self._cp_base + self.scale * (self.R_reg @ (device.p_device - self._p_anchor))
            relative = self.R_reg @ device.R_device @ self._R_anchor.T @ self.R_reg.T
            self._R_cum = pin.exp3(self.cfg.rotation_scale * pin.log3(relative)) @ self._R_base
            self._cr = pin.log3(self._R_cum)
        dp = self._cp - self._last_sent_p
        dr = pin.log3(self._R_cum @ self._last_sent_R.T)
        self._last_sent_p, self._last_sent_R = self._cp.copy(), self._R_cum.copy()
        return tuple(dp.tolist()), tuple(dr.tolist())

    def _rendered(self, fs, rot, gain: float, limit: float, fade: float) -> np.ndarray:
        """-gain R_reg^T R_tip (fs x, fs y, 0), clamped to ``limit``, then times ``fade``."""
        R_tip = pin.exp3(np.array(rot))
        reaction_spatial = -(R_tip @ np.array([fs[0], fs[1], 0.0]))
        force = gain * (self.R_reg.T @ reaction_spatial)
        size = norm(force)
        if size > limit:
            force *= limit / size
        return fade * force  # clamp, then fade: a stale link always lowers what is rendered

    def _latency_summary(self, t_ns: int) -> LeaderLatency:
        """The latency summary for ``leader/measured``, computed at most every
        ``LATENCY_REFRESH_NS``: percentiles over the whole window 100 times a second would
        cost the loop up to milliseconds with a large window (the status answers are fresh)."""
        held = self._latency_published
        if held is None or not 0 <= t_ns - held[0] < LATENCY_REFRESH_NS:
            held = self._latency_published = (t_ns, self.latency.summary())
        return held[1]

    def _refuse_device(self, t_ns: int, problem: str, events: list[CoreEvent]) -> None:
        """No motion from this sample, nor until the device has been good for ``DEVICE_SETTLE_NS``
        (then a new epoch); said once per refusal, not once per sample of a flickering device."""
        self.rejected["device"] += 1
        said = self._device_problem
        if self.transmitting or said is None or problem.partition(" (")[0] != said.partition(" (")[0]:
            text = (f"device sample refused: {problem}; no motion until it has been a pose for "
                    f"{DEVICE_SETTLE_NS // 1_000_000} ms (a new epoch)")  # fmt: skip
            events.append(CoreEvent(Kind.RELEASE, ev.DEVICE, text))
        self.transmitting = False
        self._device_problem = problem
        self._settle_until_ns = t_ns + DEVICE_SETTLE_NS

    def _restore_motion(self, cp: np.ndarray, cr: np.ndarray, R_cum: np.ndarray) -> None:
        """Back to the motion of the last sample sent (a refused cycle's mapping is undone)."""
        self._cp, self._cr, self._R_cum = cp, cr, R_cum
        self._last_sent_p, self._last_sent_R = cp.copy(), R_cum.copy()

    def _zero_motion(self, p_anchor: np.ndarray, R_anchor: np.ndarray) -> None:
        """Nothing commanded yet in this epoch; the device is anchored at the given pose."""
        self._cp, self._cp_base, self._last_sent_p = np.zeros(3), np.zeros(3), np.zeros(3)
        self._cr = np.zeros(3)
        self._R_cum, self._R_base, self._last_sent_R = np.eye(3), np.eye(3), np.eye(3)
        self._p_anchor, self._R_anchor = p_anchor.copy(), R_anchor.copy()

    def _begin_epoch(self, t_ns: int, device: DeviceSample) -> None:
        self.epoch += 1
        self.transmitting = True
        self._t0_ns = t_ns
        self._zero_motion(device.p_device, device.R_device)

    def _rebase(self, device: DeviceSample) -> None:
        """Re-anchor at the current device pose, keeping the cumulative value reached."""
        self._cp_base = self._cp.copy()
        self._R_base = self._R_cum.copy()
        self._p_anchor = device.p_device.copy()
        self._R_anchor = device.R_device.copy()

    def _haptic_force(self, t_ns: int) -> np.ndarray:
        """Reaction of the sclera on the tool, in the device frame, clamped and faded."""
        cfg = self.cfg
        force = self._force
        if not self.transmitting or force is None or cfg.haptic_gain == 0.0 or force[2] != self.leader_id:
            return np.zeros(3)
        fs, rot, _, rx_ns = force
        age_ms = (t_ns - rx_ns) * 1e-6
        fade = 1.0 - (age_ms - cfg.haptic_stale_ms) / cfg.haptic_fade_ms
        fade = min(max(fade, 0.0), 1.0)
        if fade == 0.0:
            return np.zeros(3)
        return self._rendered(fs, rot, cfg.haptic_gain, cfg.haptic_max_N, fade)

    def _check_refusal(self) -> None:
        m = self.follower
        if self.transmitting and m is not None and m.leader not in (None, self.leader_id):
            self.refused = f"leader {m.leader!r} holds the engagement of the follower"
        elif m is not None and m.leader == self.leader_id:
            self.refused = None


def make_leader_core(
    cfg: LeaderConfig, leader_id: str, epoch_base: int, security: SecurityConfig | None = None, reference: bool = False
) -> LeaderCore:
    """The leader core: compiled (``leader.core_compiled``), or this module's numpy reference."""
    if reference:
        return LeaderCore(cfg, leader_id, epoch_base, security)
    from leader.core_compiled import CompiledLeaderCore  # the compiler loads only where a leader runs

    return CompiledLeaderCore(cfg, leader_id, epoch_base, security)
