"""The simulated world as the live follower's backend, on the node's monotonic clock.

Before each cycle the node calls ``sync(t)``: the world advances by the real time elapsed
(a stall of the process is a stall of the world's clock too: the simulated velocity loop's
command timeout then brings the robot to rest, as a real controller's watchdog would).
Readings are stamped on the node's clock.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from common.config import SimConfig
from common.kinematics import SherModel
from common.readings import FbgReading, JointReading, WrenchReading
from sim.faults import SimulatedFault
from sim.world import HandInput, SimWorld

MAX_STEP_S = 0.002  # integrate the physics in steps no longer than this


class LiveSimBackend:
    name = "sim"

    def __init__(self, cfg: SimConfig, model: SherModel, t_start: float, hand: HandInput | None = None) -> None:
        self.world = SimWorld(cfg, model, hand)
        self._offset = t_start  # node time at world time 0

    def sync(self, t: float) -> None:
        """Advance the world to node time ``t`` (s)."""
        remaining = t - self._offset - self.world.t
        while remaining > 1e-9:
            step = min(remaining, MAX_STEP_S)
            self.world.advance(step)
            remaining -= step
        faults = self.world.faults
        if faults.kind == "loop-stall" and faults.once(self.world.t):
            time.sleep(faults.magnitude * 1e-3)  # the control thread blocks (sim.fault.kind=loop-stall)

    def pedal(self) -> bool:
        """The simulated surgeon keeps a foot on the cooperative pedal."""
        return True

    def read_joints(self) -> JointReading:
        faults = self.world.faults
        if faults.kind == "cycle-exception" and faults.once(self.world.t):
            raise SimulatedFault(f"simulated fault: cycle-exception at t = {self.world.t:.3f} s")
        r = self.world.read_joints()
        return replace(r, t=r.t + self._offset)

    def read_fbg(self) -> FbgReading:
        r = self.world.read_fbg()
        return replace(r, t=r.t + self._offset)

    def read_wrench(self) -> WrenchReading:
        r = self.world.read_wrench()
        return replace(r, t=r.t + self._offset)

    def command_joint_velocity(self, q_dot: np.ndarray) -> np.ndarray:
        return self.world.command_joint_velocity(q_dot)

    def power(self, on: bool) -> None:
        """Drive amplifiers on or off (the follower powers them off on a fault)."""
        self.world.power(on)

    def close(self) -> None:
        self.world.command_joint_velocity(np.zeros(5))
