"""The handle's Nano17 as six gauge voltages on the Galil's analog inputs: a ``HandleSensorBackend``.

The voltages come with the joints, in the same data record (each axis block's analog input),
so this backend reads the ``GalilRobot``'s newest record: ``V = volts_per_count (counts -
zero_count)`` per gauge, ``wrench = M (V - V_bias)`` with ``M`` from the sensor's ATI ``.cal``
file (``common.ati_cal``), turned into {B} by ``rotation_rpy_deg``. ``connect`` (after the
robot's) averages ``bias_samples`` records into ``V_bias``: the hand must be off the handle.
The record stream's faults are the robot backend's.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin

from common.ati_cal import load_ati_calibration
from common.errors import SherTeleopError
from common.hardware_config import GalilAnalogConfig
from common.readings import WrenchReading
from follower.backends.galil import GalilRobot


class GalilAnalogHandle:
    name = "galil-analog"

    def __init__(self, cfg: GalilAnalogConfig, robot: GalilRobot) -> None:
        if not cfg.cal_file:
            raise SherTeleopError(
                "--handle galil-analog needs the sensor's ATI calibration: hardware.galil_analog.cal_file."
            )
        self.cfg = cfg
        self.robot = robot
        self.matrix = load_ati_calibration(cfg.cal_file).matrix_si
        self.R = pin.rpy.rpyToMatrix(*np.radians(cfg.rotation_rpy_deg))
        self.bias = np.zeros(6)
        self._reading: WrenchReading | None = None
        self._of: float | None = None

    def _volts(self, record) -> np.ndarray:
        counts = np.array([record.axes[a].analog_in for a in self.cfg.axes], dtype=float)
        return self.cfg.volts_per_count * (counts - self.cfg.zero_count)

    def connect(self) -> None:
        newest = self.robot._newest
        if newest is None or any(a not in newest[1].axes for a in self.cfg.axes):
            raise SherTeleopError(
                f"hardware.galil_analog.axes = {self.cfg.axes!r}: the Galil's record does not hold all of them."
            )
        total, n, last = np.zeros(6), 0, None
        deadline = time.monotonic() + self.robot.cfg.connect_timeout_s
        while n < self.cfg.bias_samples:
            if time.monotonic() > deadline:
                raise SherTeleopError(f"only {n} data records for the handle sensor's bias in time.")
            t, record = self.robot._newest
            if t != last:
                last, n = t, n + 1
                total += self._volts(record)
            else:
                time.sleep(0.0005)
        self.bias = total / self.cfg.bias_samples

    def read_wrench(self) -> WrenchReading:
        t, record = self.robot._newest
        if self._of != t:
            w = self.matrix @ (self._volts(record) - self.bias)
            self._reading = WrenchReading(t=t, wrench_body=np.concatenate([self.R @ w[:3], self.R @ w[3:]]))
            self._of = t
        return self._reading

    def close(self) -> None:
        pass
