"""Small builders shared by the tests."""

from __future__ import annotations

import logging
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from bridge.receivers import Rejections
from common.codec import decode_measured
from common.config import load_config
from common.modes import Mode
from sim.scripted import ScriptedLeader
from study.rigs import InProcessRig


def rig(mode: Mode, *overrides: str, hand=None, model=None) -> InProcessRig:
    return InProcessRig(load_config(list(overrides)), mode, hand=hand, model=model)


def line(total_m: np.ndarray, duration_s: float):
    """Cumulative displacement growing linearly to ``total_m`` over ``duration_s``."""
    total = np.asarray(total_m, dtype=float)
    return lambda t: total * min(t / duration_s, 1.0)


def run_leader(r: InProcessRig, leader: ScriptedLeader, seconds: float, deliver=None):
    """Run ``seconds`` with the leader's samples; ``deliver(k, sample)`` may drop/alter them."""
    outs = []
    for k in range(int(round(seconds / r.dt))):
        s = leader.sample(r.world.t)
        if deliver is not None and s is not None:
            s = deliver(k, s)
        outs.append(r.cycle(s))
    return outs


def tip(r: InProcessRig) -> np.ndarray:
    kin, _ = r.world.truth()
    return kin.p_spatial_tip.copy()


def sclera_force_norm(r: InProcessRig) -> float:
    kin, contact = r.world.truth()
    return float(np.linalg.norm(contact.fs_spatial))


def on_both_cores(fn, args: list) -> dict:
    """``{a: fn(*a)}`` for every tuple ``a`` of ``args``, computed by two forked worker processes
    (the machine's two cores): for the parametrized simulations, whose tests then only assert.
    ``fn`` must be a module-level function and its results picklable."""
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork")) as pool:
        return dict(zip(args, pool.map(fn, *zip(*args))))


class RecordingLink:
    """The follower link's interface, fed by the test: ``held`` is the newest leader sample (a
    ``((sample, echo), arrival_ns)`` pair, or None), ``resets`` the operator's reset notes to hand
    over; every ``measured`` the node publishes is decoded (it must decode) and kept."""

    def __init__(self) -> None:
        self.held = None
        self.resets: list[str] = []
        self.rebias = False  # the resets handed over ask for a re-bias
        self._rebias_taken = False
        self.published: list = []
        self.engaged = None
        self.rejections = Rejections(logging.getLogger("test"))
        self.loss: dict = {}

    def servo(self):
        return () if self.held is None else (self.held,)

    def mode_requests(self):
        return []

    def follow(self, stream) -> None:
        self.engaged = None if stream is None else stream[0]

    def out_of_order(self):
        return None

    def reset_requests(self):
        out, self.resets = self.resets, []
        self._rebias_taken, self.rebias = self.rebias and bool(out), self.rebias and not out
        return [r if isinstance(r, tuple) else (r, None) for r in out]  # (note, sender): a bare note has none

    def rebias_requested(self):
        return self._rebias_taken

    def publish_measured(self, payload: bytes) -> None:
        self.published.append(decode_measured(payload))

    def close(self) -> None:
        pass


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except FileNotFoundError:
        return False
