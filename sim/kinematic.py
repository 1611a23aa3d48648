"""Simulated FBG tool and handle sensor that follow a robot measured elsewhere.

With a real (or emulated) robot and no real sensor, the eye phantom and the sensors of
``sim.world`` are evaluated at the measured joints each cycle (``follow``): the forces are
those a virtual eye, placed for ``sim.start``, would produce. Readings carry the time of
the joint reading they were computed from.
"""

from __future__ import annotations

from common.config import SimConfig
from common.kinematics import SherModel
from common.readings import FbgReading, JointReading, WrenchReading
from sim.world import make_world


class KinematicSensors:
    name = "sim"

    def __init__(self, cfg: SimConfig, model: SherModel) -> None:
        self.world = make_world(cfg, model)
        self._ready = False

    def follow(self, joints: JointReading) -> None:
        robot = self.world.robot
        robot.q = joints.q.copy()
        robot.v = joints.q_dot.copy()
        robot.t = joints.t
        self._ready = True

    def read_fbg(self) -> FbgReading:
        return self.world.read_fbg()

    def read_wrench(self) -> WrenchReading:
        return self.world.read_wrench()

    def close(self) -> None:
        pass
