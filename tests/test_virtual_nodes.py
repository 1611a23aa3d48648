"""The live node classes on a virtual clock: the follower and leader nodes of ``sher-teleop
follower`` / ``leader``, joined by a simulated wire (the real codec and intake rules), run
together in one process in simulated time (issue 15: one node shell, live and simulated)."""

from __future__ import annotations

import dataclasses
import math
import time

import msgpack
import numpy as np
import pytest

from bridge.simlink import SimWire
from common.clock import LoopScheduler, VirtualClock, run_loops
from common.codec import encode_servo
from common.config import load_config
from common.events import CONFLICTING_STREAM, Kind
from common.keys import Keys
from common.kinematics import SherModel
from common.modes import Mode
from follower.core import FollowerCore
from follower.node import FollowerNode
from leader.core import LeaderCore
from leader.node import LeaderNode
from sim.live import LiveSimBackend
from sim.omni import OmniOperator, SimOmni

DELAY_S = 0.0005


def _nodes(mode: Mode = Mode.ADAPTIVE_TELEOPERATION, *overrides: str):
    config, model, keys = load_config(overrides), SherModel(), Keys("sher21")
    clock = VirtualClock(100.0)
    backend = LiveSimBackend(config.sim, model, t_start=clock.now())
    core = FollowerCore(model, config, mode, drive_timeout_s=backend.command_timeout_s, timer=clock.perf_counter)
    follower = FollowerNode(core, backend, config.control.rate_hz, keys.robot, clock=clock)
    wire = SimWire(clock, keys, delay_s=DELAY_S)
    follower.attach(wire.follower)
    holder: dict = {}
    operator = OmniOperator(
        config, vision=lambda: holder["node"].follower(), scale=lambda: holder["node"].core.scale, seed=config.sim.seed
    )
    lcore = LeaderCore(config.leader, "L1", epoch_base=0, security=config.security)
    leader = LeaderNode(lcore, SimOmni(config, operator), config.leader.rate_hz, keys.robot, clock=clock)
    holder["node"] = leader
    leader.attach(wire.leader("L1"))
    return clock, wire, follower, leader


def _run(clock, follower, leader, seconds: float) -> None:
    run_loops([(follower.loop, follower.cycle), (leader.loop, leader.cycle)], clock, seconds)


def test_the_live_nodes_run_together_on_a_virtual_clock_with_their_statistics_filled():
    clock, wire, follower, leader = _nodes()
    t0 = time.monotonic()
    _run(clock, follower, leader, 1.5)
    intruder = msgpack.packb({"leader": "L2"})
    wire.put("sher/sher21/servo_cr/*", intruder)  # a wildcard put: not a leader's key
    wire.put(wire.keys.servo_cr_of("L3"), b"\xc1")  # not msgpack
    _run(clock, follower, leader, 1.5)
    status, lstatus = follower.status(), leader.status()
    # simulated time: 3000 cycles each, none late, whatever the machine did meanwhile
    assert abs(follower.cycles - 3000) <= 2 and abs(leader.cycles - 3000) <= 2
    assert follower.misses == 0 and leader.misses == 0
    assert clock.now() == pytest.approx(103.0, abs=2e-3)
    assert time.monotonic() - t0 < 60  # (no wall-clock claim: only that it did not run in real time for long)
    assert status["state"] == "following" and status["leader"] == "L1", status["fault"]
    # latency from the echoes: two crossings of the wire plus the wait for the other's cycle
    rtt = status["latency"]["rtt_p50_ms"]
    assert 2 * DELAY_S * 1e3 <= rtt < 2 * DELAY_S * 1e3 + 2.0, status["latency"]
    assert lstatus["latency"]["rtt_p50_ms"] >= 2 * DELAY_S * 1e3
    assert status["latency"]["lost"] == 0 and status["latency"]["received"] > 2500
    # the phase lock: the follower's cycles start the configured lead after the leader's samples arrive
    loop = status["loop"]
    assert loop["leader_sample_age_us_p50"] == pytest.approx(loop["phase_lock_lead_us"], abs=25), loop
    assert loop["fresh_sample_pct"] > 99.0, loop
    # wire rejections, counted by the same rules as over Zenoh, in status and in measured
    counts = status["wire_rejected"]["counts"]
    assert counts.get("servo_cr_key") == 1 and sum(counts.values()) == 2, counts
    assert wire.follower.published == follower.cycles + 0  # one measured per cycle
    # the command the backend applied is published beside the one asked (the simulated drive's clip)
    applied = follower.last_measured.q_dot_applied
    assert applied == tuple(follower.backend.world.robot.command.tolist()) and any(applied)
    assert leader.core.follower.q_dot_applied is not None  # through the codec
    # the tip moved under the operator's hand
    assert follower.last_output.kin is not None and np.isfinite(follower.last_output.kin.q).all()


