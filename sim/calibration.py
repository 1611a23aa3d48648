"""The simulated robot's true kinematics: the controller's URDF plus a calibration error.

A real SHER is not its URDF: after a kinematic calibration, a lab is left with residual
errors in where each joint sits and how its axis points, and in the tool's length. The
simulated robot therefore moves by a perturbed copy of the model: each of the five joint
placements gets a translation error (normal, ``offset_m`` RMS per component) and a rotation
error (normal angle, ``misalignment_deg`` RMS, about a random axis), and the tip frame an
error of ``tool_length_m`` RMS along the tool, all drawn from ``seed``. The controller keeps
the nominal URDF, so its Jacobian, tip pose and tool axis are off by these amounts, as on the
real robot: a motion asked along one direction is made along a slightly different one, and
the tool axis the controller believes in is not the one the FBG sensor sits on.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from common.config import SimCalibrationConfig
from common.kinematics import TIP_FRAME, SherModel


def true_model(nominal: SherModel, cfg: SimCalibrationConfig, seed: int) -> SherModel:
    """A copy of ``nominal`` (own Pinocchio data) with the calibration error of ``cfg`` applied."""
    model = SherModel(nominal.urdf_path)
    if not cfg.enabled:
        return model
    rng = np.random.default_rng([seed, 14])
    m = model.model
    for j in range(1, m.njoints):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(cfg.misalignment_deg) * rng.normal()
        error = pin.SE3(pin.exp3(axis * angle), cfg.offset_m * rng.normal(size=3))
        m.jointPlacements[j] = m.jointPlacements[j] * error
    tip = m.getFrameId(TIP_FRAME)
    frame = m.frames[tip]
    placement = frame.placement.copy()
    placement.translation = placement.translation + np.array([0.0, 0.0, cfg.tool_length_m * rng.normal()])
    frame.placement = placement
    m.frames[tip] = frame
    model.data = m.createData()
    return model
