"""``sher-teleop fbg-tare``: the FBG tool's base wavelengths, averaged with the tool free of contact.

Connects to the HYPERION (``[hardware.hyperion]``), averages ``--samples`` peak frames, and
writes the calibration (``--calibration``, default ``hardware.hyperion.calibration_file``) with
these base wavelengths to ``--out`` (default: the same file). Prints the shifts from the old
base, so a drifted or broken grating shows.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from common.config import Config
from common.errors import SherTeleopError
from common.fbg_model import load_calibration
from follower.backends.hyperion import HyperionFbg


def run_fbg_tare(args, config: Config) -> int:
    cfg = config.hardware.hyperion
    source = args.calibration or cfg.calibration_file
    if not source:
        raise SherTeleopError(
            "fbg-tare needs the tool's calibration: --calibration FILE or hardware.hyperion.calibration_file."
        )
    calibration = load_calibration(source)
    out = Path(args.out or source)
    from dataclasses import replace

    backend = HyperionFbg(replace(cfg, tare_at_start=False), calibration)
    backend.connect()
    try:
        base = backend.tare(args.samples)
    finally:
        backend.close()
    calibration.with_base(base).save(out)
    shift_pm = 1e3 * (base - calibration.base_wavelengths_nm)
    print(f"fbg-tare: {args.samples} frames from HYPERION {backend.serial_number}; base wavelengths written to {out}")
    for i, (g, b, s) in enumerate(zip(calibration.gratings, base, shift_pm)):
        section = ("tip", "distal", "proximal")[i // 3]
        print(f"  {section:8s} channel {g[0]} peak {g[1]}: {b:.4f} nm ({s:+.1f} pm from the old base)")
    if np.abs(shift_pm - shift_pm.mean()).max() > 500:
        print("fbg-tare: a grating moved by more than 0.5 nm against the others: check the fibre", file=sys.stderr)
    return 0
