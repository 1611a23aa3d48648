"""The leader node: the thin shell binding ``LeaderCore`` to a device, a clock and a link.

At ``rate_hz``: take the newest follower sample and scale request, read the device, step
the core, publish ``servo_cr`` (with the echo of the newest follower sample), render the
haptic force, and publish ``leader/measured`` at its own lower rate. On stop it sends a
last sample with ``engaged`` false (the follower holds at once instead of waiting for its
watchdog), zeroes the device force and lets go of the device.
"""

from __future__ import annotations

import logging
import threading
from typing import Protocol, TypeVar

import numpy as np
import pinocchio as pin

from common.clock import MONOTONIC, Clock, LoopCounts, PeriodicLoop
from common.codec import encode_leader_measured, encode_servo
from common.latency import SequenceLoss
from common.messages import FollowerMeasured
from leader.core import LeaderCore, LeaderOutput
from leader.device import InputDevice

log = logging.getLogger("sher.leader")
T = TypeVar("T")


class Newest(Protocol[T]):
    def get(self) -> tuple[T, int] | None: ...

    def take(self) -> tuple[T, int] | None: ...


class Counts(Protocol):
    def as_dict(self) -> dict: ...


class Link(Protocol):
    """What the leader node uses of its link (``bridge.leader_link.ZenohLeaderLink``, or
    ``bridge.simlink.SimLeaderLink`` on a virtual clock)."""

    follower_alive: bool
    measured: Newest[FollowerMeasured]  # the newest follower sample taken, with its receive time (ns)
    scale_request: Newest[float]  # the newest scale request not yet taken
    rejections: Counts  # samples the link refused, by kind
    loss: SequenceLoss  # of the follower's measured stream, counted on every sample

    def publish_servo(self, payload: bytes) -> None: ...

    def publish_measured(self, payload: bytes) -> None: ...

    def close(self) -> None: ...


class LeaderNode(LoopCounts):
    def __init__(
        self, core: LeaderCore, device: InputDevice, rate_hz: float, robot_id: str = "sher21", clock: Clock = MONOTONIC
    ) -> None:
        """``clock``: the host's (live) or a ``VirtualClock`` (the study, tests)."""
        self.core = core
        self.clock = clock
        self.device = device
        self.rate_hz = rate_hz
        self.robot_id = robot_id
        self.link: Link | None = None
        self.loop = PeriodicLoop(rate_hz, name="leader", rate_key="leader.rate_hz")
        self.started = clock.now()
        self.last_output: LeaderOutput | None = None
        self.last_measured = None  # the newest leader/measured sample published
        self.last_input = None  # the cycle's whole input to the core: (t_ns, device sample, follower, scale request)
        self.follower_fault: str | None = None  # the follower's fault reason while it is in fault
        self._measured_seq = 0
        self._t_measured = 0.0

    def attach(self, link: Link) -> None:
        self.link = link
        self.core.latency.loss = link.loss  # the latency report's loss is the link's count

    def follower(self) -> FollowerMeasured | None:
        """The newest follower sample (what the operator sees through the microscope)."""
        return self.core.follower

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        try:
            self.loop.run(self.cycle, stop, duration_s, clock=self.clock)
        finally:
            self.shutdown()

    def cycle(self, now: float) -> LeaderOutput:
        link, core = self.link, self.core
        newest = link.measured.get()
        if newest is not None:
            core.take_follower(*newest)  # before the device is read: the operator sees the newest state
            self._show_follower_fault(newest[0])
        request = link.scale_request.take()
        scale = None if request is None else request[0]
        sample = self.device.read(now)
        t_ns = self.clock.now_ns()
        out = core.step(t_ns, sample, scale_request=scale)
        self.last_input = (t_ns, sample, newest, scale)  # core.step(*last_input) replays the cycle
        link.publish_servo(encode_servo(out.servo, out.echo, t_send=self.clock.now_ns()))
        self.device.render_force(out.haptic_device)
        for event in out.events:
            log.log(event.level, "%s", event)
        if now - self._t_measured >= 1.0 / core.cfg.measured_rate_hz:
            self._t_measured = now
            self._measured_seq += 1
            self.last_measured = core.measured(t_ns, self._measured_seq)
            link.publish_measured(encode_leader_measured(self.last_measured))
        self.last_output = out
        return out

    def _show_follower_fault(self, m) -> None:
        """Tell the operator, on the console and on the device if it can show text, when the
        follower enters or leaves a fault."""
        fault = (m.fault or "no reason given") if m.state == "fault" else None
        if fault == self.follower_fault:
            return
        self.follower_fault = fault
        text = f"FOLLOWER FAULT: {fault}; nothing moves until it is reset" if fault else "follower fault cleared"
        (log.warning if fault else log.info)("%s", text)
        notify = getattr(self.device, "notify", None)
        if notify is not None:
            notify(text)

    def shutdown(self) -> None:
        try:
            self.device.render_force(np.zeros(3))
            if self.link is not None and self.last_output is not None:
                last = self.last_output.servo
                released = self.core.release_sample(self.clock.now_ns())
                if released is not None and last.engaged:
                    self.link.publish_servo(encode_servo(released))
        finally:
            self.device.close()

    def status(self) -> dict:
        core = self.core
        m = core.follower
        d = core._device
        return {
            "role": "leader",
            "robot": self.robot_id,
            "leader": core.leader_id,
            "device": self.device.name,
            **({"device_status": self.device.status()} if hasattr(self.device, "status") else {}),
            "engaged": core.transmitting,
            "operator_present": bool(d.engage) if d is not None else False,
            "clutch": bool(d.clutch) if d is not None else False,
            "scale": core.scale,
            "epoch": core.epoch,
            "refused": core.refused,
            "follower_alive": self.link is not None and bool(self.link.follower_alive),
            "follower_state": m.state if m is not None else None,
            "follower_fault": self.follower_fault,
            "follower_mode": m.mode if m is not None else None,
            "follower_leader": m.leader if m is not None else None,
            "latency": core.latency.as_dict(),
            "haptic_N": list(core._haptic.tolist()),
            "device_pose": None if d is None else {"p_m": d.p_device.tolist(), "rot": pin.log3(d.R_device).tolist()},
            "rejected": self.link.rejections.as_dict() if self.link is not None else {},
            "measured_rejected": dict(core.rejected),  # follower samples not taken (order) or not rendered (force)
            "loop": {"rate_hz": self.rate_hz, "cycles": self.cycles, "deadline_misses": self.misses},
            "uptime_s": self.clock.now() - self.started,
        }
