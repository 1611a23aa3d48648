"""The emulators' loop after a stall of its PC: the physics catches up in steps, the streams once."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from common.config import load_config
from common.kinematics import SherModel
from sim.emulators.loop import MAX_CATCH_UP_S, EmulatorLoop
from sim.robot import SimRobot


def _stop_after(stall_s: float) -> tuple[SimRobot, list[float]]:
    """A stage at 5 mm/s told to stop at 0.1 s; the loop then runs ``stall_s`` late once, then on time
    for 0.1 s more."""
    config, model = load_config(), SherModel()
    robot = SimRobot(model.limits, replace(config.sim.robot, command_timeout_s=1.0), np.zeros(5))
    loop = EmulatorLoop(0.001)
    streamed: list[float] = []
    loop.add_tick(lambda t, dt: robot.advance(dt), physics=True)
    loop.add_tick(lambda t, dt: streamed.append(dt))
    robot.command_joint_velocity(np.array([0.005, 0, 0, 0, 0]))
    t = 0.0
    loop.tick(t)
    for _ in range(100):
        t += 0.001
        loop.tick(t)
    robot.command_joint_velocity(np.zeros(5))
    t += stall_s
    loop.tick(t)
    for _ in range(100):
        t += 0.001
        loop.tick(t)
    return robot, streamed


def test_a_stage_decelerating_through_a_stall_of_the_emulator_follows_its_profile():
    """Found by the emulated demo on a throttled PC: after a 50 ms stall the world advanced in one
    step, a straight ramp from 5 mm/s to rest that the follower's drive model (rightly) does not
    predict; a real stage does not stall with the PC."""
    on_time, streamed_on_time = _stop_after(0.001)
    stalled, streamed = _stop_after(0.05)
    assert abs(stalled.q[0] - on_time.q[0]) < 1e-7, (stalled.q[0], on_time.q[0])  # one straight step: 70 um off
    assert abs(stalled.t - 0.25) < 1e-9 and abs(on_time.t - 0.201) < 1e-9
    assert len(streamed) == len(streamed_on_time) and max(streamed) == 0.05  # the streams ran once for it


def test_a_stall_longer_than_the_catch_up_makes_the_world_jump():
    stalled, _ = _stop_after(1.0)
    assert abs(stalled.t - (0.2 + MAX_CATCH_UP_S)) < 1e-9
