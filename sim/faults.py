"""Simulated faults of the robot's sensors, drives and loop (``sim.fault`` in defaults.toml).

``sher-teleop follower --set sim.fault.kind=K --set sim.fault.at_s=T`` injects kind ``K``
``T`` seconds after the follower started (world time), for ``duration_s`` (0: until the
end), again every ``every_s`` (0: once), with ``magnitude`` (0: the kind's default, below).

| kind | what happens | magnitude (default) |
|---|---|---|
| ``encoder-freeze`` | the joint reading stops updating (same sample, old time stamp) | |
| ``encoder-jump`` | joint ``joint``'s reading jumps by M and stays offset | m or rad (0.5 mm / 10 mrad) |
| ``drive-stall`` | the drives ignore the commands (stand still) | |
| ``drive-runaway`` | joint ``joint`` keeps its velocity plus M in its direction, whatever is commanded | m/s or rad/s (2 mm/s / 0.05 rad/s) |
| ``fbg-freeze`` | the FBG value stops changing (fresh time stamps) | |
| ``fbg-nan`` | the FBG sclera force reads NaN | |
| ``fbg-drift`` | the FBG sclera force x drifts at M | N/s (1 N/s) |
| ``handle-freeze`` | the handle wrench stops changing (fresh time stamps) | |
| ``handle-saturate`` | the handle sensor's fx sticks at M | N (12 N, the Nano17's range) |
| ``loop-stall`` | the control thread blocks for M once per injection | ms (300 ms) |
| ``cycle-exception`` | reading the joints raises ``RuntimeError`` (once per injection, or every cycle for ``duration_s``) | |

A drive that is powered off (``power(False)``, what the follower does on a fault, as the
dVRK does) stops at once, runaway or not.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from common.config import SIM_FAULT_KINDS as KINDS
from common.config import SimFaultConfig
from common.readings import FbgReading, JointReading, WrenchReading

ONE_SHOT = frozenset({"loop-stall", "cycle-exception"})  # act once per injection unless duration_s is given


class SimulatedFault(RuntimeError):
    """The exception of the ``cycle-exception`` kind."""


class FaultSchedule:
    """When the configured fault is active, and its effects on the simulated devices."""

    def __init__(self, cfg: SimFaultConfig, prismatic: np.ndarray) -> None:
        self.cfg = cfg
        self.kind = cfg.kind
        self.joint = cfg.joint
        p = bool(prismatic[cfg.joint])
        defaults = {
            "encoder-jump": 5e-4 if p else 0.01,
            "drive-runaway": 2e-3 if p else 0.05,
            "fbg-drift": 1.0,
            "handle-saturate": 12.0,
            "loop-stall": 300.0,
        }
        self.magnitude = cfg.magnitude or defaults.get(cfg.kind, 0.0)
        self.injections = 0  # injections begun so far
        self._episode = -1  # the injection whose effect is held (frozen reading, runaway velocity)
        self._held: object = None
        self._fired = -1  # the last injection of a one-shot kind that has acted

    def episode(self, t: float) -> int | None:
        """The number of the injection active at world time ``t``, or None."""
        cfg = self.cfg
        if self.kind == "none" or t < cfg.at_s:
            return None
        since = t - cfg.at_s
        k = int(since // cfg.every_s) if cfg.every_s > 0 else 0
        into = since - k * cfg.every_s
        if self.kind in ONE_SHOT and cfg.duration_s == 0:
            active = True  # acts once, at the first look after it began
        else:
            active = cfg.duration_s == 0 or into < cfg.duration_s
        if not active:
            return None
        self.injections = max(self.injections, k + 1)
        return k

    def _hold(self, k: int, value):
        if self._episode != k:
            self._episode, self._held = k, value
        return self._held

    def once(self, t: float) -> bool:
        """One-shot kinds: whether the injection active at ``t`` acts now."""
        k = self.episode(t)
        if k is None:
            return False
        if self.cfg.duration_s > 0:
            return True
        if self._fired == k:
            return False
        self._fired = k
        return True

    # ----------------------------------------------------------------- readings
    def joints(self, t: float, r: JointReading) -> JointReading:
        k = self.episode(t) if self.kind in ("encoder-freeze", "encoder-jump") else None
        if k is None:
            return r
        if self.kind == "encoder-freeze":
            return self._hold(k, r)
        q = r.q.copy()
        q[self.joint] += self.magnitude
        return replace(r, q=q)

    def fbg(self, t: float, r: FbgReading) -> FbgReading:
        k = self.episode(t) if self.kind.startswith("fbg-") else None
        if k is None:
            return r
        if self.kind == "fbg-freeze":
            held = self._hold(k, r)
            return replace(held, t=r.t)
        if self.kind == "fbg-nan":
            return replace(r, fs_body=np.array([math.nan, r.fs_body[1]]))
        start = self.cfg.at_s + k * self.cfg.every_s
        fs = r.fs_body.copy()
        fs[0] += self.magnitude * (t - start)
        return replace(r, fs_body=fs)

    def wrench(self, t: float, r: WrenchReading) -> WrenchReading:
        k = self.episode(t) if self.kind.startswith("handle-") else None
        if k is None:
            return r
        if self.kind == "handle-freeze":
            return replace(self._hold(k, r), t=r.t)
        w = r.wrench_body.copy()
        w[0] = self.magnitude
        return replace(r, wrench_body=w)

    # ----------------------------------------------------------------- drives
    def command(self, t: float, q_dot: np.ndarray, v_now: np.ndarray) -> np.ndarray:
        """The velocity command the drives act on, for the follower's ``q_dot``."""
        k = self.episode(t) if self.kind in ("drive-stall", "drive-runaway") else None
        if k is None:
            return q_dot
        if self.kind == "drive-stall":
            return np.zeros(5)
        v = float(v_now[self.joint])
        run = self._hold(k, v + math.copysign(self.magnitude, v if v != 0.0 else 1.0))
        out = np.array(q_dot, dtype=float)
        out[self.joint] = run
        return out

    def runaway(self, t: float) -> bool:
        return self.kind == "drive-runaway" and self.episode(t) is not None
