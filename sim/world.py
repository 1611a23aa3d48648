"""The simulated world behind the follower's backend interfaces.

One object plays the robot (``RobotBackend``), the FBG tool (``FbgBackend``) and the handle
force sensor (``HandleSensorBackend``), on its own virtual clock advanced by ``advance``.
The robot moves by its true kinematics (``sim.calibration``: the controller's URDF plus a
calibration error), the eye rotates slowly about its centre (``sim.eye.EyeMotion``), the
sclera is a damped spring and the trocar holds the shaft with friction. It starts with the
true tool inserted through the trocar (the phantom placed as ``common.phantom.place_eye``
does, on the true tool): pivot at the trocar, zero sclera force. A ``hand`` callable gives the operator's wrench on the
handle (cooperative modes); without one the hand is off the handle.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.config import SimConfig
from common.kinematics import Kinematics, SherModel
from common.phantom import EyeGeometry, place_eye
from common.readings import FbgReading, JointReading, WrenchReading
from sim.calibration import true_model
from sim.eye import Contact, EyeMotion, tool_contact
from sim.faults import FaultSchedule
from sim.robot import SimRobot
from sim.sensors import FbgTool, HandleSensor, tissue_wrench_body

HandInput = Callable[[float, "SimWorld"], np.ndarray]  # (t, world) -> wrench (6,) at and in {B}


class SimWorld:
    def __init__(self, cfg: SimConfig, model: SherModel | None = None, hand: HandInput | None = None) -> None:
        self.cfg = cfg
        self.model = model if model is not None else SherModel()
        self._data_model = true_model(self.model, cfg.calibration, cfg.seed)  # own Pinocchio data
        nominal, self.q_start = place_eye(self.model, cfg.eye, cfg.start)
        self.geometry = _on_true_tool(nominal, self._data_model.kinematics(self.q_start), cfg.start.depth_m)
        self.eye_motion = EyeMotion(cfg.eye_motion, cfg.seed)
        self._previous: tuple[float, np.ndarray, float] | None = None  # (t, sclera offset, depth) for the rates
        self._rates = (np.zeros(3), 0.0)
        rng = np.random.default_rng(cfg.seed)
        self.robot = SimRobot(self.model.limits, cfg.robot, self.q_start)
        self.fbg_tool = FbgTool(cfg.fbg, rng)
        self.handle_sensor = HandleSensor(cfg.handle, rng)
        self.hand = hand
        self.faults = FaultSchedule(cfg.fault, self.model.limits.prismatic)
        self.powered = True
        self._cache: tuple[float, Kinematics, Contact] | None = None
        self._tissue: tuple[float, np.ndarray] | None = None

    @property
    def t(self) -> float:
        return self.robot.t

    def truth(self) -> tuple[Kinematics, Contact]:
        """True pose and contact forces now (cached per time step)."""
        if self._cache is None or self._cache[0] != self.robot.t:
            t = self.robot.t
            kin = self._data_model.kinematics(self.robot.q.copy())
            eye = self.cfg.eye
            geometry = self.eye_now()
            offset_rate, depth_rate = self._offset_rates(t, geometry, kin)
            contact = tool_contact(
                geometry,
                kin.p_spatial_tip,
                kin.tool_axis_spatial,
                eye.sclera_stiffness_N_m,
                eye.retina_stiffness_N_m,
                offset_rate=offset_rate,
                depth_rate=depth_rate,
                damping=eye.sclera_damping_N_s_m,
                friction=eye.trocar_friction_N,
                friction_speed=eye.friction_speed_m_s,
            )
            self._cache = (t, kin, contact)
        return self._cache[1], self._cache[2]

    def shift_eye(self, delta_spatial: np.ndarray) -> None:
        """Translate the eye (centre and trocar) by ``delta_spatial`` (m, {S}) now: a scenario's push on
        the eye. The sclera's rest point moves with it, without an impulse (the damping sees the
        offset's rate before and after the shift, not the shift itself)."""
        delta = np.asarray(delta_spatial, dtype=float)
        g = self.geometry
        self.geometry = EyeGeometry(
            center_spatial=g.center_spatial + delta,
            radius=g.radius,
            retina_radius=g.retina_radius,
            trocar_spatial=g.trocar_spatial + delta,
        )
        if self._previous is not None:
            t0, offset0, depth0 = self._previous
            axis = self.truth()[0].tool_axis_spatial
            lateral = delta - axis * float(delta @ axis)
            self._previous = (t0, offset0 - lateral, depth0 + float(delta @ axis))
        self._cache = None
        self._tissue = None

    def eye_now(self) -> EyeGeometry:
        """The eye as it is now (rotated about its centre by the eye motion)."""
        return self.eye_motion.moved(self.geometry, self.robot.t)

    def _offset_rates(self, t: float, eye: EyeGeometry, kin: Kinematics) -> tuple[np.ndarray, float]:
        """Rates (backward differences over the last step) of the shaft's offset from the trocar and of
        the insertion depth, for the sclera's damping and the trocar's friction."""
        axis = kin.tool_axis_spatial
        depth = float((eye.trocar_spatial - kin.p_spatial_tip) @ axis)
        offset = kin.p_spatial_tip + depth * axis - eye.trocar_spatial
        if self._previous is not None and t > self._previous[0]:
            t0, offset0, depth0 = self._previous
            self._rates = ((offset - offset0) / (t - t0), (depth - depth0) / (t - t0))
        self._previous = (t, offset, depth)
        return self._rates

    def tissue_wrench(self) -> np.ndarray:
        """The eye's reactions on the tool now, as a wrench at and in {B} (cached per time step:
        the handle sensor and the simulated hand both feel it)."""
        if self._tissue is None or self._tissue[0] != self.robot.t:
            kin, contact = self.truth()
            wrench = tissue_wrench_body(contact, kin.R_spatial_body, kin.p_spatial_body, kin.p_spatial_tip)
            self._tissue = (self.robot.t, wrench)
        return self._tissue[1]

    # RobotBackend
    def read_joints(self) -> JointReading:
        return self.faults.joints(self.t, self.robot.read_joints())

    def command_joint_velocity(self, q_dot: np.ndarray) -> np.ndarray:
        if not self.powered:
            return self.robot.command_joint_velocity(np.zeros(5))
        return self.robot.command_joint_velocity(self.faults.command(self.t, q_dot, self.robot.v))

    def power(self, on: bool) -> None:
        """Drive amplifiers on or off; off, the stages stop at once (non-backdrivable lead screws)
        and ignore commands."""
        self.powered = bool(on)
        if not on:
            self.robot.command_joint_velocity(np.zeros(5))
            self.robot.v[:] = 0.0

    # FbgBackend
    def read_fbg(self) -> FbgReading:
        kin, contact = self.truth()
        return self.faults.fbg(self.t, self.fbg_tool.measure(self.t, contact, kin.R_spatial_body))

    # HandleSensorBackend
    def read_wrench(self) -> WrenchReading:
        hand = np.zeros(6) if self.hand is None else np.asarray(self.hand(self.t, self), dtype=float)
        return self.faults.wrench(self.t, self.handle_sensor.measure(self.t, self.tissue_wrench(), hand))

    def advance(self, dt: float) -> None:
        if not self.powered:
            self.robot.v[:] = 0.0
        elif self.faults.runaway(self.t):  # a runaway drive needs no command to keep going
            self.command_joint_velocity(self.robot.command)
        self.robot.advance(dt)


def _on_true_tool(nominal: EyeGeometry, kin: Kinematics, depth: float) -> EyeGeometry:
    """The phantom placed on the true tool at the start: the trocar ``depth`` up the true shaft from
    the true tip, the centre one radius inward along it (the surgeon inserts the real tool)."""
    axis = kin.tool_axis_spatial
    trocar = kin.p_spatial_tip + depth * axis
    return EyeGeometry(
        center_spatial=trocar - nominal.radius * axis,
        radius=nominal.radius,
        retina_radius=nominal.retina_radius,
        trocar_spatial=trocar,
    )


def make_world(cfg: SimConfig, model: SherModel | None = None, hand: HandInput | None = None,
               reference: bool = False) -> SimWorld:  # fmt: skip
    """The simulated world: compiled (``sim.world_compiled``), or this module's numpy reference."""
    if reference:
        return SimWorld(cfg, model, hand)
    from sim.world_compiled import CompiledWorld  # the compiler loads only where a world runs

    return CompiledWorld(cfg, model, hand)
