"""The simulated surgeon: what the Omni operator and the cooperative hand share.

A ``Surgeon`` watches the follower's tip (the newest ``measured`` sample, as through the
microscope, with a reaction delay), follows the phantom's vessels in a given order just
above the retina, and steers: a tip velocity towards the point of the vessel it is at
(voluntary motion, re-planned at ``plan_hz``: a human's voluntary corrections are under
2 Hz), and a rotation that points the tool from that point through the trocar it
believes in (which wanders from the true one by ``pivot_error_m``: the imperfect pivot is
where sclera force comes from). Physiological tremor is band-limited noise of the
configured RMS (Riviere 2000: about 182 um RMS in 8-12 Hz). The eye turns slowly about its
centre (``sim.eye.EyeMotion``, the same motion as the world's): the surgeon sees the vessels
and the trocar where they were in the sample it reacts to.

``OmniOperator`` (``sim.omni``) turns the steering into stylus motion of the simulated
Omni, ``HandSurgeon`` (``sim.hand``) into a wrench on SHER's handle.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np
import pinocchio as pin

from common.config import Config, SimOperatorConfig
from common.messages import FollowerMeasured
from common.phantom import VESSEL_COLORS, eye_and_vessels
from common.vec import cross3, norm
from sim.eye import EyeMotion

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


class Surgeon:
    """Sight, task and steering of the simulated surgeon (see the module docstring).

    ``order``: the vessels in the order followed (default: from ``cfg.vessel`` round the
    four); ``vessels``: how many to follow before the task is done (None: forever, as the
    leader's ``sim`` device does); ``params``: the surgeon's parameters (default the
    configuration's ``sim.operator``; the study varies them per trial).
    """

    def __init__(
        self,
        config: Config,
        vision: Vision,
        seed: int = 0,
        order: Sequence[str] | None = None,
        vessels: int | None = None,
        params: SimOperatorConfig | None = None,
    ) -> None:
        cfg = params if params is not None else config.sim.operator
        self.cfg = cfg
        self.vision = vision
        self.eye, lines = eye_and_vessels(config.sim.eye, config.sim.start)
        self.eye_motion = EyeMotion(config.sim.eye_motion, config.sim.seed)
        if order is None:
            start = VESSEL_COLORS.index(cfg.vessel)
            order = [VESSEL_COLORS[(start + k) % 4] for k in range(4)]
        self.order = list(order)
        self.vessels = vessels
        self.paths = {c: self._hover(lines[c]) for c in self.order}
        self._along = {
            c: np.concatenate([[0.0], np.cumsum(norm_rows(np.diff(p, axis=0)))]) for c, p in self.paths.items()
        }
        self.rng = np.random.default_rng(seed)
        self.tremor = Tremor(cfg.tremor_rms_m, cfg.tremor_band_hz, self.rng)
        self._pivot_freq = self.rng.uniform(0.05, 0.3, size=(3, 2)) * 2 * math.pi
        self._pivot_phase = self.rng.uniform(0, 2 * math.pi, size=(3, 2))
        self.vessel_index = 0
        self.s = 0.0  # m travelled along the current vessel
        self.vessels_done = 0
        self._seen: deque[tuple[float, FollowerMeasured]] = deque()
        self._last_seq = -1
        self._view: FollowerMeasured | None = None
        self._view_t = -math.inf  # when the surgeon saw the sample they are reacting to
        self._plan_period = 1.0 / cfg.plan_hz
        self._t_plan = -math.inf
        self.v_tip = np.zeros(3)  # the current plan, {S}
        self.w = np.zeros(3)

    # ----------------------------------------------------------------- geometry
    def _hover(self, line: np.ndarray) -> np.ndarray:
        inward = self.eye.center_spatial - line
        inward /= np.linalg.norm(inward, axis=1, keepdims=True)
        return line + self.cfg.hover_m * inward

    @property
    def vessel(self) -> str:
        return self.order[self.vessel_index % len(self.order)]

    @property
    def done(self) -> bool:
        """Every vessel of the task followed (never, when ``vessels`` is None)."""
        return self.vessels is not None and self.vessels_done >= self.vessels

    def target(self) -> tuple[np.ndarray, float]:
        """(the point of the current vessel the surgeon steers the tip to in {S}, the vessel's length)."""
        path, along = self.paths[self.vessel], self._along[self.vessel]
        s = min(self.s, along[-1])
        i = min(int(np.searchsorted(along, s, side="right")) - 1, len(path) - 2)
        seg = along[i + 1] - along[i]
        f = (s - along[i]) / seg if seg > 0 else 0.0
        return path[i] + f * (path[i + 1] - path[i]), float(along[-1])

    def believed_trocar(self, t: float, axis: np.ndarray) -> np.ndarray:
        """The pivot the hand rotates about: the trocar plus a slowly wandering error."""
        wander = np.sin(self._pivot_freq * t + self._pivot_phase).sum(axis=1) / 2.0
        wander -= axis * (wander @ axis)
        return self.eye_motion.moved(self.eye, self._view_t).trocar_spatial + self.cfg.pivot_error_m * wander

    # ----------------------------------------------------------------- sight
    def see(self, t: float) -> FollowerMeasured | None:
        """The newest follower sample the surgeon has had time to react to."""
        m = self.vision()
        if m is not None and m.seq != self._last_seq:
            self._last_seq = m.seq
            self._seen.append((t, m))
        while self._seen and t - self._seen[0][0] >= self.cfg.reaction_s:
            self._view_t, self._view = self._seen.popleft()
        return self._view

    # ----------------------------------------------------------------- steering
    def steer(self, view: FollowerMeasured, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(tip velocity, angular velocity) in {S} the surgeon wants now; re-planned at plan_hz."""
        if view.tip is None or view.rot is None:  # the follower could not say where the tip is: wait
            return np.zeros(3), np.zeros(3)
        if t - self._t_plan < self._plan_period:
            return self.v_tip, self.w
        dt = min(t - self._t_plan, 0.05) if math.isfinite(self._t_plan) else 0.0
        self._t_plan = t
        cfg = self.cfg
        tip = np.array(view.tip)
        target, length = self.target()
        target = self.eye_motion.points(self.eye, target, self._view_t)  # where the eye was when seen
        error = target - tip
        if norm(error) < 5e-4:  # on the vessel: move along it
            self.s += cfg.follow_speed_m_s * dt
            if self.s >= length:
                self.vessel_index += 1
                self.vessels_done += 1
                self.s = 0.0
        if self.done:
            self.v_tip, self.w = np.zeros(3), np.zeros(3)
            return self.v_tip, self.w
        v_tip = cfg.position_gain_per_s * error
        speed = norm(v_tip)
        if speed > cfg.tip_speed_m_s:  # the surgeon does not run ahead of the tip they see
            v_tip *= cfg.tip_speed_m_s / speed
        # pivot: point the tool from the target through the (believed) trocar
        axis = pin.exp3(np.array(view.rot))[:, 2]
        desired = self.believed_trocar(t, axis) - target
        desired /= norm(desired)
        turn = cross3(axis, desired)
        size = norm(turn)
        w = np.zeros(3)
        if size > 1e-12:
            angle = math.atan2(size, float(axis @ desired))
            rate = min(cfg.orientation_gain_per_s * angle, cfg.angular_speed_max_rad_s)
            w = rate * turn / size
        self.v_tip, self.w = v_tip, w
        return v_tip, w


def norm_rows(x: np.ndarray) -> np.ndarray:
    return np.sqrt((x * x).sum(axis=1))
