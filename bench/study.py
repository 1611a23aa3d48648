"""``sher-teleop bench study``: simulated seconds per wall second of the full default study.

The baseline is the real-time rate (1 simulated second per wall second): the study runs
the follower at its control rate on a virtual clock, so ``speedup`` says how much faster
than the robot would the same work runs here. Before the study, one adaptive
teleoperation trial runs for a few simulated seconds with a timer on each part of a
simulated millisecond (``breakdown``): where the time goes, in us per simulated ms. Last
line: JSON with ``speedup`` and ``speedup_per_core``.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from bridge.recording import RowWriter, row
from common import jsonout
from study.modes import DEFAULT_SEED, PAPER_MODES
from study.runner import TrialSpec, prepare, run_study, teleoperation_rig, trial_seed

PARTS = {
    "follower core": ("follower.core", ("step",)),
    "world and sensors": ("world", ("read_joints", "read_fbg", "read_wrench", "command_joint_velocity", "advance")),
    "leader core": ("leader.core", ("step", "take_follower", "measured")),
    "surgeon and Omni": ("leader.device", ("read", "render_force")),
}


def _timed(totals: dict, part: str, method):
    clock = time.perf_counter

    def timed(*args, **kwargs):
        t0 = clock()
        try:
            return method(*args, **kwargs)
        finally:
            totals[part] += clock() - t0

    return timed


def breakdown(seconds: float = 5.0, mode: str = "adaptive-teleoperation") -> dict[str, float]:
    """Microseconds of this machine per simulated millisecond, per part of one study trial.

    Each part's methods are wrapped with a timer on the rig's objects (about 0.3 us per call
    of overhead, counted in the part). "node shells, wire and codec" is the rest of a step:
    the two live nodes' own work (the ``measured`` sample, echoes, latency, phase lock),
    encoding, the simulated wire, decoding by the links' intake rules.
    """
    config, order, params, seed = prepare(TrialSpec(mode, 1, trial_seed(DEFAULT_SEED, 1), (), ""))
    rig = teleoperation_rig(config, mode, order, params, seed)
    totals: dict[str, float] = defaultdict(float)
    for part, (path, methods) in PARTS.items():
        obj = rig
        for name in path.split("."):
            obj = getattr(obj, name)
        for method in methods:
            setattr(obj, method, _timed(totals, part, getattr(obj, method)))
    cycles = int(round(seconds / config.control.dt))
    with tempfile.TemporaryDirectory(prefix="sher-bench-breakdown-") as tmp:
        with RowWriter(Path(tmp) / "trial.csv", flush_s=1.0) as writer:
            write = _timed(totals, "recording row", lambda: writer.write(row(rig.measured, rig.servo,
                                                                             rig.leader_measured, "1")))  # fmt: skip
            t0 = time.perf_counter()
            for _ in range(cycles):
                rig.step()
                write()
            wall = time.perf_counter() - t0
    simulated_ms = cycles * config.control.dt * 1e3
    us = {part: 1e6 * totals[part] / simulated_ms for part in (*PARTS, "recording row")}
    us["node shells, wire and codec"] = 1e6 * wall / simulated_ms - sum(us.values())
    us["total"] = 1e6 * wall / simulated_ms
    return us


def main(trials: int, jobs: int | None, overrides, breakdown_s: float = 5.0) -> dict:
    parts = breakdown(breakdown_s)
    print(f"one adaptive teleoperation trial (the first {breakdown_s:g} simulated s), per simulated ms:")
    for part, us in parts.items():
        print(f"  {part:24s} {us:7.1f} us")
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
        # per core: the jobs share this machine's cores (two jobs on one core are not twice as fast)
        "speedup_per_core": round(s["speedup"] / min(s["jobs"], os.cpu_count() or 1), 2),
        "incomplete": s["incomplete"],
        "us_per_simulated_ms": {k: round(v, 1) for k, v in parts.items()},
    }
    print(f"study: {result['simulated_s']} simulated s in {result['wall_s']} wall s on {result['jobs']} jobs: "
          f"{result['speedup']:g}x real time, {result['speedup_per_core']:g}x per core (target 10)")  # fmt: skip
    print(jsonout.dumps(result))
    return result
