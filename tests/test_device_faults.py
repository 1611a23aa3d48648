"""A device's fault latched since the last cycle reaches the core and the wire even when the same
cycle's reset clears it in the device: counted by latch, not by text (found by two reviews: a
reset hid a fault latched between two cycles, the same fault latched again, a second device's
fault behind a first one's, and a latch between the node's read and the reset)."""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np

from common.config import load_config
from common.kinematics import SherModel
from common.modes import Mode
from follower.backends.hardware import HardwareBackend
from follower.backends.latch import LatchedDevice
from follower.core import FollowerCore
from follower.node import FollowerNode
from sim.live import LiveSimBackend
from tests.helpers import RecordingLink

SAT = "the Net F/T reports status 0x00020000 (saturation or a gauge fault)"


class Device(LatchedDevice):
    """A streaming device: ``now`` is what is wrong with its newest sample; a thread of its own may
    ``_latch`` at any time (a bad record between two good ones)."""

    def __init__(self, name: str, live: LiveSimBackend) -> None:
        self.name = self.device = name
        self.no_data, self._log, self.clock = "nothing yet", logging.getLogger(f"test.{name}"), time.monotonic
        self._newest = (0.0,)
        self.now: str | None = None
        self.live = live
        self._init_latch()

    def _condition(self, t):
        return self.now

    def read_fbg(self):
        return self.live.read_fbg()

    def read_wrench(self):
        return self.live.read_wrench()


def rig(two_devices: bool):
    cfg = load_config()
    model = SherModel()
    live = LiveSimBackend(cfg.sim, model, t_start=time.monotonic())
    if two_devices:
        fbg, handle = Device("hyperion", live), Device("netft", live)
        backend = HardwareBackend(live, fbg, handle)
    else:
        fbg = handle = None
        backend = live
    node = FollowerNode(FollowerCore(model, cfg, Mode.TELEOPERATION), backend, cfg.control.rate_hz)
    link = RecordingLink()
    node.attach(link)
    return node, link, fbg, handle


def on_wire(link, text):
    return [m.fault for m in link.published if m.fault and text in m.fault]


def test_a_second_device_fault_behind_a_first_one_is_not_hidden_by_the_reset():
    """HardwareBackend.fault() names only the first device in fault: the HYPERION's fault was
    given, then the Net F/T's thread latches a saturated record (the next is good). The reset
    meant for the HYPERION clears both devices; the node compares only the first text."""
    node, link, fbg, netft = rig(two_devices=True)
    now = time.monotonic()
    node.cycle(now)
    assert node.core.state.value == "idle"
    fbg._latch("connection lost (the HYPERION closed the connection)")
    node.cycle(now + 1e-3)
    assert node.core.state.value == "fault" and "hyperion" in node.last_measured.fault
    netft._latch(SAT)  # between two cycles, by the Net F/T's thread; the next record is good
    link.resets.append("operator: the HYPERION is back")
    node.cycle(now + 2e-3)
    assert on_wire(link, "0x00020000") or node.core.state.value == "fault", (
        f"the Net F/T's saturation never reached the core nor the wire; reset accepted: "
        f"{node.last_reset_request['accepted']}, state {node.core.state.value}"
    )


class Racing(Device):
    """A device whose thread latches ``SAT`` right after the node read its faults (``armed``)."""

    armed = False

    def fault(self):
        value = super().fault()
        if self.armed:
            self.armed = False
            self.now = None  # the record after it is good
            self._latch(SAT)
        return value


def single():
    """The simulated robot and FBG, and one counting device as the handle sensor."""
    node, link, _, _ = rig(two_devices=False)
    device = Racing("netft", node.backend)
    node.backend = HardwareBackend(node.backend, node.backend, device)
    return node, link, device


def test_a_fault_latched_between_the_nodes_read_and_the_reset_is_not_hidden():
    """The device's thread runs beside the cycle: a latch after ``latched = backend.fault()`` and
    before the reset in the same cycle is cleared by the reset and never given."""
    node, link, device = single()
    now = time.monotonic()
    node.cycle(now)
    device.armed = True
    link.resets.append("anyone's reset")
    node.cycle(now + 1e-3)
    node.cycle(now + 2e-3)
    assert on_wire(link, "0x00020000"), f"the saturation was never on the wire (state {node.core.state.value})"


def test_the_same_fault_text_twice_reaches_the_core_both_times():
    node, link, device = single()
    now = time.monotonic()
    node.cycle(now)
    for k in range(2):
        device._latch(SAT)  # latched between cycles, the next record good
        link.resets.append("attacker")
        node.cycle(now + (3 * k + 1) * 1e-3)
        assert node.core.state.value == "fault" and "0x00020000" in node.last_measured.fault, k
        link.resets.append("operator, having looked")
        node.cycle(now + (3 * k + 2) * 1e-3)
        assert node.last_reset_request["accepted"] and node.core.state.value == "idle", k
        node.cycle(now + (3 * k + 3) * 1e-3)
    assert len(on_wire(link, "0x00020000")) >= 2


