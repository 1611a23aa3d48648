"""The follower node's shell: an exception in the cycle and a stalled loop fault the follower
visibly, and only a reset clears it (real time, in one process, with a recording link)."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from common.config import load_config
from common.kinematics import SherModel
from common.modes import Mode
from follower.core import FollowerCore
from follower.node import FollowerNode
from sim.live import LiveSimBackend
from tests.helpers import RecordingLink

pytestmark = pytest.mark.slow  # real time, threads


def node_for(*overrides: str, mode=Mode.ADAPTIVE_COOPERATIVE):
    cfg = load_config(list(overrides))
    model = SherModel()
    core = FollowerCore(model, cfg, mode)
    backend = LiveSimBackend(cfg.sim, model, t_start=time.monotonic())
    commands: list[np.ndarray] = []
    command = backend.command_joint_velocity
    backend.command_joint_velocity = lambda q: (commands.append(np.array(q)), command(q))[1]
    node = FollowerNode(core, backend, cfg.control.rate_hz)
    link = RecordingLink()
    node.attach(link)
    return node, link, commands


def run_until(node, predicate, timeout_s: float = 30.0) -> None:
    stop = threading.Event()
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    try:
        while not predicate():
            assert time.monotonic() < deadline, (
                f"timed out: {node.cycles} cycles ({node.misses} misses), the loop thread "
                f"{'alive' if thread.is_alive() else 'ended'}, world t {node.backend.world.t:.3f} s, guard trips "
                f"{node.guard.trips} (longest gap {node.guard.longest_s * 1e3:.1f} ms), state {node.core.state}"
            )
            time.sleep(0.01)
    finally:
        stop.set()
        thread.join(10)


def test_an_exception_in_the_cycle_faults_the_follower_publishes_why_and_the_loop_goes_on(caplog):
    """Found by injection: the QP raising at cycle 200 ended the loop with the last sample saying
    state hold, fault None."""
    node, link, commands = node_for()
    n = [0]

    def failing_twist():  # some motion, so the QP runs; then the control part of the cycle raises
        n[0] += 1
        if n[0] == 200:
            raise RuntimeError("simulated solver panic")
        return np.array([1e-3, 0, 0, 0, 0, 0])

    node.core._admittance.twist = failing_twist
    run_until(node, lambda: node.cycles > 0 and n[0] >= 200 and node.cycles > 400)
    faults = [m for m in link.published if m.state == "fault"]
    assert faults and faults[0].fault == "exception: RuntimeError: simulated solver panic"
    assert faults[0].q_dot == (0.0,) * 5 and faults[0].q is None  # no reading vouched for
    i = link.published.index(faults[0])
    assert all(m.state == "fault" for m in link.published[i:-1])  # stays faulted; the loop went on
    assert node.status()["state"] == "fault" and node.status()["exceptions"] == 1
    assert not node.backend.world.powered
    assert sum("Traceback" in r.exc_text for r in caplog.records if r.exc_text) == 1
    # a reset clears it
    link.resets.append("checked")
    run_until(node, lambda: node.last_reset_request is not None)
    assert node.last_reset_request["accepted"] and node.core.state.value == "idle"


def test_the_loop_guard_faults_a_stalled_loop_from_its_own_thread():
    # the bound and the stall from this run's own scheduling noise: the longest time without a
    # completed cycle over half a second of a healthy loop (a spurious trip would be a test error), at
    # least 50 ms: with two CPU hogs beside the suite, a healthy loop on the normal scheduler once went
    # 12.4 ms without a cycle after half a second that had seen under 2.5 ms (a 10 ms floor then)
    quiet, _, _ = node_for("control.loop_guard_ms=10000")
    t_end = time.monotonic() + 0.5
    run_until(quiet, lambda: time.monotonic() > t_end)
    bound_ms = max(50.0, 4e3 * quiet.guard.longest_s)
    stall_ms = 5 * bound_ms
    node, link, commands = node_for(
        f"control.loop_guard_ms={bound_ms}", "sim.fault.kind=loop-stall", "sim.fault.at_s=1e9",
        f"sim.fault.magnitude={stall_ms}",
    )  # fmt: skip
    # the stall placed 0.3 s after the guard is armed (by the loop's first completed cycle): at a fixed world time
    # it fell, on a loaded machine whose start of the loop took over 0.3 s, in the very first cycle, before the
    # guard watches (27,393 cycles, no trip, the longest gap 5.8 ms)
    stall_at = []

    def tripped() -> bool:
        faults, world = node.backend.world.faults, node.backend.world
        if not stall_at and node.cycles > 10:
            faults.cfg = dataclasses.replace(faults.cfg, at_s=world.t + 0.3)
            stall_at.append(faults.cfg.at_s)
        return node.guard.trips > 0 and node.core.state.value == "fault"

    # (time for the stall itself too: on a loaded machine the bound, and so the stall, is long)
    run_until(node, tripped, 30.0 + 2 * stall_ms / 1e3)
    faults = [m for m in link.published if m.state == "fault"]
    assert faults[0].fault.startswith("loop_stalled: no control cycle completed for")
    # the guard published it while the loop was stalled; the loop took the fault when it came back
    assert node.core.fault_reason.startswith("loop_stalled")
    assert not node.backend.world.powered
    assert node.status()["loop_guard"]["trips"] == 1
    assert stall_at and node.backend.world.t >= stall_at[0]  # it was the injected stall that tripped it


def test_a_stall_found_by_the_guard_stays_the_fault_when_the_next_cycle_raises():
    """Found by a review: the guard's fault, taken at a cycle's start, was lost when that cycle
    raised before the core took it (the fault then read only the exception)."""
    node, link, commands = node_for()
    node.cycle(time.monotonic())
    node._guard_fault = "loop_stalled: no control cycle completed for 150.0 ms (test)"
    sync = node.backend.sync
    node.backend.sync = lambda t: (_ for _ in ()).throw(RuntimeError("sync failed (test)"))
    node.cycle(time.monotonic())
    reason = node.core.fault_reason
    assert node.core.state.value == "fault" and reason.startswith("loop_stalled"), reason
    assert not commands[-1].any()  # zero commanded
    node.backend.sync = sync
    link.resets.append("after the test")
    node.cycle(time.monotonic())
    assert node.last_reset_request["accepted"] and node.core.state.value == "idle"


class RaisingOnce:
    """A backend's reading that raises in one cycle (an FBG driver's bug)."""

    def __init__(self, read, at: int) -> None:
        self.read, self.at, self.calls = read, at, 0

    def __call__(self):
        self.calls += 1
        if self.calls == self.at:
            raise ValueError("simulated driver bug")
        return self.read()


def test_requests_taken_by_a_cycle_that_raises_are_answered_refused_not_lost():
    """Before: the reset and mode requests a failing cycle had drained got no reply at all."""
    node, link, _ = node_for(mode=Mode.TELEOPERATION)
    node.backend.read_fbg = RaisingOnce(node.backend.read_fbg, at=3)
    modes = [[], [], [(Mode.COOPERATIVE, None)], []]
    link.mode_requests = lambda: modes.pop(0) if modes else []
    now = time.monotonic()
    for k in range(2):
        node.cycle(now + 1e-3 * k)
    link.resets.append("operator checked")
    assert node.cycle(now + 2e-3) is None  # the cycle raised
    assert node.core.state.value == "fault" and node.exceptions == 1
    reset, mode = node.last_reset_request, node.last_mode_request
    assert reset is not None and not reset["accepted"] and "raised" in reset["reason"]
    assert reset["note"] == "operator checked"
    assert mode == {"mode": "cooperative", "accepted": False, "reason": mode["reason"], "from": None}
    assert "raised" in mode["reason"]
    assert node.core.mode == Mode.TELEOPERATION
    # asked again, after the fault: taken
    link.resets.append("again")
    node.cycle(now + 3e-3)
    assert node.last_reset_request["accepted"] and node.last_reset_request["n"] == 2
    assert node.core.state.value == "idle"


def _faulted(node) -> None:
    """The node's follower in fault from outside its cycle (as an exception or a stall leaves it)."""
    node.cycle(time.monotonic())
    node.core.fault("first (test)")
    assert node.core.state.value == "fault"


