"""``sher-teleop bench cycle``: one follower cycle against one bare Clarabel solve.

Runs the adaptive teleoperation scenario of ``simulate`` in virtual time and, for every
cycle, times ``FollowerCore.step`` (sensor checks, kinematics, operator input, control law,
adaptive controller, QP build, solve and clamp). The baseline is a bare Clarabel solver fed
the same cycle's QP in the same run (update + solve, the cheapest way to solve it), timed
right after each cycle, with the constraints the cycle's optimizer keeps: the joint position
limits over the next cycle and the joint velocity limits (a box of 10 rows) and the tip speed
limit (a second-order cone of 4), as the QP was posed before its speed limits were taken out
of it (71c0074). Also printed: the same solver on the box of the position limits alone (what
the optimizer's fallback solves), and a solver built and solved for each QP. Our cycle solves
its QP in compiled code: closed form when no position limit binds, else the exact active set;
the share of cycles that needed the active set is printed too. Last line JSON (``ratio``:
p50 against the full baseline's update + solve; ``ratio_p99`` the same at p99).
"""

from __future__ import annotations

import json
import operator
import os
import re
import subprocess
import sys
import tempfile
import time

import clarabel
import numpy as np
from scipy import sparse

from common import jsonout
from common.config import Config
from common.modes import Mode
from follower.core import CycleInput
from follower.qp import build_problem
from follower.qp.clarabel_box import ClarabelData, clarabel_settings, new_clarabel_solver
from sim.scripted import ScriptedLeader, triangle_sweep
from study.rigs import InProcessRig


class FullClarabel:
    """Clarabel on the cycle's QP with every limit as a constraint (the baseline), built once and
    updated per cycle: scaled variables y = qd / v_max and objective as ``ClarabelData``; rows 0-4
    upper and 5-9 lower bounds (the position limits over the next cycle within the velocity
    limits), rows 10-13 the cone (tip_speed_max, J_tip diag(v_max) y)."""

    def __init__(self, v_max: np.ndarray) -> None:
        self.v_max = v_max
        self._data: ClarabelData | None = None
        rows = np.concatenate([[j, 5 + j, 11, 12, 13] for j in range(5)])
        A = sparse.csc_matrix((np.ones(len(rows)), (rows, np.repeat(np.arange(5), 5))), shape=(14, 5))
        A.sort_indices()
        upper = np.triu(np.ones((5, 5)))
        self._patterns = sparse.csc_matrix(upper), A
        self._A = np.empty((5, 5))  # column j: rows j, 5 + j, 11-13
        self._A[:, 0], self._A[:, 1] = 1.0, -1.0
        self._b = np.zeros(14)
        self._solver = None

    def fill(self, problem) -> tuple[np.ndarray, ...]:
        """(P values, q, A values, b) of ``problem``'s QP: the asked motion (before the prescale)."""
        if self._data is None:
            self._data = ClarabelData(self.v_max, ClarabelData.nominal_scale(problem.H, self.v_max))
        box = np.vstack([np.maximum(problem.lower, -self.v_max), np.minimum(problem.upper, self.v_max)])
        g = problem.g / problem.prescale if problem.prescale > 0.0 else problem.g
        P, q, _, b_box = self._data.fill(problem.H, g, box)
        self._b[:10] = b_box
        self._b[10] = problem.tip_speed_max
        np.multiply(problem.J_tip, -self.v_max, out=self._A[:, 2:].T)
        return P, q, self._A.ravel().copy(), self._b

    def new_solver(self, P_values, q, A_values, b):
        P, A = self._patterns[0].copy(), self._patterns[1].copy()
        P.data[:], A.data[:] = P_values, A_values
        cones = [clarabel.NonnegativeConeT(10), clarabel.SecondOrderConeT(4)]
        return clarabel.DefaultSolver(P, q, A, b, cones, clarabel_settings())

    def update_and_solve(self, P, q, A, b) -> None:
        if self._solver is None:
            self._solver = self.new_solver(P, q, A, b)
        else:
            self._solver.update(P=P, q=q, A=A, b=b)
        self._solver.solve()


