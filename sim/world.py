"""The simulated world behind the follower's backend interfaces.

One object plays the robot (``RobotBackend``), the FBG tool (``FbgBackend``) and the handle
force sensor (``HandleSensorBackend``), on its own virtual clock advanced by ``advance``.
It starts with the tool inserted through the trocar (``common.phantom.place_eye``): pivot at
the trocar, zero sclera force. A ``hand`` callable gives the operator's wrench on the
handle (cooperative modes); without one the hand is off the handle.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.config import SimConfig
from common.kinematics import Kinematics, SherModel
from common.phantom import place_eye
from common.readings import FbgReading, JointReading, WrenchReading
from sim.eye import Contact, tool_contact
from sim.faults import FaultSchedule
from sim.robot import SimRobot
from sim.sensors import FbgTool, HandleSensor, tissue_wrench_body

HandInput = Callable[[float, "SimWorld"], np.ndarray]  # (t, world) -> wrench (6,) at and in {B}


class SimWorld:
    def __init__(self, cfg: SimConfig, model: SherModel | None = None, hand: HandInput | None = None) -> None:
        self.cfg = cfg
        self.model = model if model is not None else SherModel()
        self._data_model = SherModel(self.model.urdf_path)  # own Pinocchio data: never shares the core's
        self.geometry, self.q_start = place_eye(self.model, cfg.eye, cfg.start)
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
            kin = self._data_model.kinematics(self.robot.q.copy())
            eye = self.cfg.eye
            contact = tool_contact(
                self.geometry,
                kin.p_spatial_tip,
                kin.tool_axis_spatial,
                eye.sclera_stiffness_N_m,
                eye.retina_stiffness_N_m,
            )
            self._cache = (self.robot.t, kin, contact)
        return self._cache[1], self._cache[2]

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
