"""The simulated PHANTOM Omni and the simulated surgeon who holds it.

``SimOmni`` is an ``InputDevice``: a stylus in a 160 x 120 x 70 mm workspace with the
Omni's position resolution, two buttons, and an actuator that records every force it is
asked to render. Its stylus is moved by an ``OmniOperator``: a surgeon who watches the
follower's tip (the newest ``measured`` sample, as through the microscope, with a reaction
delay), engages once the follower is there, steers the tip along a vessel of the phantom
just above the retina while pivoting about the trocar (imperfectly: that is where sclera
force comes from), with physiological tremor; clutches to re-centre the stylus near the
edge of the workspace; and re-engages when the follower went to hold and answers again.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from common.config import Config
from common.kinematics import SherModel
from common.messages import FollowerMeasured
from common.phantom import VESSEL_COLORS, place_eye, vessel_polylines
from common.readings import DeviceSample
from common.vec import rpy_matrix

Vision = Callable[[], FollowerMeasured | None]


class Tremor:
    """Band-limited physiological tremor: a sum of sinusoids in the band, random phases,
    scaled to the configured total RMS (over the three axes)."""

    def __init__(self, rms_m: float, band_hz: tuple[float, float], rng: np.random.Generator, n: int = 12) -> None:
        self.freq = rng.uniform(band_hz[0], band_hz[1], size=(3, n)) * 2 * math.pi
        self.phase = rng.uniform(0, 2 * math.pi, size=(3, n))
        # each sinusoid of amplitude a has RMS a / sqrt(2); 3 axes x n components share the RMS
        self.amplitude = rms_m * math.sqrt(2.0 / (3 * n))

    def at(self, t: float) -> np.ndarray:
        return self.amplitude * np.sin(self.freq * t + self.phase).sum(axis=1)


class OmniOperator:
    """The simulated surgeon's hand on the Omni (see the module docstring)."""

    def __init__(self, config: Config, vision: Vision, scale: Callable[[], float], seed: int = 0) -> None:
        cfg = config.sim.operator
        self.cfg = cfg
        self.vision = vision
        self.scale = scale
        self.rotation_scale = max(config.leader.rotation_scale, 1e-6)
        self.R_reg = rpy_matrix(config.leader.registration_rpy_deg)
        model = SherModel()
        self.eye, _ = place_eye(model, config.sim.eye, config.sim.start)
        lines = vessel_polylines(self.eye)
        start = VESSEL_COLORS.index(cfg.vessel)
        self.order = [VESSEL_COLORS[(start + k) % 4] for k in range(4)]
        # the tip follows each vessel hover_m above the retina (towards the eye's centre)
        self.paths = {c: self._hover(lines[c]) for c in self.order}
        self.rng = np.random.default_rng(seed)
        self.tremor = Tremor(cfg.tremor_rms_m, cfg.tremor_band_hz, self.rng)
        self._pivot_freq = self.rng.uniform(0.05, 0.3, size=(3, 2)) * 2 * math.pi
        self._pivot_phase = self.rng.uniform(0, 2 * math.pi, size=(3, 2))
        self.workspace = np.array(config.sim.omni.workspace_m)
        self.p_hand = np.zeros(3)  # where the hand holds the stylus, device frame (no tremor)
        self.R_hand = np.eye(3)
        self.engage = False
        self.clutch = False
        self.vessel_index = 0
        self.s = 0.0  # m travelled along the current vessel
        self.vessels_done = 0
        self._seen: deque[tuple[float, FollowerMeasured]] = deque()
        self._t_last: float | None = None
        self._t_press = math.inf  # when the engage button will be pressed
        self._t_hold: float | None = None  # since when the follower is seen in hold while engaged
        self._last_seq = -1
        self._view: FollowerMeasured | None = None
        self._view_t = -math.inf  # when the surgeon saw the sample they are reacting to
        self._t_engaged = math.inf

    # ----------------------------------------------------------------- geometry
    def _hover(self, line: np.ndarray) -> np.ndarray:
        inward = self.eye.center_spatial - line
        inward /= np.linalg.norm(inward, axis=1, keepdims=True)
        return line + self.cfg.hover_m * inward

    @property
    def vessel(self) -> str:
        return self.order[self.vessel_index % 4]

    def target(self) -> np.ndarray:
        """The point of the current vessel the surgeon is steering the tip to, in {S}."""
        path = self.paths[self.vessel]
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        along = np.concatenate([[0.0], np.cumsum(seg)])
        s = min(self.s, along[-1])
        i = min(int(np.searchsorted(along, s, side="right")) - 1, len(seg) - 1)
        f = (s - along[i]) / seg[i] if seg[i] > 0 else 0.0
        return path[i] + f * (path[i + 1] - path[i]), along[-1]

    def _believed_trocar(self, t: float, axis: np.ndarray) -> np.ndarray:
        """The pivot the hand rotates about: the trocar plus a slowly wandering error."""
        wander = np.sin(self._pivot_freq * t + self._pivot_phase).sum(axis=1) / 2.0
        wander -= axis * (wander @ axis)
        return self.eye.trocar_spatial + self.cfg.pivot_error_m * wander

    # ----------------------------------------------------------------- behaviour
    def _delayed_view(self, t: float) -> FollowerMeasured | None:
        m = self.vision()
        if m is not None and m.seq != self._last_seq:
            self._last_seq = m.seq
            self._seen.append((t, m))
        while self._seen and t - self._seen[0][0] >= self.cfg.reaction_s:
            self._view_t, self._view = self._seen.popleft()
        return self._view

    def update(self, t: float) -> None:
        dt = 0.0 if self._t_last is None else min(t - self._t_last, 0.05)
        self._t_last = t
        view = self._delayed_view(t)
        cfg = self.cfg
        if view is None:
            self.engage = False
            return
        # engage once the follower is seen (not in fault); re-engage after a hold
        if not self.engage:
            if view.state != "fault" and math.isinf(self._t_press):
                self._t_press = t + cfg.reaction_s
            if t >= self._t_press:
                self.engage, self._t_press, self._t_hold, self._t_engaged = True, math.inf, None, t
            return
        if self.clutch:  # re-centring the stylus; the follower holds meanwhile
            self._recentre(dt)
            if not self.clutch:
                self._t_engaged = t  # releasing the clutch engages anew
            return
        # a hold (or a restarted, idle follower) seen after engaging: it is not following us
        if view.state in ("hold", "idle") and self._view_t > self._t_engaged:
            self._t_hold = self._t_hold if self._t_hold is not None else t
            if t - self._t_hold > cfg.reaction_s:  # it stopped following: release, press again
                self.engage = False
                self._t_press = t + 0.2
            return
        self._t_hold = None
        if view.state != "following":
            return
        if cfg.task == "line":
            self._line(dt)
            return
        if (np.abs(self.p_hand) > self.workspace / 2 - cfg.clutch_margin_m).any():
            self.clutch = True
            return
        self._steer(view, dt, t)

    def _line(self, dt: float) -> None:
        """The "line" task: move the stylus by ``line_m`` at ``line_speed_m_s``, then hold still."""
        goal = np.array(self.cfg.line_m)
        rest = goal - self.p_hand
        step = self.cfg.line_speed_m_s * dt
        distance = float(np.linalg.norm(rest))
        self.p_hand = goal.copy() if distance <= step else self.p_hand + rest * (step / distance)

    def _recentre(self, dt: float) -> None:
        step = self.cfg.hand_speed_max_m_s * dt
        distance = np.linalg.norm(self.p_hand)
        if distance <= step:
            self.p_hand[:] = 0.0
            self.clutch = False
        else:
            self.p_hand -= self.p_hand * (step / distance)

    def _steer(self, view: FollowerMeasured, dt: float, t: float) -> None:
        cfg = self.cfg
        tip = np.array(view.tip)
        target, length = self.target()
        error = target - tip
        if np.linalg.norm(error) < 5e-4:  # on the vessel: move along it
            self.s += cfg.follow_speed_m_s * dt
            if self.s >= length:
                self.vessel_index += 1
                self.vessels_done += 1
                self.s = 0.0
        v_tip = cfg.position_gain_per_s * error
        speed = np.linalg.norm(v_tip)
        if speed > cfg.tip_speed_m_s:  # the surgeon does not run ahead of the tip they see
            v_tip *= cfg.tip_speed_m_s / speed
        v_hand = self.R_reg.T @ v_tip / max(self.scale(), 1e-3)
        speed = np.linalg.norm(v_hand)
        if speed > cfg.hand_speed_max_m_s:
            v_hand *= cfg.hand_speed_max_m_s / speed
        self.p_hand += v_hand * dt
        # pivot: point the tool from the target through the (believed) trocar
        R_tool = pin.exp3(np.array(view.rot))
        axis = R_tool[:, 2]
        desired = self._believed_trocar(t, axis) - target
        desired /= np.linalg.norm(desired)
        turn = np.cross(axis, desired)
        angle = math.atan2(np.linalg.norm(turn), float(axis @ desired))
        if np.linalg.norm(turn) > 1e-12:
            w = cfg.orientation_gain_per_s * angle * turn / np.linalg.norm(turn)
            w_hand = self.R_reg.T @ w / self.rotation_scale
            self.R_hand = pin.exp3(w_hand * dt) @ self.R_hand

    def hand_pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Stylus pose the hand produces now: where it holds it, plus tremor."""
        return self.p_hand + self.tremor.at(t), self.R_hand


class SimOmni:
    """``InputDevice``: the simulated PHANTOM Omni, held by an ``OmniOperator``."""

    name = "sim"

    def __init__(self, config: Config, operator: OmniOperator, history: int = 10000) -> None:
        self.operator = operator
        self.half = np.array(config.sim.omni.workspace_m) / 2
        self.resolution = config.sim.omni.resolution_m
        self.max_force_N = 3.3  # the Omni's peak force (SensAble spec); beyond, it saturates
        self.rendered: deque[tuple[float, np.ndarray]] = deque(maxlen=history)
        self.rendered_count = 0
        self.rendered_max_N = 0.0
        self._t = 0.0

    def read(self, t: float) -> DeviceSample:
        self._t = t
        self.operator.update(t)
        p, R = self.operator.hand_pose(t)
        p = np.clip(p, -self.half, self.half)
        p = np.round(p / self.resolution) * self.resolution
        return DeviceSample(
            t=t, p_device=p, R_device=R.copy(), engage=self.operator.engage, clutch=self.operator.clutch
        )

    def render_force(self, force_device: np.ndarray) -> None:
        f = np.asarray(force_device, dtype=float)
        size = float(np.linalg.norm(f))
        if size > self.max_force_N:
            f = f * (self.max_force_N / size)
            size = self.max_force_N
        self.rendered.append((self._t, f))
        self.rendered_count += 1
        self.rendered_max_N = max(self.rendered_max_N, size)

    def close(self) -> None:
        self.rendered.append((self._t, np.zeros(3)))
