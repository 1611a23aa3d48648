"""One thread for every BLAS and OpenMP pool of a sher-teleop process.

Our matrices are 5x5 and 6x5: a BLAS pool has nothing to parallelise, but numpy's and
scipy's OpenBLAS start one thread per core, and those threads spin for a while after each
call. With two busy processes on two cores (the two nodes, or two study jobs) the spinning
threads of one take the CPU from the other: two study trials in parallel ran at 0.8x real
time each, against 2.9x with one thread per pool. ``threadpoolctl`` sets the limit at run
time in every pool already loaded, so this module loads the libraries first.
"""

from __future__ import annotations

import numpy  # noqa: F401  (its OpenBLAS)
import pinocchio  # noqa: F401  (its OpenMP runtime)
import scipy.linalg.lapack  # noqa: F401  (scipy's own OpenBLAS)
from threadpoolctl import threadpool_limits

_limits = None


def single_threaded_math() -> None:
    """Limit every BLAS / OpenMP pool of this process to one thread (idempotent; lasts for the process)."""
    global _limits
    if _limits is None:
        _limits = threadpool_limits(limits=1)
