"""The simulated surgeon's hand on SHER's handle (the cooperative modes).

The same ``Surgeon`` as on the Omni (sight with a reaction delay, vessel task, imperfect
pivot, tremor) presses the foot pedal once the follower is seen and steers by pushing the
handle: the wrench that would produce the wanted motion through the admittance law, as a
practised user learns it (force = wanted body twist / admittance gain), plus the hand's
tremor as a force (tremor displacement x ``hand_stiffness_N_m``: the steady-hand robot is
stiff, so tremor becomes force on the handle rather than motion). The hand knows where the
handle is (proprioception, no delay); only the tip is seen late. It also feels the eye's
reaction on the tool through the handle and, as a practised user does, learns to push
against it: its wrench includes the reaction's opposite, low-passed with the time constant
``load_adaptation_s`` (a human adapts grip and push to a load in a few hundred ms). So, as
on the real robot, the cooperative user can drag the eye: force is felt, and overcome. The
pedal comes up when the task is done.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import Config
from common.vec import cross3
from sim.surgeon import Surgeon, Vision


class HandSurgeon(Surgeon):
    def __init__(self, config: Config, vision: Vision, **surgeon) -> None:
        """``surgeon``: the ``Surgeon`` options (seed, order, vessels, params)."""
        super().__init__(config, vision, **surgeon)
        adm = config.control.admittance
        self.inverse_gain = np.array([1.0 / adm.gain_linear_m_s_per_N] * 3 + [1.0 / adm.gain_angular_rad_s_per_Nm] * 3)
        self.pedal = False
        self._t_press = math.inf
        self._load = np.zeros(6)  # the push against the tissue's reaction the hand has learnt, {B}
        self._t_load: float | None = None

    def update(self, t: float) -> None:
        """Sight and the pedal, once per control period."""
        view = self.see(t)
        if view is None or self.done:
            self.pedal = False
            return
        if not self.pedal:
            if math.isinf(self._t_press) and view.state != "fault":
                self._t_press = t + self.cfg.reaction_s
            if t >= self._t_press:
                self.pedal, self._t_press = True, math.inf

    def wrench(self, t: float, world) -> np.ndarray:
        """``HandInput``: the wrench (6,) on the handle at and in {B}, N and Nm."""
        kin, _ = world.truth()
        R = kin.R_spatial_body
        tremor_force = R.T @ (self.cfg.hand_stiffness_N_m * self.tremor.at(t))
        dt = 0.0 if self._t_load is None else t - self._t_load
        self._t_load = t
        view = self._view
        if not self.pedal or view is None or view.state != "following":
            self._load[:] = 0.0
            return np.concatenate([tremor_force, np.zeros(3)])
        felt = world.tissue_wrench()
        self._load += (1.0 - math.exp(-dt / self.cfg.load_adaptation_s)) * (-felt - self._load)
        v_tip, w = self.steer(view, t)
        # velocity of the handle frame's origin for the wanted tip velocity and rotation
        v_origin = v_tip + cross3(w, kin.p_spatial_body - kin.p_spatial_tip)
        twist_body = np.concatenate([R.T @ v_origin, R.T @ w])
        wrench = self.inverse_gain * twist_body + self._load
        wrench[:3] += tremor_force
        return wrench
