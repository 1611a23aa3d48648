"""The Galil link lost and made anew: the fault stays latched, the controller's watchdog has
stopped the axes, the backend reconnects in the background (the same controller, still holding
the session's mark) with the motors off, and only the operator's reset, taken once the link is
good and no limit or amplifier condition holds, turns them on again. Against the emulated
controller over real loopback sockets, the cable pulled (silent connections) or the
connections reset; then the whole follower (node, core, backend) through a dropped stream.

Short bounds (``FAST``) keep each test within a second or two; waits poll for a condition.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.config import load_config
from common.modes import Mode
from follower.backends.galil import GalilRobot
from follower.backends.hardware import HardwareBackend
from follower.core import FollowerCore
from follower.node import FollowerNode
from follower.state_machine import State
from sim.emulators.lab import SHARED_PC_BOUNDS, EmulatedLab
from sim.kinematic import KinematicSensors
from sim.scripted import ScriptedLeader
from tests.helpers import RecordingLink
from tests.processes import wait_until

FAST = [
    "hardware.galil.reply_timeout_ms=1000",  # (the emulator shares the loaded test machine: a reply may wait)
    "hardware.galil.record_timeout_ms=150",
    "hardware.galil.watchdog_ms=100",
    "hardware.galil.connect_timeout_s=10",
    "hardware.galil.reconnect_min_s=0.05",
    "hardware.galil.reconnect_max_s=0.2",
]
MOTION = ("SH", "JG", "BG")  # the commands that can turn a motor on or move an axis


@pytest.fixture
def lab():
    with EmulatedLab(load_config(), devices=("galil",)) as lab:
        yield lab


def robot_for(lab, *overrides) -> GalilRobot:
    return GalilRobot(load_config([*lab.overrides(), *FAST, *overrides]).hardware.galil, lab.model.limits)


def run_cycles(robot, q_dot, n, period_s=0.001):
    for _ in range(n):
        robot.sync(time.monotonic())
        robot.command_joint_velocity(np.asarray(q_dot, dtype=float))
        time.sleep(period_s)


def cycling(robot, q_dot, predicate, what, timeout_s=3.0):
    """Cycles with ``q_dot`` until ``predicate()`` is true; its value."""
    return wait_until(lambda: (run_cycles(robot, q_dot, 2), predicate())[1], timeout_s, what, interval_s=0.0)


def at_rest(lab) -> bool:
    return all(v == 0.0 for v in lab.galil.axis_speeds().values()) and bool(np.all(np.abs(lab.world.robot.v) < 1e-9))


def moved_since(lab, q0) -> float:
    """The largest joint motion since ``q0``, in counts of the emulated encoders."""
    return float(np.max(np.abs(lab.world.robot.q - q0) * lab.galil.counts_per_si))


STILL = 0.01  # counts: no motion (the simulated velocity loop's decay after a stop leaves ~1e-6)


JOG = [0.002, 0.0, 0.0, 0.0, 0.0]  # x at 2 mm/s


@pytest.mark.network
@pytest.mark.parametrize("close_connections", [False, True], ids=["cable-pulled", "connections-reset"])
def test_a_lost_link_is_made_anew_in_the_background_and_only_the_reset_turns_the_motors_on(lab, close_connections):
    robot = robot_for(lab)
    robot.connect()
    try:
        cycling(robot, JOG, lambda: lab.galil.axis_speeds()["A"] > 0, "the jog")
        assert robot.fault() is None
        seen = len(lab.galil.commands_seen)
        lab.galil.drop_link(close_connections)
        reason = cycling(robot, JOG, robot.fault, "the fault", 2.0)
        assert ("closed the command connection" if close_connections else "no Galil data record for") in reason
        # nothing from the host reaches the controller now: its own watchdog stops the jog
        wait_until(lambda: at_rest(lab), 2.0, "the controller to stop the axes")
        assert lab.galil.axes["A"].za == -1  # the watchdog program aborted the motion
        q_stopped = lab.world.robot.q.copy()
        why = cycling(robot, np.zeros(5), lambda: robot.reset_fault(), "a refusal")
        assert why.startswith("the link to the Galil is being made anew"), why
        attempts = robot.reconnect_attempts
        cycling(robot, np.zeros(5), lambda: robot.reconnect_attempts >= attempts + 2, "two more attempts")
        assert "could not connect to the Galil" in robot.reset_fault() and robot.fault() == reason
        lab.galil.restore_link()
        cycling(robot, np.zeros(5), lambda: robot.reconnects == 1, "the reconnection")
        run_cycles(robot, np.zeros(5), 20)
        # made anew: stream, watchdog (unarmed), motors off; the fault latched; no motion in between
        assert robot.fault() == reason and robot.status()["now"] is None
        assert lab.galil.threads and not any(lab.galil.axes[a].servo for a in "ABCEF")
        after = lab.galil.commands_seen[seen:]
        assert not any(c.startswith(MOTION) for c in after), after
        made = after[after.index("MG _BN") :]
        assert made.index("MO ABCEF") < made.index("XQ #SHERWD,1") and "MG sherses" in made
        assert moved_since(lab, q_stopped) < STILL
        # the operator's reset: taken, but the motors stay off until the node says the follower left fault
        # (found by review: the reset's SH went out even when the core stayed in fault, e.g. with another
        # device's fault in the same cycle)
        assert robot.reset_fault() is None and robot.fault() is None
        run_cycles(robot, JOG, 20)
        assert not any(c.startswith("SH") for c in lab.galil.commands_seen[seen:])
        assert not any(lab.galil.axes[a].servo for a in "ABCEF") and lab.galil.axis_speeds()["A"] == 0
        assert robot.fault() is None  # (motors off while the power waits: not a fault)
        robot.power(True)
        cycling(robot, JOG, lambda: lab.galil.axis_speeds()["A"] > 0, "the jog again")
        assert robot.fault() is None and all(lab.galil.axes[a].servo for a in "ABCEF")
        assert lab.galil.axes["A"].za > 0  # the watchdog runs, armed by the heartbeat
        assert sum(c.startswith("SH") for c in lab.galil.commands_seen[seen:]) == 1
    finally:
        robot.close()


@pytest.mark.network
def test_a_reset_is_refused_while_a_limit_switch_holds_and_taken_once_off_it(lab):
    """A fault of the robot, not of the link: the controller is made ready on the same link."""
    robot = robot_for(lab)
    robot.connect()
    try:
        run_cycles(robot, np.zeros(5), 5)
        z = lab.world.robot.q[2]
        lab.world.robot.q[2] = lab.galil.switch_high[2] + 1e-4  # z onto its forward switch
        reason = cycling(robot, np.zeros(5), robot.fault, "the fault")
        assert "joint z (axis C) at its forward limit" in reason
        assert not any(lab.galil.axes[a].servo for a in "ABCEF")  # MO
        why = cycling(robot, np.zeros(5), lambda: "forward limit" in (robot.reset_fault() or ""), "a refusal")
        assert why and robot.fault() == reason and robot.reconnects == 0  # the same link
        assert not any(lab.galil.axes[a].servo for a in "ABCEF")
        lab.world.robot.q[2] = z
        assert cycling(robot, np.zeros(5), lambda: robot.reset_fault() is None, "the reset taken")
        run_cycles(robot, np.zeros(5), 10)  # the core has not left fault yet: the motors stay off, no fault
        assert not any(lab.galil.axes[a].servo for a in "ABCEF") and robot.fault() is None
        robot.power(True)  # the node, once the follower left fault
        cycling(robot, np.zeros(5), lambda: all(lab.galil.axes[a].servo for a in "ABCEF"), "the motors on")
        run_cycles(robot, np.zeros(5), 20)
        assert robot.fault() is None
    finally:
        robot.close()


@pytest.mark.network
def test_another_controller_or_a_restarted_one_at_the_address_is_refused_and_so_is_the_reset(lab, caplog):
    robot = robot_for(lab)
    robot.connect()
    try:
        run_cycles(robot, np.zeros(5), 5)
        seen = len(lab.galil.commands_seen)
        lab.galil.drop_link(close_connections=True)
        lab.galil.restore_link(serial=777)
        cycling(robot, np.zeros(5), robot.fault, "the fault")
        attempts = robot.reconnect_attempts
        why = cycling(robot, np.zeros(5), lambda: "serial 777" in (robot.reset_fault() or "") and robot.reset_fault(),
                      "the refusal")  # fmt: skip
        assert "is now 'DMC4060 Rev 1.3a (sher-teleop emulator)' (serial 777), not" in why and "serial 12345" in why
        cycling(robot, np.zeros(5), lambda: robot.reconnect_attempts >= attempts + 3, "more attempts")
        assert robot.reconnects == 0 and robot.fault() is not None
        assert sum("is now 'DMC4060" in r.getMessage() for r in caplog.records) == 1  # said once, however many
        lab.galil.drop_link(close_connections=True)
        lab.galil.restore_link(serial=12345, restarted=True)  # the same controller, power-cycled meanwhile
        why = cycling(robot, np.zeros(5), lambda: "mark" in (robot.reset_fault() or "") and robot.reset_fault(),
                      "the refusal of a restarted controller")  # fmt: skip
        assert "its positions may no longer be homed" in why
        assert robot.reconnects == 0 and not any(c.startswith(MOTION) for c in lab.galil.commands_seen[seen:])
    finally:
        robot.close()


# ------------------------------------------------------------------------------------------- the follower
# the emulated lab shares this process and this PC: its widened bounds (as the emulated demo), and the link's own
NODE_BOUNDS = [*(o for o in SHARED_PC_BOUNDS if not o.startswith("hardware.galil.")), *FAST,
               "hardware.galil.record_timeout_ms=250", "hardware.galil.watchdog_ms=200"]  # fmt: skip


class Follower:
    """The follower's node and core on the Galil backend (simulated FBG and handle), cycled here at
    about 1 kHz in real time, with a scripted leader that engages when asked."""

    def __init__(self, lab: EmulatedLab, *overrides: str) -> None:
        cfg = load_config([*lab.overrides(), *NODE_BOUNDS, *overrides])
        self.lab = lab
        self.robot = GalilRobot(cfg.hardware.galil, lab.model.limits)
        sensors = KinematicSensors(cfg.sim, lab.model)
        self.backend = HardwareBackend(self.robot, sensors, sensors)
        self.backend.connect()
        self.node = FollowerNode(FollowerCore(lab.model, cfg, Mode.TELEOPERATION), self.backend, cfg.control.rate_hz)
        self.link = RecordingLink()
        self.node.attach(self.link)
        self.leader: ScriptedLeader | None = None

    def engage(self, epoch: int, speed_m_s: float = 0.001) -> None:
        """A new epoch of the leader: the tip along x of {S} at ``speed_m_s``."""
        self.leader = ScriptedLeader(lambda tau: np.array([speed_m_s * tau, 0.0, 0.0]), engage_at=time.monotonic(),
                                     epoch=epoch)  # fmt: skip

    def cycle(self) -> None:
        now = time.monotonic()
        sample = self.leader.sample(now) if self.leader is not None else None
        if sample is not None:
            self.link.held = ((sample, None), int(now * 1e9))
        self.node.cycle(now)
        time.sleep(0.0005)

    def until(self, predicate, what: str, timeout_s: float = 3.0):
        deadline = time.monotonic() + timeout_s
        while True:
            self.cycle()
            value = predicate()
            if value:
                return value
            assert time.monotonic() < deadline, f"timed out waiting for {what} (state {self.node.core.state.value}, " \
                                                f"fault {self.node.core.fault_reason})"  # fmt: skip

    @property
    def state(self) -> State:
        return self.node.core.state

    def close(self) -> None:
        self.backend.close()


@pytest.mark.network
def test_the_follower_holds_through_a_dropped_galil_stream_and_resumes_after_the_documented_reset(lab):
    """The scripted drop and return of the Galil stream while following: the follower faults naming
    the Galil, the controller stops the axes and nothing moves until the operator's reset, which is
    refused while the link is down; once reconnected, the reset is taken and a new engage moves again."""
    f = Follower(lab)
    try:
        f.engage(epoch=1)
        f.until(lambda: f.state == State.FOLLOWING and lab.galil.axis_speeds()["A"] != 0, "following")
        f.until(lambda: "x" in f.robot.status()["velocity_verified"], "the velocity unit verified")
        assert 0.5 <= f.robot.status()["velocity_ratio"]["x"] <= 2.0
        seen = len(lab.galil.commands_seen)
        lab.galil.drop_link()
        f.until(lambda: f.state == State.FAULT, "the fault", 2.0)
        assert f.node.core.fault_reason.startswith("galil: no Galil data record for"), f.node.core.fault_reason
        assert f.link.published[-1].fault.startswith("galil: no Galil data record for")  # on the wire
        wait_until(lambda: at_rest(lab), 2.0, "the controller to stop the axes")
        q_stopped = lab.world.robot.q.copy()
        f.link.resets.append("too early")
        f.until(lambda: f.node.last_reset_request is not None, "the reply")
        early = f.node.last_reset_request
        # (refused either way; which words depends on whether the reconnect thread has begun its outage yet,
        # which a loaded machine delays: seen in CI with two CPU hogs)
        assert not early["accepted"] and early["reason"].startswith(
            ("refused: galil: the link to the Galil is being", "refused: galil: the controller is being made ready"))
        lab.galil.restore_link()
        f.until(lambda: f.robot.reconnects == 1, "the reconnection")
        for _ in range(30):
            f.cycle()
            assert f.state == State.FAULT  # the reconnection clears nothing
        device = f.node.status()["devices"]["galil"]
        assert device["now"] is None and device["fault"].startswith("no Galil data record")
        assert moved_since(lab, q_stopped) < STILL
        assert not any(c.startswith(MOTION) for c in lab.galil.commands_seen[seen:])
        f.link.resets.append("operator: the Galil is back")
        f.until(lambda: f.node.last_reset_request["n"] == 2, "the reply")
        assert f.node.last_reset_request["accepted"], f.node.last_reset_request
        assert f.state == State.IDLE and moved_since(lab, q_stopped) < STILL
        f.until(lambda: all(lab.galil.axes[a].servo for a in "ABCEF"), "the motors on")
        f.engage(epoch=2)
        f.until(lambda: f.state == State.FOLLOWING and moved_since(lab, q_stopped) > 20, "following again")
        for _ in range(100):
            f.cycle()
        assert f.state == State.FOLLOWING, f.node.core.fault_reason
    finally:
        f.close()
