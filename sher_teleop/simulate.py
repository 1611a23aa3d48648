"""``sher-teleop simulate``: the live follower node on the simulated SHER, in virtual time.

A scripted operator sweeps the tool laterally, which loads the sclera (the pivot is not
kept at the trocar): in the teleoperation modes it sends increments that move the tip back
and forth along spatial x; in the cooperative modes its hand pushes the handle back and
forth along body x. The summary shows what the adaptive controller does to the sclera force.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from common.codec import encode_servo
from common.config import Config
from common.events import Kind
from common.modes import Mode
from sim.scripted import ScriptedLeader, triangle_sweep
from study.rigs import FollowerNodeRig, Trace

PUSH_N = 1.0  # cooperative hand force
PUSH_PERIOD_S = 4.0


def _hand(t: float, world) -> np.ndarray:
    sign = 1.0 if (t % PUSH_PERIOD_S) < PUSH_PERIOD_S / 2 else -1.0
    return np.array([sign * PUSH_N, 0, 0, 0, 0, 0])


def run(config: Config, mode: Mode, duration_s: float, progress: bool = True) -> dict:
    """Run the scenario for ``duration_s`` simulated seconds and return the summary: the live
    follower node on the simulated SHER and a virtual clock, the scripted leader's samples
    crossing the simulated wire (the real codec and intake); the QP timed on the host's clock."""
    rig = FollowerNodeRig(config, mode, hand=None if mode.is_teleoperation else _hand, timer=time.perf_counter)
    leader = ScriptedLeader(lambda t: np.array([triangle_sweep(t), 0.0, 0.0]), engage_at=0.01)
    trace = Trace()
    n = int(round(duration_s / config.control.dt))
    step = max(n // 20, 1)
    for k in range(n):
        sample = leader.sample(rig.t) if mode.is_teleoperation else None
        if sample is not None:
            rig.wire.put(rig.keys.servo_cr_of(sample.leader), encode_servo(sample))
        out = rig.step()
        trace.record(out, rig.world, rig.follower.core.compliance)
        if progress and (k % step == 0 or k == n - 1):
            print(f"\rsimulating {mode}: {100 * (k + 1) / n:5.1f} %", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    a = trace.arrays()
    fs = np.linalg.norm(a["fs_body"], axis=1)
    activations = sum(1 for _, e in trace.events if e.kind == Kind.ADAPTIVE_ON)
    active = np.array([x or y for x, y in a["adaptive_active"]])
    tip_path = float(np.sum(np.linalg.norm(np.diff(a["tip"], axis=0), axis=1)))
    solve = a["qp_solve_s"][np.isfinite(a["qp_solve_s"])]
    return {
        "mode": str(mode),
        "duration_s": duration_s,
        "cycles": n,
        "final_state": a["state"][-1],
        "max_fs_mN": 1e3 * float(fs.max()),
        "mean_fs_mN": 1e3 * float(fs.mean()),
        "pct_time_above_120mN": 100.0 * float((fs > config.control.adaptive.safety_N).mean()),
        "pct_time_adaptive_active": 100.0 * float(active.mean()),
        "tip_path_mm": 1e3 * tip_path,
        "compliance_estimate_m_per_N": [float(x) for x in a["compliance"][-1]],
        "true_compliance_m_per_N": 1.0 / config.sim.eye.sclera_stiffness_N_m,
        "qp_solve_p50_us": 1e6 * float(np.median(solve)) if solve.size else math.nan,
        "rejected": dict(rig.follower.core.rejected),
        "adaptive_activations": activations,
    }


def format_summary(summary: dict) -> str:
    lines = [
        f"mode                      {summary['mode']}",
        f"simulated                 {summary['duration_s']:.1f} s ({summary['cycles']} cycles),"
        f" final state {summary['final_state']}",
        f"sclera force max / mean   {summary['max_fs_mN']:.1f} / {summary['mean_fs_mN']:.1f} mN",
        f"time above 120 mN         {summary['pct_time_above_120mN']:.1f} %",
        f"adaptive control active   {summary['pct_time_adaptive_active']:.1f} % of the time",
        f"tip path length           {summary['tip_path_mm']:.2f} mm",
        "compliance estimate x, y  "
        + ", ".join(f"{1e3 * c:.2f}" for c in summary["compliance_estimate_m_per_N"])
        + f" mm/N (true {1e3 * summary['true_compliance_m_per_N']:.2f})",
        f"adaptive activations      {summary['adaptive_activations']}",
        f"QP solve p50              {summary['qp_solve_p50_us']:.0f} us",
    ]
    return "\n".join(lines)
