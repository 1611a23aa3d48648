"""The eye phantom's geometry as data, and where it sits relative to the robot.

The phantom is a sphere (the paper's is 32 mm in diameter; a human eye is about 24 mm) with
a trocar on the sclera. Its frame is aligned with {S}, the pole towards the microscope (+z).
``place_eye`` puts the phantom so that the robot's start configuration has the tool
inserted through the trocar to the configured depth, pivot at the trocar, pointing at the
eye's centre: the simulated world starts there, and the monitor draws the same geometry.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import SimEyeConfig, SimStartConfig
from common.errors import ConfigError
from common.kinematics import TIP_FRAME, SherModel

VESSELS_PATH = Path(__file__).resolve().parent / "vessels.json"
VESSEL_COLORS = ("red", "green", "blue", "yellow")


@dataclass(frozen=True, slots=True)
class EyeGeometry:
    center_spatial: np.ndarray  # (3,) m, centre of the sphere in {S}
    radius: float  # m, outer (scleral) radius
    retina_radius: float  # m, the retina surface
    trocar_spatial: np.ndarray  # (3,) m, the entry port at rest, on the sphere


def trocar_direction(eye: SimEyeConfig) -> np.ndarray:
    """Unit vector from the eye's centre to the trocar, in {S}."""
    polar, azimuth = math.radians(eye.trocar_polar_deg), math.radians(eye.trocar_azimuth_deg)
    return np.array([math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)])


def place_eye(model: SherModel, eye: SimEyeConfig, start: SimStartConfig) -> tuple[EyeGeometry, np.ndarray]:
    """(phantom geometry in {S}, start joint configuration) for the configured start pose."""
    if not 0.0 < start.depth_m < 2.0 * (eye.radius_m - eye.retina_depth_m):
        raise ConfigError(f"sim.start.depth_m = {start.depth_m} m does not fit in an eye of radius {eye.radius_m} m.")
    z_body = trocar_direction(eye)  # the tool axis points out of the eye through the trocar
    # With R = Ry(q4) Rx(q5): z_B = (sin q4 cos q5, -sin q5, cos q4 cos q5).
    tilt = -math.asin(z_body[1])
    rotation = math.atan2(z_body[0], z_body[2])
    q_start = np.array([*start.stages_m, rotation, tilt], dtype=float)
    lim = model.limits
    if (q_start < lim.lower).any() or (q_start > lim.upper).any():
        raise ConfigError(f"the start configuration {q_start} lies outside the joint limits of the model.")
    g_tip = model.forward(q_start, TIP_FRAME)
    if not np.allclose(g_tip[:3, 2], z_body, atol=1e-9):
        raise ConfigError("the robot model's rotation/tilt joints do not produce the trocar direction.")
    p_tip = g_tip[:3, 3]
    trocar = p_tip + start.depth_m * z_body
    center = trocar - eye.radius_m * z_body
    geometry = EyeGeometry(
        center_spatial=center,
        radius=eye.radius_m,
        retina_radius=eye.radius_m - eye.retina_depth_m,
        trocar_spatial=trocar,
    )
    return geometry, q_start


def _unit(polar_deg: float, azimuth_deg: float) -> np.ndarray:
    polar, azimuth = math.radians(polar_deg), math.radians(azimuth_deg)
    return np.array([math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)])


def vessel_polylines(eye: EyeGeometry, spacing_m: float = 2e-4, path: Path = VESSELS_PATH) -> dict[str, np.ndarray]:
    """Each vessel as an (n, 3) polyline on the retina, in {S}, points about ``spacing_m`` apart."""
    data = json.loads(Path(path).read_text())["vessels"]
    out = {}
    for color, points in data.items():
        units = [_unit(p, a) for p, a in points]
        line = [units[0]]
        for a, b in zip(units[:-1], units[1:]):
            angle = math.acos(float(np.clip(a @ b, -1.0, 1.0)))
            n = max(int(math.ceil(angle * eye.retina_radius / spacing_m)), 1)
            for k in range(1, n + 1):  # spherical linear interpolation
                s = k / n
                v = (math.sin((1 - s) * angle) * a + math.sin(s * angle) * b) / math.sin(angle)
                line.append(v)
        out[color] = eye.center_spatial + eye.retina_radius * np.array(line)
    return out


def eye_and_vessels(
    eye: SimEyeConfig, start: SimStartConfig, model: SherModel | None = None
) -> tuple[EyeGeometry, dict[str, np.ndarray]]:
    """The phantom placed for the configured start pose, and its vessels on the retina."""
    geometry, _ = place_eye(model if model is not None else SherModel(), eye, start)
    return geometry, vessel_polylines(geometry)