def test_a_virtual_run_is_the_same_twice():
    """Nothing of the host's clock reaches the control: two runs end in the same state, bit for bit."""
    finals = []
    for _ in range(2):
        clock, _, follower, leader = _nodes()
        _run(clock, follower, leader, 1.0)
        finals.append((follower.backend.world.robot.q.copy(), follower.core.state, leader.core.scale))
    assert np.array_equal(finals[0][0], finals[1][0]) and finals[0][1:] == finals[1][1:]


def _same(a, b) -> bool:
    """Equal bit for bit, through tuples, named tuples, dataclasses and arrays."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b)) and np.asarray(a).dtype == np.asarray(b).dtype
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, tuple):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


def test_a_cycle_replayed_from_its_recorded_inputs_gives_the_same_outputs_bit_for_bit():
    """Issue 15: every input of the follower core's cycle is in its CycleInput (readings, leader
    samples, pedal, device fault, and the requests: reset, an outside fault, mode), so the live
    node's cycles, recorded, replay exactly on a fresh core."""
    clock, wire, follower, leader = _nodes()
    log = []
    step = follower.core.step
    follower.core.step = lambda inp: log.append((inp, step(inp))) or log[-1][1]
    _run(clock, follower, leader, 1.5)
    wire.follower.request_mode(Mode.TELEOPERATION)  # refused: the operator is engaged
    _run(clock, follower, leader, 0.01)
    follower._guard_fault = "loop_stalled: a fault found outside the cycle (test)"
    _run(clock, follower, leader, 0.01)
    wire.follower.request_reset("after the test's fault")
    wire.follower.request_mode(Mode.TELEOPERATION)  # accepted once the fault is cleared
    _run(clock, follower, leader, 0.5)
    kinds = [(bool(o.mode_replies), bool(o.reset_replies), i.fault is not None) for i, o in log]
    assert kinds.count((True, False, False)) == 1 and kinds.count((False, False, True)) == 1
    assert [o.mode_replies[0][1] for _, o in log if o.mode_replies] == [False, True]
    assert [o.reset_replies[0][1] for _, o in log if o.reset_replies] == [True]
    assert follower.core.mode == Mode.TELEOPERATION and len(log) > 1900

    config, model = follower.core.config, follower.core.model
    fresh = FollowerCore(model, config, Mode.ADAPTIVE_TELEOPERATION, drive_timeout_s=follower.backend.command_timeout_s,
                         timer=VirtualClock().perf_counter)  # fmt: skip
    for k, (inp, out) in enumerate(log):
        again = fresh.step(inp)
        assert _same(again, out), f"cycle {k} differs"


@pytest.mark.slow  # 2 simulated s
def test_a_run_with_a_cycle_that_raised_replays_from_the_cores_recorded_calls():
    """The one call into the follower core besides ``step`` is ``fault`` (a cycle that raised
    outside the core, or a loop stall found mid-cycle): recorded with the cycles' inputs, the
    run replays on a fresh core bit for bit, the exception's fault and the reset after it included."""
    clock, wire, follower, leader = _nodes()
    log = []
    core, step, fault = follower.core, follower.core.step, follower.core.fault
    core.step = lambda inp: log.append(("step", inp, step(inp))) or log[-1][2]
    core.fault = lambda reason, cause: log.append(("fault", (reason, cause), fault(reason, cause))) or log[-1][2]
    _run(clock, follower, leader, 1.0)
    backend, read_fbg = follower.backend, follower.backend.read_fbg
    backend.read_fbg = lambda: (_ for _ in ()).throw(OSError("the interrogator's socket broke (test)"))
    _run(clock, follower, leader, 0.005)  # every one of these cycles raises before the core runs
    backend.read_fbg = read_fbg
    _run(clock, follower, leader, 0.01)
    wire.follower.request_reset("after the test's exception")
    _run(clock, follower, leader, 1.0)
    faults = [entry for entry in log if entry[0] == "fault"]
    assert len(faults) >= 5 and all("OSError" in reason for _, (reason, _c), _e in faults)
    assert [e.kind for e in faults[0][2]] == [Kind.FAULT] and all(not e for _, _a, e in faults[1:])
    assert any(o.reset_replies and o.reset_replies[0][1] for kind, _i, o in log if kind == "step")
    assert follower.core.state.value == "following", follower.core.fault_reason

    config, model = core.config, core.model
    fresh = FollowerCore(model, config, Mode.ADAPTIVE_TELEOPERATION, drive_timeout_s=backend.command_timeout_s,
                         timer=VirtualClock().perf_counter)  # fmt: skip
    for k, (kind, args, out) in enumerate(log):
        again = fresh.step(args) if kind == "step" else fresh.fault(*args)
        assert _same(again, out), f"call {k} ({kind}) differs"


