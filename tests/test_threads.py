"""Every BLAS / OpenMP pool of a computing process runs one thread (see common/threads.py)."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.processes import ROOT

PROBE = """
import json
from common.threads import single_threaded_math
single_threaded_math()
# everything a node or a study job loads
import follower.core, follower.qp, leader.core, sim.world, study.runner, bridge.recording
from threadpoolctl import threadpool_info
print(json.dumps([(pool["prefix"], pool["num_threads"]) for pool in threadpool_info()]))
"""


def test_no_thread_pool_of_a_computing_process_runs_more_than_one_thread():
    out = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True
    )
    pools = json.loads(out.stdout.strip().splitlines()[-1])
    assert {prefix for prefix, _ in pools} >= {"libscipy_openblas", "libgomp"}  # numpy's, scipy's and OpenMP
    assert all(threads == 1 for _, threads in pools), pools