def main(config: Config, cycles: int) -> dict:
    result = measure(config, cycles, triangle_sweep)
    limited = measure(config, cycles, lambda t: 0.01 * t, verbose=False)  # 10 mm/s asked: the 5 mm/s tip limit binds
    for key in ("ours_p50_us", "ours_p99_us", "baseline_p50_us", "baseline_p99_us", "active_set_share", "ratio",
                "ratio_p99"):  # fmt: skip
        result[f"limited_{key}"] = limited[key]
    print(
        f"with the tip speed limit binding (10 mm/s asked): ours p50 {limited['ours_p50_us']:.1f} us "
        f"p99 {limited['ours_p99_us']:.1f} us, bare Clarabel p50 {limited['baseline_p50_us']:.1f} us "
        f"p99 {limited['baseline_p99_us']:.1f} us: ratio p50 {limited['ratio']:.2f}, p99 {limited['ratio_p99']:.2f}"
    )
    print(jsonout.dumps(result))
    return result


def measure(config: Config, cycles: int, x_of_t, verbose: bool = True, counted: str | None = None) -> dict:
    """``counted`` ("step" or "clarabel"): that call goes through ``operator.call``, the one C function
    callgrind collects under ``instructions`` (nothing else in the loop calls it)."""
    step = (lambda inp: operator.call(core.step, inp)) if counted == "step" else None
    solve = (lambda *a: operator.call(full.update_and_solve, *a)) if counted == "clarabel" else None
    rig = InProcessRig(config, Mode.ADAPTIVE_TELEOPERATION)
    leader = ScriptedLeader(lambda t: np.array([x_of_t(t), 0.0, 0.0]), engage_at=0.0)
    world, core = rig.world, rig.core
    v_max = rig.model.limits.velocity
    full = FullClarabel(v_max)
    box_data = box_solver = None
    ours, base, box_only, fresh, used_active_set = [], [], [], [], []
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
        out = core.step(inp) if step is None else step(inp)
        t1 = time.perf_counter()
        world.command_joint_velocity(out.q_dot)  # (the simulated drive's work: not the core's)
        if out.qp is not None:
            problem = build_problem(out.kin, out.v_des_body, rig.model.limits, config.qp, rig.dt)
            P, q, A, b = full.fill(problem)
            t2 = time.perf_counter()
            full.update_and_solve(P, q, A, b) if solve is None else solve(P, q, A, b)
            t3 = time.perf_counter()
            full.new_solver(P, q, A, b).solve()  # a solver built for this QP alone
            t4 = time.perf_counter()
            box_data = box_data or ClarabelData(v_max, ClarabelData.nominal_scale(problem.H, v_max))
            Pb, qb, Ab, bb = box_data.fill(problem.H, problem.g, problem.box)  # the fallback's box problem
            if box_solver is None:
                box_solver = new_clarabel_solver(Pb, qb, Ab, bb)
            t5 = time.perf_counter()
            box_solver.update(P=Pb, q=qb, A=Ab, b=bb)
            box_solver.solve()
            t6 = time.perf_counter()
            ours.append(t1 - t0)
            base.append(t3 - t2)
            fresh.append(t4 - t3)
            box_only.append(t6 - t5)
            used_active_set.append(out.qp.status != "Unconstrained")
        world.advance(rig.dt)
    ours_us, base_us, fresh_us, box_us = (1e6 * np.array(x) for x in (ours, base, fresh, box_only))
    used = np.array(used_active_set, dtype=bool)
    result = {
        "bench": "cycle",
        "cycles": len(ours),
        "steps": cycles,
        "ours_p50_us": float(np.median(ours_us)),
        "ours_p99_us": float(np.percentile(ours_us, 99)),
        "baseline_p50_us": float(np.median(base_us)),
        "baseline_p99_us": float(np.percentile(base_us, 99)),
        "box_only_p50_us": float(np.median(box_us)),
        "build_and_solve_p50_us": float(np.median(fresh_us)),
        "active_set_share": float(used.mean()),
        # null, not NaN (which is not JSON), when no cycle of that kind ran
        "ours_active_set_cycles_p50_us": float(np.median(ours_us[used])) if used.any() else None,
        "ours_unconstrained_cycles_p50_us": float(np.median(ours_us[~used])) if (~used).any() else None,
        "fallbacks": core.qp_fallbacks,
    }
    result["ratio"] = result["ours_p50_us"] / result["baseline_p50_us"]
    result["ratio_p99"] = result["ours_p99_us"] / result["baseline_p99_us"]
    result["ratio_vs_build_and_solve"] = result["ours_p50_us"] / result["build_and_solve_p50_us"]
    if not verbose:
        return result
    print(
        f"follower cycle   p50 {result['ours_p50_us']:7.1f} us   p99 {result['ours_p99_us']:7.1f} us"
        f"   ({len(ours)} cycles; {100 * result['active_set_share']:.0f} % through the active set, "
        f"{result['fallbacks']} fell back to Clarabel)"
    )
    print(
        f"bare Clarabel, every limit (box + tip speed cone), update + solve   p50 {result['baseline_p50_us']:7.1f} us"
        f"   p99 {result['baseline_p99_us']:7.1f} us"
    )
    print(f"bare Clarabel, the position box alone, update + solve   p50 {result['box_only_p50_us']:7.1f} us")
    print(f"Clarabel built and solved for each QP (every limit)  p50 {result['build_and_solve_p50_us']:7.1f} us")
    print(
        f"ratio p50 {result['ratio']:.2f} (target <= 1.0), p99 {result['ratio_p99']:.2f} (target <= 2.0); "
        f"{result['ratio_vs_build_and_solve']:.2f} against build + solve"
    )
    return result


