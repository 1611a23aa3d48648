"""The force model of a three-section FBG tool, and its calibration file.

The tool (He et al. 2014; JHU's mtsFBGInterrogator) carries three fibres around its shaft,
each with three gratings: one per section, at the ``tip`` and at two ``sclera`` sections
(``distal`` and ``proximal``, ``section_distance_m`` apart) outside the eye. Per section:

1. the wavelength shifts from the base wavelengths (``fbg-tare``, tool free of contact),
   ``dl = l - l_base`` (nm, 3 fibres);
2. temperature (and axial strain) shift the three gratings of a section alike: the mean is
   removed, ``dl_c = dl - mean(dl)`` (common-mode subtraction);
3. tip force (N, 2: x, y of {B}): ``F_tip = C_tip dl_c_tip``;
4. the bending at a sclera section ``k``, with the tip force's share removed by the coupling
   ``K_k`` (3x3): ``M_k = C_k P (dl_k - K_k dl_c_tip)`` (``P`` removes the mean) (N m, 2: the sclera force times its
   lever, ``F_s (s_k - depth)``, with ``s_k`` the section's distance from the tip);
5. sclera force (N, 2): ``F_s = (M_proximal - M_distal) / section_distance_m``, and the
   insertion depth ``depth = s_distal - (M_distal . F_s) / |F_s|^2`` where ``|F_s|`` is at least
   ``depth_min_force_N`` (else the last estimate is kept, from ``depth_default_m``).

``tool_to_body`` (2x2) turns the tool's x, y into {B}'s. ``inverse`` gives the wavelengths of
given forces (the emulated interrogator uses it). The file is JSON:

```json
{"format": "sher-teleop-fbg-calibration/1", "tool": "name",
 "gratings": [[channel, peak], ...],       // 9: tip fibres 1-3, distal 1-3, proximal 1-3
 "base_wavelengths_nm": [9 numbers],
 "C_tip_N_per_nm": 2x3, "C_distal_Nm_per_nm": 2x3, "C_proximal_Nm_per_nm": 2x3,
 "K_distal": 3x3, "K_proximal": 3x3,
 "distal_from_tip_m": s, "section_distance_m": d, "tool_to_body": 2x2,
 "depth_min_force_N": f, "depth_default_m": l}
```
``channel`` is the interrogator's channel (1-based), ``peak`` the grating's index among that
channel's peaks sorted by wavelength (0-based).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from common.errors import ConfigError

FORMAT = "sher-teleop-fbg-calibration/1"
EXAMPLE_PATH = Path(__file__).resolve().parent / "fbg_example_tool.json"
_P = np.eye(3) - np.full((3, 3), 1.0 / 3.0)  # removes the common mode of 3 shifts


@dataclass(frozen=True)
class FbgCalibration:
    tool: str
    gratings: tuple[tuple[int, int], ...]
    base_wavelengths_nm: np.ndarray  # (9,)
    C_tip: np.ndarray  # (2, 3) N/nm
    C_distal: np.ndarray  # (2, 3) N m/nm
    C_proximal: np.ndarray
    K_distal: np.ndarray  # (3, 3)
    K_proximal: np.ndarray
    distal_from_tip_m: float
    section_distance_m: float
    tool_to_body: np.ndarray  # (2, 2)
    depth_min_force_N: float
    depth_default_m: float

    def with_base(self, base_nm: np.ndarray) -> FbgCalibration:
        return replace(self, base_wavelengths_nm=np.asarray(base_nm, dtype=float).copy())

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "tool": self.tool,
            "gratings": [list(g) for g in self.gratings],
            "base_wavelengths_nm": self.base_wavelengths_nm.tolist(),
            "C_tip_N_per_nm": self.C_tip.tolist(),
            "C_distal_Nm_per_nm": self.C_distal.tolist(),
            "C_proximal_Nm_per_nm": self.C_proximal.tolist(),
            "K_distal": self.K_distal.tolist(),
            "K_proximal": self.K_proximal.tolist(),
            "distal_from_tip_m": self.distal_from_tip_m,
            "section_distance_m": self.section_distance_m,
            "tool_to_body": self.tool_to_body.tolist(),
            "depth_min_force_N": self.depth_min_force_N,
            "depth_default_m": self.depth_default_m,
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n")


def _matrix(doc: dict, key: str, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        m = np.array(doc[key], dtype=float)
    except KeyError:
        raise ConfigError(f"{where}: '{key}' is missing.") from None
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: '{key}' must be a {shape[0]}x{shape[1]} matrix of numbers.") from None
    if m.shape != shape or not np.isfinite(m).all():
        raise ConfigError(f"{where}: '{key}' must be a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}.")
    return m


def _number(doc: dict, key: str, where: str, positive: bool = True) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: '{key}' must be a number, got {value!r}.")
    if positive and value <= 0:
        raise ConfigError(f"{where}: '{key}' must be positive, got {value}.")
    return float(value)


def load_calibration(path: str | Path) -> FbgCalibration:
    """Read and check a calibration file; ``ConfigError`` names what is wrong."""
    where = f"FBG calibration {path}"
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"{where}: {exc.strerror or exc}; set hardware.hyperion.calibration_file.") from exc
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{where} is not JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ConfigError(f"{where}: 'format' must be {FORMAT!r}.")
    gratings = doc.get("gratings")
    if (
        not isinstance(gratings, list)
        or len(gratings) != 9
        or not all(isinstance(g, list) and len(g) == 2 and all(isinstance(x, int) for x in g) for g in gratings)
        or any(g[0] < 1 or g[1] < 0 for g in gratings)
        or len({tuple(g) for g in gratings}) != 9
    ):
        raise ConfigError(f"{where}: 'gratings' must list 9 different [channel >= 1, peak >= 0] pairs.")
    base = np.array(doc.get("base_wavelengths_nm", []), dtype=float)
    if base.shape != (9,) or not np.isfinite(base).all() or (base < 0).any():
        raise ConfigError(
            f"{where}: 'base_wavelengths_nm' must hold 9 wavelengths (nm); `sher-teleop fbg-tare` writes them."
        )
    cal = FbgCalibration(
        tool=str(doc.get("tool", "")),
        gratings=tuple((g[0], g[1]) for g in gratings),
        base_wavelengths_nm=base,
        C_tip=_matrix(doc, "C_tip_N_per_nm", (2, 3), where),
        C_distal=_matrix(doc, "C_distal_Nm_per_nm", (2, 3), where),
        C_proximal=_matrix(doc, "C_proximal_Nm_per_nm", (2, 3), where),
        K_distal=_matrix(doc, "K_distal", (3, 3), where),
        K_proximal=_matrix(doc, "K_proximal", (3, 3), where),
        distal_from_tip_m=_number(doc, "distal_from_tip_m", where),
        section_distance_m=_number(doc, "section_distance_m", where),
        tool_to_body=_matrix(doc, "tool_to_body", (2, 2), where),
        depth_min_force_N=_number(doc, "depth_min_force_N", where),
        depth_default_m=_number(doc, "depth_default_m", where),
    )
    for name in ("C_tip", "C_distal", "C_proximal"):
        if np.linalg.matrix_rank(getattr(cal, name) @ _P) < 2:
            raise ConfigError(f"{where}: {name} sees less than 2 directions once the common mode is removed.")
    return cal


class FbgForceModel:
    """Wavelengths (nm, 9, in ``gratings`` order) -> sclera force, tip force, depth (see above)."""

    def __init__(self, cal: FbgCalibration) -> None:
        self.cal = cal
        self.depth = cal.depth_default_m

    def forces(self, wavelengths_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(F_s in {B} (2,) N, F_tip in {B} (2,) N, depth m); ``depth`` keeps its last estimate
        while the sclera force is too small to locate the contact."""
        cal = self.cal
        d = np.asarray(wavelengths_nm, dtype=float) - cal.base_wavelengths_nm
        tip = _P @ d[0:3]
        f_tip = cal.C_tip @ tip
        m_distal = cal.C_distal @ (_P @ (d[3:6] - cal.K_distal @ tip))
        m_proximal = cal.C_proximal @ (_P @ (d[6:9] - cal.K_proximal @ tip))
        f_s = (m_proximal - m_distal) / cal.section_distance_m
        f2 = float(f_s @ f_s)
        if f2 >= cal.depth_min_force_N**2:
            self.depth = cal.distal_from_tip_m - float(m_distal @ f_s) / f2
        return cal.tool_to_body @ f_s, cal.tool_to_body @ f_tip, self.depth

    @staticmethod
    def inverse(
        cal: FbgCalibration, fs_body: np.ndarray, ftip_body: np.ndarray, depth_m: float, common_nm=(0.0, 0.0, 0.0)
    ) -> np.ndarray:
        """The 9 wavelengths (nm) that give these forces and depth, plus a common-mode shift per
        section (``common_nm``: temperature). Exact for any calibration whose matrices see 2
        directions after the common-mode removal."""
        return FbgInverse(cal)(fs_body, ftip_body, depth_m, common_nm)