def test_a_reset_whose_cycle_raises_after_the_cores_step_is_not_answered_accepted():
    """Found by review: the reply was given right after the core's step; the command to the
    drive raising later in that cycle left the follower in fault with the reply saying accepted."""
    node, link, _ = node_for()
    _faulted(node)
    command = node.backend.command_joint_velocity
    calls = []

    def raising_once(q):
        calls.append(q)
        if len(calls) == 1:
            raise OSError("the drive's socket broke (test)")
        return command(q)

    node.backend.command_joint_velocity = raising_once
    link.resets.append("operator")
    assert node.cycle(time.monotonic()) is None  # the cycle raised after the core took the reset
    reply = node.last_reset_request
    assert node.core.state.value == "fault" and "OSError" in node.core.fault_reason
    assert reply["n"] == 1 and not reply["accepted"] and "OSError" in reply["reason"], reply
    link.resets.append("again")  # the device is good now: taken
    node.cycle(time.monotonic())
    assert node.last_reset_request["accepted"] and node.last_reset_request["n"] == 2
    assert node.core.state.value == "idle"


def test_a_reset_whose_cycle_the_loop_guard_faults_after_the_cores_step_is_not_answered_accepted():
    """The guard's thread finding a stall while the core steps (a long solve) faults the follower
    in that cycle, after the core answered: the reply must not say accepted."""
    node, link, commands = node_for()
    _faulted(node)
    step = node.core.step
    stall = "loop_stalled: no control cycle completed for 150.0 ms (test)"

    def stalled_step(inp):
        out = step(inp)
        node._guard_fault = stall  # what the guard's thread sets when it trips
        return out

    node.core.step = stalled_step
    link.resets.append("operator")
    node.cycle(time.monotonic())
    reply = node.last_reset_request
    assert node.core.state.value == "fault" and node.core.fault_reason == stall
    assert not reply["accepted"] and "loop_stalled" in reply["reason"], reply


