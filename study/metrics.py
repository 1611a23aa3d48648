"""Per-trial metrics of the paper's Table I, from a recording (``bridge.recording`` columns).

One function serves ``analyze`` (recordings from the robot or the simulation) and the study
(which computes its ``trials.csv`` from the very rows it writes), so the two always agree.

A trial's window runs from its first to its last sample in the ``following`` state: the
operator's task, without the set-up before engaging. Inside it, every sample counts (samples
are uniform in time at the follower's rate):

- ``mean_fs_N``, ``max_fs_N``: norm of the measured sclera force (FBG);
- ``mean_handle_force_N``, ``mean_handle_torque_Nm``: norms of the handle wrench;
- ``completion_time_s``: the window's length;
- ``pct_time_above_120mN``: share of samples with |Fs| above the 120 mN safety threshold;
- ``tracking_error_rms_m`` (ours; the paper has no accuracy metric): RMS distance from the
  tip, projected radially onto the retina, to the nearest vessel of the phantom, over the
  samples within ``TRACKING_BAND_M`` (2 mm) of a vessel: while following one, not while
  moving from one vessel to the next (a recording does not say which vessel was meant).
"""

from __future__ import annotations

import math

import numpy as np

SAFETY_N = 0.120
TRACKING_BAND_M = 0.002
METRICS: tuple[str, ...] = (
    "mean_fs_N",
    "max_fs_N",
    "mean_handle_force_N",
    "mean_handle_torque_Nm",
    "completion_time_s",
    "pct_time_above_120mN",
    "tracking_error_rms_m",
)
# (heading, unit, factor from SI) for the Markdown tables
DISPLAY = {
    "mean_fs_N": ("Mean sclera force", "mN", 1e3),
    "max_fs_N": ("Max sclera force", "mN", 1e3),
    "mean_handle_force_N": ("Mean handle force", "N", 1.0),
    "mean_handle_torque_Nm": ("Mean handle torque", "mNm", 1e3),
    "completion_time_s": ("Completion time", "s", 1.0),
    "pct_time_above_120mN": ("Time above 120 mN", "%", 1.0),
    "tracking_error_rms_m": ("Tracking error RMS", "mm", 1e3),
}


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` (n, 3) to the nearest of the segments a[i]-b[i] (m, 3)."""
    ab = b - a  # (m, 3)
    length2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
    out = np.empty(len(points))
    for start in range(0, len(points), 2048):  # bounded memory: 2048 x m x 3
        p = points[start : start + 2048, None, :]
        s = np.clip(np.einsum("nmj,mj->nm", p - a, ab) / length2, 0.0, 1.0)
        nearest = a + s[..., None] * ab
        out[start : start + 2048] = np.sqrt(((p - nearest) ** 2).sum(axis=2)).min(axis=1)
    return out


def tracking_error(tip: np.ndarray, center: np.ndarray, retina_radius: float, vessels: dict) -> np.ndarray:
    """Per sample: the tip projected radially onto the retina, to the nearest vessel, m."""
    radial = tip - center
    r = np.linalg.norm(radial, axis=1, keepdims=True)
    on_retina = center + retina_radius * radial / np.maximum(r, 1e-12)
    a = np.concatenate([line[:-1] for line in vessels.values()])
    b = np.concatenate([line[1:] for line in vessels.values()])
    return segment_distance(on_retina, a, b)


def following_window(state: np.ndarray) -> slice | None:
    idx = np.flatnonzero(state == "following")
    return slice(int(idx[0]), int(idx[-1]) + 1) if idx.size else None


def trial_metrics(cols: dict[str, np.ndarray], eye=None, vessels: dict | None = None) -> dict[str, float]:
    """Table I metrics of one trial's columns; ``eye``/``vessels`` give the tracking error."""
    window = following_window(cols["state"])
    if window is None:
        return dict.fromkeys(METRICS, math.nan)
    fs = cols["fs_norm_N"][window]
    force = np.linalg.norm(np.column_stack([cols[f"handle_f{a}_N"][window] for a in "xyz"]), axis=1)
    torque = np.linalg.norm(np.column_stack([cols[f"handle_t{a}_Nm"][window] for a in "xyz"]), axis=1)
    t = cols["t_s"][window]
    out = {
        "mean_fs_N": float(np.nanmean(fs)),
        "max_fs_N": float(np.nanmax(fs)),
        "mean_handle_force_N": float(np.nanmean(force)),
        "mean_handle_torque_Nm": float(np.nanmean(torque)),
        "completion_time_s": float(t[-1] - t[0]),
        "pct_time_above_120mN": 100.0 * float(np.mean(fs > SAFETY_N)),
        "tracking_error_rms_m": math.nan,
    }
    if eye is not None and vessels:
        tip = np.column_stack([cols[f"tip_{a}_m"][window] for a in "xyz"])
        err = tracking_error(tip, eye.center_spatial, eye.retina_radius, vessels)
        err = err[err < TRACKING_BAND_M]
        if err.size:
            out["tracking_error_rms_m"] = float(np.sqrt(np.mean(err**2)))
    return out


def split_trials(cols: dict[str, np.ndarray]) -> list[tuple[str, str, dict[str, np.ndarray]]]:
    """Contiguous runs of the same (trial, mode) in one recording: [(mode, trial, columns)]."""
    n = len(cols["t_s"])
    if n == 0:
        return []
    key = np.array([f"{a}\x00{b}" for a, b in zip(cols["trial"], cols["mode"])], dtype=object)
    cuts = [0, *(np.flatnonzero(key[1:] != key[:-1]) + 1).tolist(), n]
    out = []
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        part = {k: v[lo:hi] for k, v in cols.items()}
        out.append((str(cols["mode"][lo]), str(cols["trial"][lo]), part))
    return out
