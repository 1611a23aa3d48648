"""``sher-teleop bench cycle --robot galil``: what the real drivers cost in a follower cycle.

The emulated lab runs in a child process (``sher-teleop emulate``, with the follower's bounds
widened as in ``demo --emulated-hardware``: the emulators share this PC); this process runs the
follower core on the Galil, HYPERION and Net F/T drivers at 1 kHz on the wall clock, with a
scripted leader sweeping the tip, and times per cycle: the drivers' part (``sync``, the three
reads, the command) and the core's ``step``. The same loop on the simulated backend
(``sim.live``, whose ``sync`` integrates the simulated world) runs right after, as the
baseline. Printed: medians and p99s; last line JSON (``ratio``: the drivers' part against the
simulated backend's).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from common import jsonout
from common.config import Config, load_config
from common.kinematics import SherModel
from common.modes import Mode
from follower.backends.galil import GalilRobot
from follower.backends.hardware import HardwareBackend
from follower.backends.hyperion import HyperionFbg
from follower.backends.netft import NetFtHandle
from follower.core import CycleInput, FollowerCore
from sim.emulators.lab import SHARED_PC_BOUNDS
from sim.live import LiveSimBackend
from sim.scripted import ScriptedLeader, triangle_sweep


def run_cycles(backend, core: FollowerCore, cycles: int, period_s: float = 0.001) -> dict:
    t_start = time.monotonic()
    leader = ScriptedLeader(lambda t: np.array([triangle_sweep(t), 0.0, 0.0]), engage_at=0.0)
    io, compute, newest = [], [], None
    next_t = time.monotonic()
    for _ in range(cycles):
        now = time.monotonic()
        newest = leader.sample(now - t_start) or newest
        t0 = time.perf_counter()
        backend.sync(now)
        joints, fbg, handle = backend.read_joints(), backend.read_fbg(), backend.read_wrench()
        fault = backend.fault() if hasattr(backend, "fault") else None
        t1 = time.perf_counter()
        servo = ((newest, now),) if newest else ()
        out = core.step(CycleInput(now, joints, fbg, handle, servo, backend_fault=fault))
        t2 = time.perf_counter()
        backend.command_joint_velocity(out.q_dot)
        t3 = time.perf_counter()
        io.append(1e6 * ((t1 - t0) + (t3 - t2)))
        compute.append(1e6 * (t2 - t1))
        next_t += period_s
        time.sleep(max(next_t - time.monotonic(), 0.0))
    io_us, core_us = np.array(io), np.array(compute)
    return {
        "io_p50_us": float(np.median(io_us)), "io_p99_us": float(np.percentile(io_us, 99)),
        "core_p50_us": float(np.median(core_us)), "state": str(core.state), "fault": core.fault_reason,
    }  # fmt: skip


def main(config: Config, cycles: int, overrides: list[str]) -> dict:
    overrides = [*SHARED_PC_BOUNDS, *overrides]
    config = load_config(overrides)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))  # as the follower node (its default)
    except (AttributeError, PermissionError, OSError):
        pass
    model = SherModel()
    sets = [a for o in overrides for a in ("--set", o)]
    lab = subprocess.Popen(
        [sys.executable, "-m", "sher_teleop", "emulate", *sets], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        text=True, start_new_session=True,
    )  # fmt: skip
    try:
        info = json.loads(lab.stdout.readline())
        hw = load_config([*overrides, *info["overrides"]]).hardware
        backend = HardwareBackend(GalilRobot(hw.galil, model.limits), HyperionFbg(hw.hyperion), NetFtHandle(hw.netft))
        backend.connect()
        try:
            ours = run_cycles(backend, FollowerCore(model, config, Mode.ADAPTIVE_TELEOPERATION), cycles)
            drivers = backend.robot.records, backend.robot.records_lost
        finally:
            backend.close()
    finally:
        lab.terminate()
        lab.wait(5)
    sim = LiveSimBackend(config.sim, model, t_start=time.monotonic())
    base = run_cycles(sim, FollowerCore(model, config, Mode.ADAPTIVE_TELEOPERATION), cycles)
    result = {
        "bench": "cycle-hardware",
        "cycles": cycles,
        "drivers_io_p50_us": ours["io_p50_us"],
        "drivers_io_p99_us": ours["io_p99_us"],
        "drivers_core_p50_us": ours["core_p50_us"],
        "sim_io_p50_us": base["io_p50_us"],
        "sim_io_p99_us": base["io_p99_us"],
        "sim_core_p50_us": base["core_p50_us"],
        "galil_records": drivers[0],
        "galil_records_lost": drivers[1],
        "drivers_state": ours["state"],
        "drivers_fault": ours["fault"],
        "ratio": ours["io_p50_us"] / base["io_p50_us"],
    }
    print(
        f"real drivers (Galil + HYPERION + Net F/T, emulated in another process): I/O per cycle p50 "
        f"{result['drivers_io_p50_us']:.1f} us, p99 {result['drivers_io_p99_us']:.1f} us; core step p50 "
        f"{result['drivers_core_p50_us']:.1f} us; {drivers[0]} Galil records ({drivers[1]} lost); end state "
        f"{ours['state']}{' (' + ours['fault'] + ')' if ours['fault'] else ''}"
    )
    print(
        f"simulated backend (physics in the sync): I/O per cycle p50 {result['sim_io_p50_us']:.1f} us, p99 "
        f"{result['sim_io_p99_us']:.1f} us; core step p50 {result['sim_core_p50_us']:.1f} us"
    )
    print(f"ratio (drivers / simulated backend, p50) {result['ratio']:.2f}")
    print(jsonout.dumps(result))
    return result