def test_two_resets_in_one_cycle_that_cleared_the_fault_both_say_accepted():
    """Two operators (or a repeated put) asking in the same cycle: the first cleared the fault; the
    second's "not in fault" overwrote the status's reply, so a reset that cleared everything read refused."""
    node, link, _ = node_for()
    _faulted(node)
    link.resets.extend(["operator A", "operator B"])
    node.cycle(time.monotonic())
    reply = node.last_reset_request
    assert node.core.state.value == "idle"
    assert reply["n"] == 2 and reply["accepted"] and "first (test)" in reply["reason"], reply


@pytest.mark.parametrize("rebias", [False, True])
def test_another_leaders_reset_in_a_faulted_session_never_reaches_the_devices(rebias):
    """Found by review: the core refused omni-2's reset in omni-1's faulted session, but the node had
    already given it to the backend (clearing a device's latched fault) or started the Net F/T's re-bias
    for it. Refused first now, in the node; the session's own reset still works."""
    from common.keys import LEADER, Sender

    node, link, _ = node_for()
    calls = []
    node.backend.reset_fault = lambda *a: calls.append("reset") or None
    node.backend.rebias = lambda: calls.append("rebias") or None
    node.cycle(time.monotonic())
    node.core.session_leader = "omni-1"  # (as an engage of omni-1 leaves it)
    node.core.fault("first (test)")
    link.resets.append(("mine now", Sender(LEADER, "omni-2")))
    link.rebias = rebias
    node.cycle(time.monotonic())
    reply = node.last_reset_request
    assert not reply["accepted"] and "leader 'omni-1'" in reply["reason"] and reply["from"] == "leader omni-2"
    assert calls == [] and node.core.state.value == "fault"
    link.resets.append(("checked", Sender(LEADER, "omni-1")))
    node.cycle(time.monotonic())
    assert node.last_reset_request["accepted"] and calls == ["reset"] and node.core.state.value == "idle"