# ----------------------------------------------------------------- instructions, which noise does not move
TOTALS = re.compile(r"^(?:summary|totals):\s+(\d+)", re.MULTILINE)


def instructions(overrides: list[str], cycles: int) -> dict:
    """Instructions per call of the core's step and of the bare Clarabel update + solve, counted by
    valgrind's callgrind in two runs of the plain sweep (each collecting only inside the one call it
    counts, so start-up, the world and the timing are not counted). Needs valgrind."""
    if subprocess.run(["valgrind", "--version"], capture_output=True).returncode != 0:
        raise RuntimeError("--callgrind needs valgrind (apt-get install valgrind)")
    # numba's cache is per CPU: under valgrind's emulated CPU every kernel would be compiled anew, under
    # valgrind (tens of minutes). Kernels for a generic x86-64 are compiled once outside it, then loaded.
    env = {**os.environ, "PYTHONHASHSEED": "0", "NUMBA_CPU_NAME": "generic"}
    print("compiling the kernels for a generic CPU (once; valgrind's emulated CPU loads them)", flush=True)
    warm = subprocess.run([sys.executable, "-m", "bench.cycle", "step", "100", *overrides], capture_output=True,
                          text=True, env=env)  # fmt: skip
    if warm.returncode != 0:
        raise RuntimeError(f"the generic kernels did not build: {warm.stderr[-2000:]}")
    counts = {}
    for counted in ("step", "clarabel"):
        with tempfile.TemporaryDirectory() as tmp:
            out_file = os.path.join(tmp, "callgrind.out")
            command = ["valgrind", "--tool=callgrind", "--collect-atstart=no", "--toggle-collect=_operator_call",
                       f"--callgrind-out-file={out_file}", sys.executable, "-m", "bench.cycle", counted, str(cycles),
                       *overrides]  # fmt: skip
            print(f"counting the {counted}'s instructions under callgrind ({cycles} cycles; a few minutes)", flush=True)
            run = subprocess.run(command, capture_output=True, text=True, env=env)
            if run.returncode != 0:
                raise RuntimeError(f"callgrind run failed: {run.stderr[-2000:]}")
            calls = json.loads(run.stdout.strip().splitlines()[-1])[counted]
            with open(out_file) as f:
                total = int(TOTALS.search(f.read()).group(1))
            counts[counted] = total / calls
    result = {"bench": "cycle_instructions", "cycles": cycles, "step_instructions": counts["step"],
              "clarabel_instructions": counts["clarabel"], "ratio": counts["step"] / counts["clarabel"]}  # fmt: skip
    print(f"instructions per call: the core's step {counts['step']:,.0f}, bare Clarabel update + solve "
          f"{counts['clarabel']:,.0f}: ratio {result['ratio']:.2f} (target <= 1.0)")  # fmt: skip
    print(jsonout.dumps(result))
    return result


if __name__ == "__main__":  # the counted run of ``instructions``: bench.cycle step|clarabel CYCLES [overrides]
    from common.config import load_config
    from sim.scripted import triangle_sweep as _sweep

    _counted, _cycles = sys.argv[1], int(sys.argv[2])
    _result = measure(load_config(sys.argv[3:]), _cycles, _sweep, verbose=False, counted=_counted)
    print(jsonout.dumps({"step": _result["steps"], "clarabel": _result["cycles"]}))
