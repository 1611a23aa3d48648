"""The simulated world as the live follower's backend, on the node's monotonic clock.

Before each cycle the node calls ``sync(t)``: the world advances by the real time elapsed
(a stall of the process is a stall of the world's clock too: the simulated velocity loop's
command timeout then brings the robot to rest, as a real controller's watchdog would).
Readings are stamped on the node's clock.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

import numpy as np

from common.config import SimConfig
from common.kinematics import SherModel
from common.readings import FbgReading, JointReading, WrenchReading
from sim.faults import SimulatedFault
from sim.world import HandInput, make_world

MAX_STEP_S = 0.002  # integrate the physics in steps no longer than this


class SyncedSurgeon(Protocol):
    pedal: bool

    def update(self, t: float) -> None: ...


class LiveSimBackend:
    name = "sim"

    def __init__(
        self, cfg: SimConfig, model: SherModel, t_start: float, hand: HandInput | None = None,
        surgeon: SyncedSurgeon | None = None,
    ) -> None:  # fmt: skip
        """``surgeon``: a simulated hand on the cooperative handle (its ``update(t)`` runs after each
        ``sync``, before the cycle reads the sensors; its ``pedal`` is the pedal); else a foot stays on it."""
        self.surgeon = surgeon
        self.world = make_world(cfg, model, hand)
        self.command_timeout_s = cfg.robot.command_timeout_s
        self._offset = t_start  # node time at world time 0
        self._injections: list[dict] = []  # per injection of sim.fault: when, and the true tip motion since
        self._tip_at_injection: np.ndarray | None = None

    def sync(self, t: float) -> None:
        """Advance the world to node time ``t`` (s)."""
        remaining = t - self._offset - self.world.t
        while remaining > 1e-9:
            step = min(remaining, MAX_STEP_S)
            self.world.advance(step)
            remaining -= step
        if self.surgeon is not None:
            self.surgeon.update(self.world.t)
        faults = self.world.faults
        if faults.kind != "none":
            self._watch_truth(faults)
        if faults.kind == "loop-stall" and faults.once(self.world.t):
            time.sleep(faults.magnitude * 1e-3)  # the control thread blocks (sim.fault.kind=loop-stall)

    def _watch_truth(self, faults) -> None:
        """The true tip motion while each injection lasts (one-shot kinds: until the next one;
        what the fault tests and benchmark report)."""
        n_before = faults.injections
        faults.episode(self.world.t)
        kin, _ = self.world.truth()
        if faults.injections > n_before and len(self._injections) < 1000:
            k = faults.injections - 1
            start = faults.cfg.at_s + k * faults.cfg.every_s
            cfg = faults.cfg
            length = cfg.duration_s or cfg.every_s or math.inf
            self._injections.append({"at_s": self._offset + start, "max_true_motion_m": 0.0})
            self._tip_at_injection = kin.p_spatial_tip.copy()
            self._window_end = start + length
        if self._tip_at_injection is not None and self.world.t <= self._window_end:
            moved = float(np.linalg.norm(kin.p_spatial_tip - self._tip_at_injection))
            last = self._injections[-1]
            last["max_true_motion_m"] = max(last["max_true_motion_m"], moved)

    def fault_report(self) -> dict:
        """The simulated fault: kind, and per injection its start (node clock, s) and the
        largest true tip motion from its start while it lasted (m)."""
        f = self.world.faults
        return {"kind": f.kind, "magnitude": f.magnitude, "injections": list(self._injections)}

    def pedal(self) -> bool:
        """The simulated surgeon's pedal (without one, a foot stays on it)."""
        return True if self.surgeon is None else bool(self.surgeon.pedal)

    def read_joints(self) -> JointReading:
        faults = self.world.faults
        if faults.kind == "cycle-exception" and faults.once(self.world.t):
            raise SimulatedFault(f"simulated fault: cycle-exception at t = {self.world.t:.3f} s")
        r = self.world.read_joints()  # (readings built directly: dataclasses.replace costs ~10 us each, every cycle)
        return JointReading(t=r.t + self._offset, q=r.q, q_dot=r.q_dot) if self._offset else r

    def read_fbg(self) -> FbgReading:
        r = self.world.read_fbg()
        return FbgReading(t=r.t + self._offset, fs_body=r.fs_body, ftip=r.ftip, depth=r.depth) if self._offset else r

    def read_wrench(self) -> WrenchReading:
        r = self.world.read_wrench()
        return WrenchReading(t=r.t + self._offset, wrench_body=r.wrench_body) if self._offset else r

    def command_joint_velocity(self, q_dot: np.ndarray) -> np.ndarray:
        return self.world.command_joint_velocity(q_dot)

    def power(self, on: bool) -> None:
        """Drive amplifiers on or off (the follower powers them off on a fault)."""
        self.world.power(on)

    def close(self) -> None:
        self.world.command_joint_velocity(np.zeros(5))