def test_a_reset_whose_cycle_faults_again_is_answered_not_accepted_saying_why():
    """Found by review: a reset taken in a cycle in which a device faulted anew was answered
    "accepted" while the follower was back in fault."""
    clock, wire, follower, leader = _nodes()
    _run(clock, follower, leader, 0.5)
    follower._guard_fault = "loop_stalled: a fault found outside the cycle (test)"
    _run(clock, follower, leader, 0.01)
    assert follower.core.state.value == "fault"
    # a device that latched a fault just before the cycle that takes the reset (the reset clears its latch)
    backend, link, latched = follower.backend, follower.link, {"n": 0, "reason": None}
    backend.latches = lambda: (latched["n"],)
    backend.fault = lambda: latched["reason"]
    backend.reset_fault = lambda latches=None: latched.update(reason=None)  # None: taken, the device is good
    take = link.reset_requests

    def reset_requests():
        resets = take()
        if resets:  # the device latches as the reset arrives: both reach the same cycle
            latched.update(n=1, reason="the drive's amplifier faulted (test)")
        return resets

    link.reset_requests = reset_requests
    wire.follower.request_reset("operator")
    _run(clock, follower, leader, 0.01)
    reply = follower.last_reset_request
    assert reply is not None and not reply["accepted"], reply
    assert "loop_stalled" in reply["reason"] and "amplifier faulted" in reply["reason"], reply
    assert follower.core.state.value == "fault" and follower.status()["last_reset_request"] == reply


def test_the_leaders_cycles_replay_from_their_inputs_too():
    """The leader core's inputs (time, device sample, the follower sample it took, a scale request)
    replay its cycles on a fresh core, bit for bit."""
    clock, wire, follower, leader = _nodes()
    log = []
    step = leader.core.step
    leader.core.step = lambda *a, **k: log.append(step(*a, **k)) or log[-1]
    inputs = []
    cycle = leader.cycle

    def recorded(now):
        out = cycle(now)
        inputs.append(leader.last_input)
        return out

    run_loops([(follower.loop, follower.cycle), (leader.loop, recorded)], clock, 1.0)
    wire.leader("L1").request_scale(0.1)
    run_loops([(follower.loop, follower.cycle), (leader.loop, recorded)], clock, 0.5)
    assert sum(1 for i in inputs if i[3] is not None) == 1 and leader.core.scale == 0.1
    config = follower.core.config
    fresh = LeaderCore(config.leader, "L1", epoch_base=0, security=config.security)
    for k, (inp, out) in enumerate(zip(inputs, log)):
        assert _same(fresh.step(*inp), out), f"cycle {k} differs"


def test_a_mimic_on_the_wire_under_the_engaged_leaders_id_holds_the_live_follower():
    """The node hands its link the followed stream and the link's count back to the core: a
    sender on the bus that copies L1's id, epoch and start and stays 10 samples (5 ms) ahead
    of it, steering along y, holds the follower within those 10 samples."""
    clock, wire, follower, leader = _nodes(Mode.TELEOPERATION)
    loops = LoopScheduler([(follower.loop, follower.cycle), (leader.loop, leader.cycle)], clock)
    loops.run_until(clock.now() + 1.0)
    assert follower.core.state.value == "following" and follower.core.leader == "L1"
    y0 = follower.last_output.kin.p_spatial_tip[1]
    for k in range(200):
        real = leader.last_output.servo  # what L1 put last
        mimic = dataclasses.replace(real, seq=real.seq + 10, t=real.t + 5_000_000,
                                    cp=(real.cp[0], real.cp[1] + 2e-5 * k, real.cp[2]))  # fmt: skip
        wire.put(wire.keys.servo_cr_of("L1"), encode_servo(mimic))
        loops.run_until(clock.now() + 0.001)
        if follower.core.state.value != "following":
            break
    assert follower.core.state.value == "hold" and k <= 12, k
    assert follower.core.rejected["conflicting_stream"] == 1
    held = [e for e in follower.last_output.events if e.kind == Kind.RELEASE and e.cause == CONFLICTING_STREAM]
    assert held and "leader 'L1'" in held[0].text, follower.last_output.events
    assert abs(follower.last_output.kin.p_spatial_tip[1] - y0) < 0.2e-3
