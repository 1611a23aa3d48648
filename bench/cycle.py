"""``sher-teleop bench cycle``: one follower cycle against one bare Clarabel solve.

Runs the adaptive teleoperation scenario of ``simulate`` in virtual time and, for every
cycle, times ``FollowerCore.step`` (sensor checks, kinematics, operator input, control law,
adaptive controller, QP build, solve and clamp). The baseline is a bare Clarabel solver fed
the very same QP data in the same run (update + solve, the cheapest way to solve it), timed
right after each cycle; for reference, also a solver built and solved for that QP alone.
Printed: medians and p99s; last line JSON (``ratio`` against update + solve). Our cycle
calls Clarabel only when the (speed-scaled) unconstrained optimum leaves the box of the
joint position limits (otherwise it is the exact answer); the
share of cycles that needed Clarabel, and the median of those cycles alone, are printed too.
The baseline solves the box least squares of the position limits, the problem Clarabel gets
when a position limit binds; the speed limits scale the answer in closed form.
"""

from __future__ import annotations

import json
import time

import numpy as np

from common.config import Config
from common.modes import Mode
from follower.core import CycleInput
from follower.clarabel_box import ClarabelData, new_clarabel_solver
from follower.qp import CLOSED_FORM, build_problem
from sim.scripted import ScriptedLeader, triangle_sweep
from study.rigs import InProcessRig


def main(config: Config, cycles: int) -> dict:
    result = measure(config, cycles, triangle_sweep)
    limited = measure(config, cycles, lambda t: 0.01 * t, verbose=False)  # 10 mm/s asked: the 5 mm/s tip limit binds
    result["limited_ours_p50_us"] = limited["ours_p50_us"]
    result["limited_baseline_p50_us"] = limited["baseline_p50_us"]
    result["limited_clarabel_share"] = limited["clarabel_share"]
    result["limited_ratio"] = limited["ratio"]
    print(
        f"with the tip speed limit binding (10 mm/s asked): ours p50 {limited['ours_p50_us']:.1f} us, "
        f"{100 * limited['clarabel_share']:.0f} % of cycles through Clarabel, bare Clarabel p50 "
        f"{limited['baseline_p50_us']:.1f} us, ratio {limited['ratio']:.2f}"
    )
    print(json.dumps(result))
    return result


def measure(config: Config, cycles: int, x_of_t, verbose: bool = True) -> dict:
    rig = InProcessRig(config, Mode.ADAPTIVE_TELEOPERATION)
    leader = ScriptedLeader(lambda t: np.array([x_of_t(t), 0.0, 0.0]), engage_at=0.0)
    world, core = rig.world, rig.core
    bare = None
    data = None
    ours, base, fresh, used_clarabel = [], [], [], []
    newest = None
    for _ in range(cycles):
        t = world.t
        newest = leader.sample(t) or newest
        inp = CycleInput(
            t=t,
            joints=world.read_joints(),
            fbg=world.read_fbg(),
            handle=world.read_wrench(),
            servo=((newest, t),) if newest else (),
        )
        t0 = time.perf_counter()
        out = core.step(inp)
        world.command_joint_velocity(out.q_dot)
        t1 = time.perf_counter()
        if out.qp is not None:
            problem = build_problem(out.kin, out.v_des_body, rig.model.limits, config.qp, rig.dt)
            data = data or core._qp._data or ClarabelData(rig.model.limits.velocity, ClarabelData.nominal_scale(problem.H, rig.model.limits.velocity))
            P, q, A, b = data.fill(problem.H, problem.g, problem.box)  # the box problem our solver would be given
            if bare is None:
                bare = new_clarabel_solver(P, q, A, b)
            t2 = time.perf_counter()
            bare.update(P=P, q=q, A=A, b=b)
            bare.solve()
            t3 = time.perf_counter()
            new_clarabel_solver(P, q, A, b).solve()  # a solver built for this QP alone
            t4 = time.perf_counter()
            ours.append(t1 - t0)
            base.append(t3 - t2)
            fresh.append(t4 - t3)
            used_clarabel.append(out.qp.status not in CLOSED_FORM)
        world.advance(rig.dt)
    ours_us, base_us, fresh_us = 1e6 * np.array(ours), 1e6 * np.array(base), 1e6 * np.array(fresh)
    result = {
        "bench": "cycle",
        "cycles": len(ours),
        "ours_p50_us": float(np.median(ours_us)),
        "ours_p99_us": float(np.percentile(ours_us, 99)),
        "baseline_p50_us": float(np.median(base_us)),
        "baseline_p99_us": float(np.percentile(base_us, 99)),
        "build_and_solve_p50_us": float(np.median(fresh_us)),
    }
    used = np.array(used_clarabel)
    result["clarabel_share"] = float(used.mean())
    result["ours_clarabel_cycles_p50_us"] = float(np.median(ours_us[used])) if used.any() else float("nan")
    result["ours_shortcut_cycles_p50_us"] = float(np.median(ours_us[~used])) if (~used).any() else float("nan")
    result["ratio"] = result["ours_p50_us"] / result["baseline_p50_us"]
    result["ratio_vs_build_and_solve"] = result["ours_p50_us"] / result["build_and_solve_p50_us"]
    if not verbose:
        return result
    print(
        f"follower cycle   p50 {result['ours_p50_us']:7.1f} us   p99 {result['ours_p99_us']:7.1f} us"
        f"   ({len(ours)} cycles)"
    )
    print(
        f"  of which {100 * result['clarabel_share']:.0f} % needed Clarabel (p50 "
        f"{result['ours_clarabel_cycles_p50_us']:.1f} us); the others' unconstrained optimum was inside every limit "
        f"(p50 {result['ours_shortcut_cycles_p50_us']:.1f} us)"
    )
    print(f"bare Clarabel    p50 {result['baseline_p50_us']:7.1f} us   p99 {result['baseline_p99_us']:7.1f} us")
    print(f"Clarabel built and solved for each QP  p50 {result['build_and_solve_p50_us']:7.1f} us")
    fresh_ratio = result["ratio_vs_build_and_solve"]
    print(f"ratio (p50)      {result['ratio']:.2f}  (target <= 2.5; {fresh_ratio:.2f} against build + solve)")
    return result
