"""``sher-teleop bench study``: simulated seconds per wall second of the full default study.

The baseline is the real-time rate (1 simulated second per wall second): the study runs
the follower at its control rate on a virtual clock, so ``speedup`` says how much faster
than the robot would the same work runs here. Last line: JSON with ``speedup``.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from study.modes import DEFAULT_SEED, PAPER_MODES
from study.runner import run_study


def main(trials: int, jobs: int | None, overrides) -> dict:
    with tempfile.TemporaryDirectory(prefix="sher-bench-study-") as tmp:
        s = run_study(trials, PAPER_MODES, DEFAULT_SEED, overrides, Path(tmp), jobs, progress=True)
    result = {
        "bench": "study",
        "trials": s["trials"],
        "jobs": s["jobs"],
        "simulated_s": round(s["simulated_s"], 1),
        "wall_s": round(s["wall_s"], 1),
        "speedup": round(s["speedup"], 2),
        "per_job_speedup": round(s["speedup"] / s["jobs"], 2),
        "incomplete": s["incomplete"],
    }
    print(f"study: {result['simulated_s']} simulated s in {result['wall_s']} wall s on {result['jobs']} jobs")
    print(json.dumps(result))
    return result
