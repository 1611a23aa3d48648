"""Galil records' node stamps never go back when the receiving thread is preempted between reading
its two clocks (the emulated demo faulted once, on a loaded machine, on "joint_stamp: joint
reading stamped -0.393 ms after the previous one but with other positions")."""

from __future__ import annotations

import numpy as np

from common.config import load_config
from common.kinematics import SherModel
from follower.backends.galil import GalilRobot
from follower.backends.stamps import ClockPair
from tests.test_galil import golden_record


class Clocks:
    """A true time and two clocks on it (the node's 5 s ahead of the raw one); ``preempt`` makes
    the thread lose ``by`` seconds right after its next read of the node's clock."""

    def __init__(self) -> None:
        self.true = 100.0
        self._after_node = 0.0

    def node(self) -> float:
        t = self.true + 5.0
        self.true += self._after_node
        self._after_node = 0.0
        return t

    def raw(self) -> float:
        return self.true

    def preempt(self, by: float) -> None:
        self._after_node = by


def test_a_preempted_read_of_the_two_clocks_is_read_again():
    clocks = Clocks()
    pair = ClockPair(clocks.node, clocks.raw)
    t, raw = pair.read()
    assert t - raw == 5.0
    clocks.preempt(2.4e-3)
    t, raw = pair.read()
    assert t - raw == 5.0 and pair.loose == 0
    stuck = ClockPair(clocks.node, clocks.raw, tries=1)
    stuck.read()
    clocks.preempt(2.4e-3)
    t, raw = stuck.read()  # no second try: the last tight difference places the raw time
    assert t - raw == 5.0 and stuck.loose == 1


class FakeUdp:
    """The record stream: one record every 2 ms, the thread preempted 2.4 ms in the middle of
    reading the clocks for record ``preempted``; the backend's stamps are kept as it takes them."""

    def __init__(self, robot: GalilRobot, clocks: Clocks, n: int, preempted: int) -> None:
        self.robot, self.clocks, self.n, self.preempted = robot, clocks, n, preempted
        self.k = 0
        self.stamps: list[float] = []

    def settimeout(self, _):
        pass

    def recv(self, _):
        if self.robot._newest is not None:
            self.stamps.append(self.robot._newest[0])
        if self.k == self.n:
            self.robot._rx_stop.set()
            raise OSError("end of the test's stream")
        self.clocks.true += 2e-3
        if self.k == self.preempted:
            self.clocks.preempt(2.4e-3)  # right after the node read that follows this recv
        positions = (1000 + 10 * self.k,) * 6
        data = bytearray(golden_record(6, positions))
        data[4:6] = ((1000 + 2 * self.k) % 65536).to_bytes(2, "little")  # sample number (TM 1000: 1 ms)
        self.k += 1
        return bytes(data)


def _stamps_with(pair_factory) -> list[float]:
    config = load_config()
    clocks = Clocks()
    robot = GalilRobot(config.hardware.galil, SherModel().limits, clock=clocks.node, raw_clock=clocks.raw)
    robot._clocks = pair_factory(clocks)
    robot.sample_s, robot.record_samples = 1e-3, 2  # as connect() sets them: TM 1000 (1 ms), DR every 2 samples
    udp = FakeUdp(robot, clocks, 40, preempted=20)
    robot._udp = udp
    robot._receive()
    return udp.stamps


class PlainPair:
    """How the backend read its clocks before: node, then raw."""

    def __init__(self, clocks: Clocks) -> None:
        self.clocks = clocks

    def read(self):
        return self.clocks.node(), self.clocks.raw()


def test_records_stamps_go_forward_through_a_preemption():
    steps = np.diff(_stamps_with(lambda clocks: ClockPair(clocks.node, clocks.raw)))
    assert len(steps) >= 38 and steps.min() > 1.9e-3 and steps.max() < 2.1e-3, steps
    before = np.diff(_stamps_with(PlainPair))  # the plain pair: one record stamped 2.4 ms early, before the last
    assert before.min() < 0.0
