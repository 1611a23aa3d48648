"""The study's figures, like the paper's (matplotlib, PNG, headless):

- ``fig3_sclera_force.png``: sclera force x, y and norm of one adaptive teleoperation trial,
  with the 100 mN activation and 120 mN safety thresholds (paper Fig. 3);
- ``fig4_insertion_depth.png``: insertion depth over one trial of each mode (Fig. 4);
- ``fig5_mean_sclera_force.png``: mean sclera force of every trial of the adaptive modes (Fig. 5);
- ``max_sclera_force.png``: max sclera force per mode, every trial and the mean (ours).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from bridge.recording import load  # noqa: E402
from study.metrics import SAFETY_N, following_window  # noqa: E402
from study.modes import RECORDINGS, recording_path  # noqa: E402

ACTIVATION_N = 0.100


def _recording(out: Path, mode: str, trial: int) -> dict:
    return load(recording_path(out / RECORDINGS, mode, trial))


def _window(cols: dict) -> dict:
    w = following_window(cols["state"]) or slice(0, len(cols["t_s"]))
    part = {k: v[w] for k, v in cols.items()}
    part["t"] = part["t_s"] - part["t_s"][0] if len(part["t_s"]) else part["t_s"]
    return part


def write_figures(out: Path, results: Sequence[dict], modes: Sequence[str]) -> list[Path]:
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    written = []
    first = {m: min(r["trial"] for r in results if r["mode"] == m) for m in modes}

    example = "adaptive-teleoperation" if "adaptive-teleoperation" in modes else modes[0]
    c = _window(_recording(out, example, first[example]))
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(c["t"], 1e3 * c["fs_x_N"], lw=0.8, label="$F_{sx}$")
    ax.plot(c["t"], 1e3 * c["fs_y_N"], lw=0.8, label="$F_{sy}$")
    ax.plot(c["t"], 1e3 * c["fs_norm_N"], lw=1.0, color="k", label="$|F_s|$")
    ax.axhline(1e3 * ACTIVATION_N, ls="--", color="tab:orange", lw=0.8, label="activation 100 mN")
    ax.axhline(1e3 * SAFETY_N, ls="--", color="tab:red", lw=0.8, label="safety 120 mN")
    ax.set(xlabel="time (s)", ylabel="sclera force (mN)", title=f"Sclera force, {example}, trial {first[example]}")
    ax.legend(loc="upper right", fontsize=8)
    written.append(_save(fig, figures / "fig3_sclera_force.png"))

    depths = {}
    for mode in modes:
        c = _window(_recording(out, mode, first[mode]))
        depths[mode] = (c["t"], c["depth_m"], first[mode])
    written.append(_save(insertion_depth_figure(depths), figures / "fig4_insertion_depth.png"))

    adaptive = [m for m in modes if m.startswith("adaptive")]
    if adaptive:
        written.append(_save(mean_force_figure(results, adaptive), figures / "fig5_mean_sclera_force.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    for i, mode in enumerate(modes):
        values = [1e3 * r["max_fs_N"] for r in results if r["mode"] == mode]
        ax.scatter(np.full(len(values), i) + np.linspace(-0.15, 0.15, len(values)), values, s=10)
        ax.hlines(np.mean(values), i - 0.3, i + 0.3, color="k")
    ax.axhline(1e3 * SAFETY_N, ls="--", color="tab:red", lw=0.8)
    ax.set_xticks(range(len(modes)), modes, rotation=15, fontsize=8)
    ax.set(ylabel="max sclera force (mN)", title="Max sclera force per trial")
    written.append(_save(fig, figures / "max_sclera_force.png"))
    return written


def insertion_depth_figure(depths: dict[str, tuple[np.ndarray, np.ndarray, int]]):
    """Fig. 4: insertion depth over one trial of each mode (``depths``: mode -> time (s), depth (m),
    trial), one panel per mode on shared axes: the trials of one seed insert alike in the adaptive
    and the plain mode, so on one panel the four lines lie on top of each other and read as two."""
    fig, axes = plt.subplots(len(depths), 1, figsize=(8, 1.6 + 1.4 * len(depths)), sharex=True, sharey=True,
                             squeeze=False)  # fmt: skip
    for ax, (mode, (t, depth, trial)) in zip(axes[:, 0], depths.items()):
        ax.plot(t, 1e3 * depth, lw=0.9, color="tab:blue")
        ax.set_title(f"{mode}, trial {trial}", fontsize=9, loc="left")
        ax.set_ylabel("depth (mm)", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle("Tool insertion depth, one trial per mode")
    return fig


def mean_force_figure(results: Sequence[dict], modes: Sequence[str]):
    """Fig. 5: the mean sclera force of every trial of each of ``modes``, trials on a whole-number axis."""
    fig, axes = plt.subplots(1, len(modes), figsize=(5 * len(modes), 4), squeeze=False)
    for ax, mode in zip(axes[0], modes):
        rows = sorted((r for r in results if r["mode"] == mode), key=lambda r: r["trial"])
        values = np.array([1e3 * r["mean_fs_N"] for r in rows])
        ax.bar([r["trial"] for r in rows], values, color="tab:blue")
        ax.axhline(values.mean(), color="k", lw=1, label=f"mean {values.mean():.1f} mN")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # trial numbers, never 0.75, 1.25
        ax.set(xlabel="trial", ylabel="mean sclera force (mN)", title=mode)
        ax.legend(fontsize=8)
    return fig


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