def test_resets_every_cycle_cannot_hide_a_transient_device_fault():
    node, link, device = single()
    now = time.monotonic()
    rng = np.random.default_rng(7)
    latched_at = sorted(rng.choice(np.arange(5, 400), 20, replace=False).tolist())
    seen_at = []
    for k in range(400):
        if k in latched_at:
            device._latch(SAT)
        link.resets.append("attacker")
        node.cycle(now + k * 1e-3)
        if node.last_measured.fault and "0x00020000" in node.last_measured.fault:
            seen_at.append(k)
    # every latch is on the wire in its own cycle (the attacker's reset clears it the cycle after)
    assert set(latched_at) <= set(seen_at), sorted(set(latched_at) - set(seen_at))


def test_a_device_fault_in_the_very_first_cycle_with_a_reset_reaches_the_core():
    node, link, device = single()
    device._latch(SAT)
    link.resets.append("attacker")
    node.cycle(time.monotonic())
    assert node.core.state.value == "fault" and on_wire(link, "0x00020000")


def test_the_same_fault_latched_again_right_after_a_reset_cleared_it_reaches_the_core():
    """Cycle 1: the device latched SAT since cycle 0, the reset in cycle 1 clears it in the device,
    the core gets it as ``unseen`` (``_device_fault_given`` = SAT). Before cycle 2 the device
    latches the same text again (a second saturated record): ``latched == _device_fault_given``, so
    it is not ``unseen``; cycle 2's reset clears it in the device, and the core takes that reset:
    the second saturation is on the wire only as the old fault's text, and the follower is idle."""
    node, link, device = single()
    now = time.monotonic()
    node.cycle(now)
    device._latch(SAT)
    link.resets.append("attacker")
    node.cycle(now + 1e-3)
    assert node.core.state.value == "fault"
    device._latch(SAT)  # latched again between cycles 1 and 2
    link.resets.append("attacker")
    node.cycle(now + 2e-3)
    assert node.core.state.value == "fault", (
        f"a new latch of the same fault was taken away by a reset: state {node.core.state.value}, "
        f"reset accepted {node.last_reset_request['accepted']}"
    )


def test_the_robot_is_reset_last_and_only_once_every_sensor_took_the_reset():
    """Found by review: the robot's reset powers its drives on (the Galil's SH); with the robot reset
    first and a sensor refusing after it, the follower stayed in fault with its motors on."""
    calls = []

    class Robot:
        name, command_timeout_s = "galil", 0.05

        def reset_fault(self):
            calls.append("robot")
            return None

    class Sensor:
        def __init__(self, name, why):
            self.name, self.why = name, why

        def reset_fault(self):
            calls.append(self.name)
            return self.why

    backend = HardwareBackend(Robot(), Sensor("hyperion", "connection lost"), Sensor("netft", None))
    assert backend.reset_fault() == "hyperion: connection lost" and "robot" not in calls
    calls.clear()
    backend = HardwareBackend(Robot(), Sensor("hyperion", None), Sensor("netft", None))
    assert backend.reset_fault() is None and calls == ["hyperion", "netft", "robot"]


def test_a_fault_longer_than_measured_carries_is_cut_not_made_undecodable():
    """Found by review: the codec refuses a fault over 512 characters, so a long one (several devices'
    joined) made every measured sample undecodable for the leader and the monitor."""
    node, link, fbg, handle = rig(two_devices=True)
    fbg._latch("x" * 400)
    handle._latch("y" * 400)
    fbg.now = handle.now = "still"
    for _ in range(5):
        node.cycle(time.monotonic())
    faults = [m.fault for m in link.published if m.fault]
    assert faults and all(len(f) <= 512 for f in faults) and faults[-1].endswith("...")


class LateStamps(LiveSimBackend):
    """A driver whose threads stamp each reading as it arrives: the newest is stamped on the
    follower's clock at the moment the cycle takes it; taking them waits for a lock a driver's
    thread holds for 4 ms."""

    def sync(self, now):
        super().sync(now)
        time.sleep(0.004)

    def read_fbg(self):
        return replace(super().read_fbg(), t=time.monotonic())

    def read_wrench(self):
        return replace(super().read_wrench(), t=time.monotonic())


def test_a_reading_stamped_after_the_cycle_began_is_not_taken_for_a_stamp_from_the_future():
    """On a loaded machine a cycle may wait milliseconds (for a driver's lock, or the interpreter
    lock) between beginning and taking the readings; a reading a driver's thread stamped meanwhile
    is the newest there is, not a bad clock (it was refused as ``fbg_future_stamp`` under two CPU
    hogs)."""
    cfg, model = load_config(), SherModel()
    node = FollowerNode(FollowerCore(model, cfg, Mode.TELEOPERATION),
                        LateStamps(cfg.sim, model, t_start=time.monotonic()), cfg.control.rate_hz)  # fmt: skip
    node.attach(RecordingLink())
    for _ in range(20):
        node.cycle(time.monotonic())
    assert not {k for k in node.core.rejected if "future" in k}, node.core.rejected
    assert node.core.state.value == "idle", node.core.fault_reason
