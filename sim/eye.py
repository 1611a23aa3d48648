"""Physics of the eye phantom: sclera at the trocar and tip contact with the retina.

Sclera: the tissue pushes back on the shaft in proportion to the shaft's lateral offset
from the trocar's rest point (linear spring, stiffness ``k_sclera`` in N/m) and to the
offset's rate (damping); the trocar holds the shaft with friction along it. Retina: a tip
beyond the retina surface meets a spring of stiffness ``k_retina``. Insertion depth is the
length of shaft inside the eye, measured along the tool axis from the trocar to the tip.

The eye rotates slowly about its centre (``EyeMotion``: the surgeon's other hand
re-orients it); the trocar and the retina's vessels move with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from common.config import SimEyeMotionConfig
from common.phantom import EyeGeometry
from common.vec import norm

ZERO3 = np.zeros(3)
ZERO3.setflags(write=False)


@dataclass(frozen=True, slots=True)
class Contact:
    """True interaction forces (no sensor noise), all in {S}."""

    fs_spatial: np.ndarray  # (3,) N, force the tool applies to the sclera
    sclera_point: np.ndarray  # (3,) m, point of the shaft at the trocar
    ftip_spatial: np.ndarray  # (3,) N, force the tip applies to the retina
    depth: float  # m, shaft length inside the eye (<= 0: not inserted)
    f_axial_spatial: np.ndarray = field(default_factory=lambda: ZERO3)  # (3,) N, friction force the tool applies to the trocar


def tool_contact(
    eye: EyeGeometry,
    p_tip: np.ndarray,
    tool_axis: np.ndarray,
    k_sclera: float,
    k_retina: float,
    offset_rate: np.ndarray | None = None,
    depth_rate: float = 0.0,
    damping: float = 0.0,
    friction: float = 0.0,
    friction_speed: float = 1e-4,
) -> Contact:
    """Forces of a straight tool with tip ``p_tip`` and unit axis ``tool_axis`` (tip -> handle).

    ``offset_rate`` (m/s): rate of the shaft's lateral offset from the trocar, for the damping
    ``damping`` (N s/m); ``depth_rate`` (m/s): rate of insertion, for the trocar's friction
    ``friction`` (N), smoothed as tanh(depth_rate / friction_speed)."""
    depth = float((eye.trocar_spatial - p_tip) @ tool_axis)
    sclera_point = p_tip + depth * tool_axis
    f_axial = ZERO3
    if depth > 0.0:
        fs = k_sclera * (sclera_point - eye.trocar_spatial)
        if offset_rate is not None and damping > 0.0:
            lateral = offset_rate - tool_axis * float(offset_rate @ tool_axis)
            fs = fs + damping * lateral
        if friction > 0.0 and depth_rate != 0.0:
            # inserting (depth growing) drags the trocar inward, along -tool_axis
            f_axial = -friction * math.tanh(depth_rate / friction_speed) * tool_axis
    else:
        fs = np.zeros(3)
    radial = p_tip - eye.center_spatial
    r = float(norm(radial))
    penetration = r - eye.retina_radius
    if depth > 0.0 and penetration > 0.0:
        ftip = k_retina * penetration * radial / r
    else:
        ftip = np.zeros(3)
    return Contact(fs_spatial=fs, sclera_point=sclera_point, ftip_spatial=ftip, depth=depth, f_axial_spatial=f_axial)


class EyeMotion:
    """The eye's slow rotation about its centre: a rotation vector whose components are sums of
    two sinusoids (periods in ``cfg.period_s``, seeded), zero at t = 0 and bounded by
    ``cfg.amplitude_deg`` per axis. Deterministic in (config, seed, t): the world and the
    simulated surgeon, who sees the eye move, build the same one."""

    def __init__(self, cfg: SimEyeMotionConfig, seed: int) -> None:
        rng = np.random.default_rng([seed, 15])
        self.amplitude = math.radians(cfg.amplitude_deg)
        self.freq = 2 * math.pi / rng.uniform(cfg.period_s[0], cfg.period_s[1], size=(3, 2))
        self.phase = rng.uniform(0, 2 * math.pi, size=(3, 2))
        self._sin0 = np.sin(self.phase)

    def rotation_vector(self, t: float) -> np.ndarray:
        """rad, in {S}; each component within +-amplitude."""
        if self.amplitude == 0.0 or not math.isfinite(t):
            return np.zeros(3)
        s = np.sin(self.freq * t + self.phase) - self._sin0
        return self.amplitude * (s[:, 0] + s[:, 1]) / 4.0  # the sum over each row's two terms, without a reduction

    def rotation(self, t: float) -> np.ndarray:
        return pin.exp3(self.rotation_vector(t))

    def moved(self, eye: EyeGeometry, t: float) -> EyeGeometry:
        """The geometry at time t (the trocar turned about the centre)."""
        if self.amplitude == 0.0:
            return eye
        R = self.rotation(t)
        c = eye.center_spatial  # (built directly: dataclasses.replace costs tens of us, every cycle)
        return EyeGeometry(center_spatial=c, radius=eye.radius, retina_radius=eye.retina_radius,
                           trocar_spatial=c + R @ (eye.trocar_spatial - c))  # fmt: skip

    def points(self, eye: EyeGeometry, points: np.ndarray, t: float) -> np.ndarray:
        """Points fixed to the eye (e.g. on the retina), where they are at time t."""
        if self.amplitude == 0.0:
            return points
        return eye.center_spatial + (points - eye.center_spatial) @ self.rotation(t).T
