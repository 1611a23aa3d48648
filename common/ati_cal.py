"""ATI F/T calibration files (``FTxxxxx.cal``): six gauge voltages to a wrench.

The file is XML: ``FTSensor`` (``Serial``), ``Calibration`` (``ForceUnits``, ``TorqueUnits``) and one
``UserAxis`` per axis (``Name`` Fx..Tz, ``values``: that row of the matrix, one number per
gauge). As ATI's files say, the matrix is built from the ``UserAxis`` elements (``Axis`` ones
are ATI's internal version). Wrench = M (V - V_bias), converted here to N and N m.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError

AXES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
EXAMPLE_PATH = Path(__file__).resolve().parent / "ati_example_nano17.cal"
FORCE_UNITS = {"N": 1.0, "lbf": 4.4482216152605, "kgf": 9.80665}
TORQUE_UNITS = {"N-m": 1.0, "N-mm": 1e-3, "lbf-in": 0.1129848290276167, "lbf-ft": 1.3558179483314}


@dataclass(frozen=True)
class AtiCalibration:
    serial: str
    matrix_si: np.ndarray  # (6, 6): gauge volts -> N (rows 0-2) and N m (rows 3-5)


def load_ati_calibration(path: str | Path) -> AtiCalibration:
    where = f"ATI calibration {path}"
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise ConfigError(f"{where}: {exc.strerror or exc}; set hardware.galil_analog.cal_file.") from exc
    except ET.ParseError as exc:
        raise ConfigError(f"{where} is not XML: {exc}") from exc
    cal = root.find("Calibration") if root.tag != "Calibration" else root
    if cal is None:
        raise ConfigError(f"{where} has no Calibration element.")
    force, torque = cal.get("ForceUnits", "N"), cal.get("TorqueUnits", "N-m")
    if force not in FORCE_UNITS or torque not in TORQUE_UNITS:
        raise ConfigError(
            f"{where}: units {force!r}, {torque!r} are not among {list(FORCE_UNITS)}, {list(TORQUE_UNITS)}."
        )
    rows = {}
    for axis in cal.findall("UserAxis"):
        try:
            rows[axis.get("Name")] = [float(v) for v in axis.get("values", "").split()]
        except ValueError:
            raise ConfigError(f"{where}: UserAxis {axis.get('Name')} has a value that is not a number.") from None
    if sorted(rows) != sorted(AXES) or any(len(rows[a]) != 6 for a in AXES):
        raise ConfigError(f"{where}: needs UserAxis Fx, Fy, Fz, Tx, Ty, Tz with 6 values each, got {sorted(rows)}.")
    m = np.array([rows[a] for a in AXES])
    m[:3] *= FORCE_UNITS[force]
    m[3:] *= TORQUE_UNITS[torque]
    if not np.isfinite(m).all() or np.linalg.matrix_rank(m) < 6:
        raise ConfigError(f"{where}: the calibration matrix is not invertible.")
    return AtiCalibration(serial=root.get("Serial", ""), matrix_si=m)
