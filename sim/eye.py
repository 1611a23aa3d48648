"""Physics of the eye phantom: sclera at the trocar and tip contact with the retina.

Sclera: the tissue pushes back on the shaft in proportion to the shaft's lateral offset
from the trocar's rest point (linear spring, stiffness ``k_sclera`` in N/m). Retina: a tip
beyond the retina surface meets a spring of stiffness ``k_retina``. Insertion depth is the
length of shaft inside the eye, measured along the tool axis from the trocar to the tip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.phantom import EyeGeometry
from common.vec import norm


@dataclass(frozen=True, slots=True)
class Contact:
    """True interaction forces (no sensor noise), all in {S}."""

    fs_spatial: np.ndarray  # (3,) N, force the tool applies to the sclera
    sclera_point: np.ndarray  # (3,) m, point of the shaft at the trocar
    ftip_spatial: np.ndarray  # (3,) N, force the tip applies to the retina
    depth: float  # m, shaft length inside the eye (<= 0: not inserted)


def tool_contact(
    eye: EyeGeometry, p_tip: np.ndarray, tool_axis: np.ndarray, k_sclera: float, k_retina: float
) -> Contact:
    """Forces of a straight tool with tip ``p_tip`` and unit axis ``tool_axis`` (tip -> handle)."""
    depth = float((eye.trocar_spatial - p_tip) @ tool_axis)
    sclera_point = p_tip + depth * tool_axis
    if depth > 0.0:
        fs = k_sclera * (sclera_point - eye.trocar_spatial)
    else:
        fs = np.zeros(3)
    radial = p_tip - eye.center_spatial
    r = float(norm(radial))
    penetration = r - eye.retina_radius
    if depth > 0.0 and penetration > 0.0:
        ftip = k_retina * penetration * radial / r
    else:
        ftip = np.zeros(3)
    return Contact(fs_spatial=fs, sclera_point=sclera_point, ftip_spatial=ftip, depth=depth)
