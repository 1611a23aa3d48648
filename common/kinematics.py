"""SHER 2.1 kinematics in the loop: Pinocchio built from the project's URDF.

Frames (DESIGN.md): {S} spatial (robot base), {B} body (handle, where the wrench is
measured), {T} tip (orientation of {B}, shifted along -z_B by the tool length). The body
Jacobian is the paper's J_SB (eq. 4-5): V^b_SB = J_SB(q) q_dot with V = (v, w), linear first.
``common.poe`` is the paper's product of exponentials, kept as the test oracle.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from common.errors import ModelError
from common.messages import JOINT_NAMES

URDF_PATH = Path(__file__).resolve().parent / "urdf" / "sher21.urdf"
HANDLE_FRAME = "handle"
TIP_FRAME = "tool_tip"
N_JOINTS = 5


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Position limits (m or rad) and velocity limits (m/s or rad/s) from the URDF."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    prismatic: np.ndarray  # bool per joint


class Kinematics(NamedTuple):
    """What one control cycle needs from the model at a configuration q (immutable)."""

    q: np.ndarray
    R_spatial_body: np.ndarray  # 3x3, orientation of {B} (and {T}) in {S}
    p_spatial_body: np.ndarray  # (3,) m, handle frame origin in {S}
    p_spatial_tip: np.ndarray  # (3,) m, tool tip in {S}
    J_body: np.ndarray  # 6x5, body Jacobian of {B} expressed in {B} (paper's J_SB)
    J_tip_linear_spatial: np.ndarray  # 3x5, tip velocity in {S} per joint rate

    @property
    def tool_axis_spatial(self) -> np.ndarray:
        """z_B in {S}: unit vector from the tip towards the handle."""
        return self.R_spatial_body[:, 2]


class SherModel:
    """Pinocchio model of SHER 2.1 with the handle and tip frames looked up once."""

    def __init__(self, urdf_path: str | Path = URDF_PATH) -> None:
        path = Path(urdf_path)
        if not path.is_file():
            raise ModelError(f"robot model {path} does not exist; pass the path of a SHER URDF.")
        try:
            self.model = pin.buildModelFromUrdf(str(path))
        except Exception as exc:  # Pinocchio raises bare RuntimeError/ValueError
            raise ModelError(f"could not read the robot model {path}: {exc}") from exc
        names = tuple(self.model.names[1:])
        if names != JOINT_NAMES or self.model.nq != N_JOINTS:
            raise ModelError(f"robot model {path} has joints {names}; the controller expects {JOINT_NAMES}.")
        for frame in (HANDLE_FRAME, TIP_FRAME):
            if not self.model.existFrame(frame):
                raise ModelError(f"robot model {path} has no frame '{frame}'.")
        self.data = self.model.createData()
        self.urdf_path = path
        self._handle = self.model.getFrameId(HANDLE_FRAME)
        self._tip = self.model.getFrameId(TIP_FRAME)
        prismatic = np.array([j.shortname().startswith("JointModelP") for j in self.model.joints[1:]])
        self.limits = JointLimits(
            lower=np.array(self.model.lowerPositionLimit, dtype=float),
            upper=np.array(self.model.upperPositionLimit, dtype=float),
            velocity=np.array(self.model.velocityLimit, dtype=float),
            prismatic=prismatic,
        )
        tip_in_handle = self.forward(np.zeros(N_JOINTS), HANDLE_FRAME)
        tip_home = self.forward(np.zeros(N_JOINTS), TIP_FRAME)
        offset = (np.linalg.inv(tip_in_handle) @ tip_home)[:3, 3]
        self.tool_length = float(-offset[2])  # m, tip is at -tool_length along z_B
        if not np.allclose(offset[:2], 0.0) or self.tool_length <= 0.0:
            raise ModelError(f"in {path} the tip must lie on -z of the handle frame, got {offset}.")

    def forward(self, q: np.ndarray, frame: str = HANDLE_FRAME) -> np.ndarray:
        """Homogeneous transform g_S,frame(q) (4x4)."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[self.model.getFrameId(frame)].homogeneous.copy()

    def link_placements(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """g_S,link(q) (4x4) of every link of the URDF, by link name (for drawing the robot)."""
        model, data = self.model, self.data
        pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
        return {
            f.name: data.oMf[i].homogeneous.copy() for i, f in enumerate(model.frames) if f.type == pin.FrameType.BODY
        }

    def kinematics(self, q: np.ndarray) -> Kinematics:
        """Forward kinematics and Jacobians of {B} and {T} at q (one Pinocchio pass)."""
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        oMb = data.oMf[self._handle]
        return Kinematics(
            q=q,
            R_spatial_body=oMb.rotation.copy(),
            p_spatial_body=oMb.translation.copy(),
            p_spatial_tip=data.oMf[self._tip].translation.copy(),
            J_body=pin.getFrameJacobian(model, data, self._handle, pin.LOCAL),
            J_tip_linear_spatial=pin.getFrameJacobian(model, data, self._tip, pin.LOCAL_WORLD_ALIGNED)[:3],
        )
