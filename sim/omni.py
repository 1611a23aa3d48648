"""The simulated PHANTOM Omni and the simulated surgeon who holds it.

``SimOmni`` is an ``InputDevice``: a stylus in a 160 x 120 x 70 mm workspace with the
Omni's position resolution, two buttons, and an actuator that records every force it is
asked to render. Its stylus is moved by an ``OmniOperator``: a surgeon who watches the
follower's tip (the newest ``measured`` sample, as through the microscope, with a reaction
delay), engages once the follower is there, steers the tip along a vessel of the phantom
just above the retina while pivoting about the trocar (imperfectly: that is where sclera
force comes from), with physiological tremor; clutches to re-centre the stylus near the
edge of the workspace; and re-engages when the follower went to hold and answers again.
Its fingers roll the stylus about the instrument's axis back and forth (``roll_amplitude_deg``
over ``roll_period_s``), as a hand does: SHER cannot roll, so the follower must ignore it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from common.config import Config
from common.messages import FollowerMeasured
from common.readings import DeviceSample
from common.vec import any_nonzero, norm, rpy_matrix
from sim.surgeon import Surgeon, Tremor, Vision

__all__ = ["OmniOperator", "SimOmni", "Tremor"]


class OmniOperator(Surgeon):
    """The simulated surgeon's hand on the Omni (see the module docstring).

    The hand is compliant: the force the Omni renders displaces the stylus by force /
    ``hand_stiffness_N_m``; and the surgeon yields to it voluntarily, moving the hand along
    it at ``haptic_yield_m_per_N_s`` (the force is the tissue's reaction: going with it
    unloads the sclera). Without haptic feedback both are zero.
    """

    def __init__(self, config: Config, vision: Vision, scale: Callable[[], float], **surgeon) -> None:
        """``surgeon``: the ``Surgeon`` options (seed, order, vessels, params)."""
        super().__init__(config, vision, **surgeon)
        self.scale = scale
        self.rotation_scale = max(config.leader.rotation_scale, 1e-6)
        self.R_reg = rpy_matrix(config.leader.registration_rpy_deg)
        self.workspace = np.array(config.sim.omni.workspace_m)
        self.p_hand = np.zeros(3)  # where the hand holds the stylus, device frame (no tremor)
        self.R_hand = np.eye(3)
        self.felt = np.zeros(3)  # N, the force the Omni renders on the hand, device frame
        self.engage = False
        self.clutch = False
        self._t_last: float | None = None
        self._t_press = math.inf  # when the engage button will be pressed
        self._t_hold: float | None = None  # since when the follower is seen in hold while engaged
        self._t_engaged = math.inf
        self._roll_phase = float(self.rng.uniform(0, 2 * math.pi))
        self._roll = None  # rad, the roll angle at the last move

    def feel(self, force_device: np.ndarray) -> None:
        self.felt = np.asarray(force_device, dtype=float)

    def update(self, t: float) -> None:
        dt = 0.0 if self._t_last is None else min(t - self._t_last, 0.05)
        self._t_last = t
        view = self.see(t)
        cfg = self.cfg
        if view is None:
            self.engage = False
            return
        if self.done:  # the task is over: let go of the engage button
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
        if any_nonzero(np.abs(self.p_hand) > self.workspace / 2 - cfg.clutch_margin_m):
            self.clutch = True
            return
        self._move(view, dt, t)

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

    def _move(self, view: FollowerMeasured, dt: float, t: float) -> None:
        v_tip, w = self.steer(view, t)
        v_hand = self.R_reg.T @ v_tip / max(self.scale(), 1e-3)
        v_hand += self.cfg.haptic_yield_m_per_N_s * self.felt
        speed = norm(v_hand)
        if speed > self.cfg.hand_speed_max_m_s:
            v_hand *= self.cfg.hand_speed_max_m_s / speed
        self.p_hand += v_hand * dt
        if any_nonzero(w):
            w_hand = self.R_reg.T @ w / self.rotation_scale
            self.R_hand = pin.exp3(w_hand * dt) @ self.R_hand
        phase = 2 * math.pi * t / self.cfg.roll_period_s + self._roll_phase
        roll = math.radians(self.cfg.roll_amplitude_deg) * math.sin(phase)
        if view.rot is None:  # a refused joint reading this cycle: the axis is unknown, roll on later
            return
        if self._roll is not None and roll != self._roll:
            # about the instrument's axis as the surgeon sees it, in the device frame
            axis = self.R_reg.T @ pin.exp3(np.array(view.rot, dtype=float))[:, 2]
            self.R_hand = pin.exp3(axis * (roll - self._roll) / self.rotation_scale) @ self.R_hand
        self._roll = roll

    def hand_pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Stylus pose the hand produces now: where it holds it, plus tremor, plus the give of the
        hand under the rendered force."""
        if self.cfg.task == "line":  # the scripted "line" hand holds the stylus rigidly
            return self.p_hand + self.tremor.at(t), self.R_hand
        return self.p_hand + self.tremor.at(t) + self.felt / self.cfg.hand_stiffness_N_m, self.R_hand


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
        p = np.minimum(np.maximum(p, -self.half), self.half)
        p = np.round(p / self.resolution) * self.resolution
        return DeviceSample(
            t=t, p_device=p, R_device=R.copy(), engage=self.operator.engage, clutch=self.operator.clutch
        )

    def render_force(self, force_device: np.ndarray) -> None:
        f = np.asarray(force_device, dtype=float)
        size = norm(f)
        if size > self.max_force_N:
            f = f * (self.max_force_N / size)
            size = self.max_force_N
        self.rendered.append((self._t, f))
        self.operator.feel(f)
        self.rendered_count += 1
        self.rendered_max_N = max(self.rendered_max_N, size)

    def close(self) -> None:
        self.rendered.append((self._t, np.zeros(3)))


def make_sim_omni(config: Config, vision: Callable[[], FollowerMeasured | None], scale: Callable[[], float],
                  reference: bool = False, **surgeon) -> SimOmni:  # fmt: skip
    """The simulated Omni in the hand of an ``OmniOperator`` (``surgeon``: its ``Surgeon`` options):
    compiled (``sim.omni_compiled``), or this module's numpy reference."""
    if reference:
        return SimOmni(config, OmniOperator(config, vision, scale, **surgeon))
    from sim.omni_compiled import CompiledOmniOperator, CompiledSimOmni  # the compiler loads only here

    return CompiledSimOmni(config, CompiledOmniOperator(config, vision, scale, **surgeon))