class FbgInverse:
    """``FbgForceModel.inverse`` with the pseudo-inverses computed once (the emulator's, per frame)."""

    def __init__(self, cal: FbgCalibration) -> None:
        self.cal = cal
        self.body_to_tool = np.linalg.inv(cal.tool_to_body)
        self.tip = _P @ np.linalg.pinv(cal.C_tip @ _P)
        self.distal = _P @ np.linalg.pinv(cal.C_distal @ _P)
        self.proximal = _P @ np.linalg.pinv(cal.C_proximal @ _P)

    def __call__(self, fs_body, ftip_body, depth_m: float, common_nm=(0.0, 0.0, 0.0)) -> np.ndarray:
        cal = self.cal
        f_s = self.body_to_tool @ np.asarray(fs_body, float)
        tip = self.tip @ (self.body_to_tool @ np.asarray(ftip_body, float))
        s_distal = cal.distal_from_tip_m
        distal = cal.K_distal @ tip + self.distal @ (f_s * (s_distal - depth_m))
        proximal = cal.K_proximal @ tip + self.proximal @ (f_s * (s_distal + cal.section_distance_m - depth_m))
        shifts = np.concatenate([tip + common_nm[0], distal + common_nm[1], proximal + common_nm[2]])
        return cal.base_wavelengths_nm + shifts


def example_calibration() -> FbgCalibration:
    """The example tool shipped with the project (``common/fbg_example_tool.json``)."""
    return load_calibration(EXAMPLE_PATH)
