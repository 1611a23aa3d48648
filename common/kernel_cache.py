"""Where numba keeps the compiled kernels: one directory per version of the kernels' sources.

numba checks a cached kernel only against its own file, so a kernel that calls one in another
file (``leader_pose`` calls ``common.so3_kernel.log3``) kept running the old callee after that
file changed (found by review: the fixed ``log3`` did not run in a checkout that had compiled
the old one). Every kernel module takes ``njit`` from here: the cache directory is named by a
hash of all of ``KERNEL_SOURCES``, so any change to any of them compiles everything anew.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

ROOT = Path(__file__).resolve().parent.parent
KERNEL_SOURCES = (  # every module that defines a kernel (tests/test_kernels_compile_once.py checks the list)
    "common/kernel_cache.py", "common/poe_kernel.py", "common/so3_kernel.py", "follower/drive_model.py",
    "follower/qp/active_set.py", "follower/qp/compiled.py", "follower/reading_health_compiled.py",
    "follower/teleoperation.py", "follower/teleoperation_compiled.py", "follower/adaptive_compiled.py",
    "follower/core_compiled.py",
    "leader/core_compiled.py", "sim/omni_compiled.py", "sim/world_compiled.py",
)  # fmt: skip


def cache_dir() -> Path:
    """The directory for this version of the kernels (beside the code, else in the user's cache)."""
    digest = hashlib.sha256()
    for name in KERNEL_SOURCES:
        digest.update(name.encode() + b"\0" + (ROOT / name).read_bytes())
    key = digest.hexdigest()[:16]
    beside = ROOT / ".numba-cache" / key
    try:
        beside.mkdir(parents=True, exist_ok=True)
        if os.access(beside, os.W_OK):
            return beside
    except OSError:
        pass
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sher-teleop" / "numba" / key


if not os.environ.get("NUMBA_CACHE_DIR"):  # (set by hand: the user's choice)
    numba.config.CACHE_DIR = str(cache_dir())
njit = numba.njit
