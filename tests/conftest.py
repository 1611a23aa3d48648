"""Shared fixtures. Everything runs in virtual time: no sleeps, no wall clock."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from hypothesis import settings

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.threads import single_threaded_math  # noqa: E402

single_threaded_math()  # as every sher-teleop process does: BLAS threads would spin against the nodes under test

settings.register_profile("ci", deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def model():
    from common.kinematics import SherModel

    return SherModel()


@pytest.fixture(scope="session")
def config():
    from common.config import load_config

    return load_config()


@pytest.fixture(autouse=True)
def _network_tests_are_marked(request, monkeypatch):
    """A test that opens a Zenoh session must be marked ``network``, so that the fast loop
    (``-m "not slow and not network"``) really stays off the network."""
    if request.node.get_closest_marker("network") is not None:
        return
    import zenoh

    def refuse(*args, **kwargs):
        raise RuntimeError(
            f"{request.node.nodeid} opens a Zenoh session but is not marked network: add @pytest.mark.network"
        )

    monkeypatch.setattr(zenoh, "open", refuse)


def pytest_sessionstart(session):
    """Compile the control kernels once, before any test or node process needs them: numba caches
    them on disk beside their modules, so the nodes the tests start load them (a fraction of a
    second) instead of each compiling them on a fresh clone (tens of seconds on a busy machine,
    past the tests' start-up waits)."""
    from common.config import load_config
    from common.kinematics import SherModel
    from follower.core import FollowerCore
    from leader.core import make_leader_core
    from sim.omni import make_sim_omni
    from sim.world import make_world

    config = load_config()
    FollowerCore(SherModel(), config)
    make_world(config.sim)
    make_leader_core(config.leader, "warm-up", 0, config.security)
    make_sim_omni(config, vision=lambda: None, scale=lambda: 1.0)
