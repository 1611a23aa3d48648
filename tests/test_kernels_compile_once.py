"""No kernel is compiled once a node runs: each compiled call sees the types it was compiled for at
start-up, whatever a backend hands in (a first cycle that compiled a new signature took 1.3 s and
faulted the follower on its loop guard: its command of zero was a read-only array), the QP's rare
fallback to Clarabel included (found by review: its first call compiled two kernels, 0.5 s)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.processes import ROOT

PROBE = """
import json
import numpy as np
from common.config import load_config
from common.modes import Mode
from study.rigs import FollowerNodeRig, NodeRig
import common.poe_kernel, follower.qp.active_set, follower.qp.compiled, follower.reading_health_compiled
import sim.world_compiled, leader.core_compiled, common.so3_kernel, sim.omni_compiled
import follower.teleoperation_compiled, follower.adaptive_compiled, follower.core_compiled

modules = (common.poe_kernel, follower.qp.active_set, follower.qp.compiled, follower.reading_health_compiled,
           sim.world_compiled, leader.core_compiled, common.so3_kernel, sim.omni_compiled,
           follower.teleoperation_compiled, follower.adaptive_compiled, follower.core_compiled)
def signatures():
    return {f"{m.__name__}.{name}": len(obj.signatures) for m in modules for name, obj in vars(m).items()
            if hasattr(obj, "signatures") and hasattr(obj, "py_func")}

config = load_config()
rigs = [NodeRig(config, Mode.ADAPTIVE_TELEOPERATION)]
rigs.append(FollowerNodeRig(config, Mode.ADAPTIVE_COOPERATIVE, hand=lambda t: np.array([0.3, 0.2, 0, 0, 0, 0])))
rigs.append(NodeRig(load_config(["sim.fault.kind=loop-stall", "sim.fault.at_s=0.5"]), Mode.TELEOPERATION))
started = signatures()
for rig in rigs:
    while rig.t < 1.5:
        rig.step()
qp = rigs[0].follower.core._qp
qp._fallback(0.0, 0)  # the rare cycle whose active set was not certified: Clarabel, certified, then shaped
assert qp.fallbacks == 1
print(json.dumps([started, signatures()]))
"""


@pytest.mark.slow
def test_no_kernel_is_compiled_after_the_cores_are_built():
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=600,
                         check=True)  # fmt: skip
    started, after = json.loads(out.stdout.strip().splitlines()[-1])
    entry_points = ("common.poe_kernel.poe_kinematics", "follower.qp.compiled.qp_build",
                    "follower.qp.compiled.qp_solve", "follower.reading_health_compiled.joints_step",
                    "follower.reading_health_compiled.readings_step", "follower.qp.compiled.qp_step",
                    "follower.teleoperation_compiled.tracker_twist", "follower.teleoperation_compiled.tracker_update",
                    "follower.adaptive_compiled.adaptive_step", "follower.core_compiled.control_step",
                    "sim.world_compiled.robot_step", "sim.world_compiled.world_truth",
                    "sim.world_compiled.fbg_measure", "sim.world_compiled.handle_measure",
                    "leader.core_compiled.leader_pose", "leader.core_compiled.haptic_force",
                    "leader.core_compiled.device_plainly_good",
                    "sim.omni_compiled.hand_move", "sim.omni_compiled.stylus",
                    "sim.omni_compiled.tremor_at")  # fmt: skip
    assert all(started[name] == 1 for name in entry_points), started  # compiled (or loaded) once, at start-up
    assert after == started  # and nothing since


def test_the_kernel_cache_is_named_by_every_kernel_source(tmp_path, monkeypatch):
    """numba checks a cached kernel only against its own file: a kernel calling one in another file
    kept the old callee after that file changed (found by review: the fixed ``log3`` did not run).
    The cache directory is named by a hash of every kernel module, so a change to any of them,
    a callee included, compiles everything anew."""
    import shutil

    import common.kernel_cache as kernel_cache

    root = kernel_cache.ROOT
    skip = {"tests", ".venv-ci", ".numba-cache"}
    defining = {str(p.relative_to(root)) for p in root.rglob("*.py")
                if not skip & set(p.relative_to(root).parts) and "@njit" in p.read_text()}  # fmt: skip
    assert defining and defining <= set(kernel_cache.KERNEL_SOURCES)
    for name in kernel_cache.KERNEL_SOURCES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(root / name, tmp_path / name)
    monkeypatch.setattr(kernel_cache, "ROOT", tmp_path)
    before = kernel_cache.cache_dir()
    assert before == kernel_cache.cache_dir()  # the same sources, the same directory
    callee = tmp_path / "common" / "so3_kernel.py"
    callee.write_text(callee.read_text() + "\n# changed\n")
    assert kernel_cache.cache_dir() != before
