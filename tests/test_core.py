"""The follower core's safety behaviour: bad inputs, watchdog, engage rules, modes, faults."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common import events as ev
from common.events import Kind
from common.modes import Mode
from follower.core import CycleInput
from follower.interfaces import FbgReading, JointReading, WrenchReading
from sim.scripted import ScriptedLeader
from tests.helpers import line, rig, run_leader, tip

MOVING = line(np.array([5e-3, 0.0, 0.0]), 2.0)  # 2.5 mm/s along spatial x


def engaged_rig(mode=Mode.TELEOPERATION, *overrides):
    r = rig(mode, *overrides)
    leader = ScriptedLeader(MOVING, engage_at=0.0)
    run_leader(r, leader, 0.2)
    assert r.core.state.value == "following"
    return r, leader


def readings(r):
    w = r.world
    return w.read_joints(), w.read_fbg(), w.read_wrench()


BAD_INPUTS = {
    "joints q NaN": lambda j, f, h: (replace(j, q=np.array([np.nan, 0, 0, 0, 0.0])), f, h),
    "joints q inf": lambda j, f, h: (replace(j, q=np.array([0, np.inf, 0, 0, 0.0])), f, h),
    "joints q beyond the stops": lambda j, f, h: (replace(j, q=np.array([0.2, 0, 0, 0, 0.0])), f, h),
    "joints wrong shape": lambda j, f, h: (replace(j, q=np.zeros(4)), f, h),
    "joints as a list": lambda j, f, h: (replace(j, q=[0.0] * 5), f, h),
    "joints time NaN": lambda j, f, h: (replace(j, t=math.nan), f, h),
    "fbg NaN": lambda j, f, h: (j, replace(f, fs_body=np.array([np.nan, 0.0])), h),
    "fbg huge": lambda j, f, h: (j, replace(f, fs_body=np.array([1e9, 0.0])), h),
    "fbg depth inf": lambda j, f, h: (j, replace(f, depth=math.inf), h),
    "fbg tip force string": lambda j, f, h: (j, replace(f, ftip="0.1"), h),
}


@pytest.mark.parametrize("mode", [Mode.ADAPTIVE_TELEOPERATION, Mode.ADAPTIVE_COOPERATIVE])
@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_sensor_input_is_refused_clearly_and_never_reaches_the_robot(mode, name):
    r = rig(mode)
    if mode.is_teleoperation:
        r, _ = engaged_rig(mode)
    else:
        for _ in range(50):
            r.cycle(pedal=True)
    j, f, h = BAD_INPUTS[name](*readings(r))
    out = r.core.step(CycleInput(t=r.world.t, joints=j, fbg=f, handle=h, servo=tuple(r._newest.values()), pedal=True))
    assert np.array_equal(out.q_dot, np.zeros(5))
    rejections = [e for e in out.events if e.kind == Kind.READING_REJECTED]
    assert rejections, out.events
    assert rejections[0].cause in r.core.rejected  # the counter's kind
    reason = rejections[0].text
    assert len(reason) > 25 and ("'" in reason or "timestamp" in reason)  # names the field
    assert sum(r.core.rejected.values()) >= 1


def test_bad_handle_wrench_stops_cooperative_motion_and_is_counted():
    r = rig(Mode.COOPERATIVE)
    for _ in range(10):
        r.cycle(pedal=True)
    j, f, h = readings(r)
    bad = replace(h, wrench_body=np.array([np.nan, 0, 0, 0, 0, 0.0]))
    out = r.core.step(CycleInput(t=r.world.t, joints=j, fbg=f, handle=bad, pedal=True))
    assert np.array_equal(out.q_dot, np.zeros(5)) and r.core.rejected["handle"] == 1


def test_a_run_of_bad_readings_faults_and_only_a_reset_clears_it():
    r, leader = engaged_rig()
    n = r.config.control.sensor_fault_cycles
    for _ in range(n):
        j, f, h = readings(r)
        out = r.core.step(CycleInput(t=r.world.t, joints=replace(j, q=np.full(5, np.nan)), fbg=f, handle=h))
        r.world.advance(r.dt)
    assert out.state.value == "fault"
    # good data again, the leader re-engages: still faulted, nothing moves
    leader.epoch += 1
    leader.engage_at = r.world.t
    outs = run_leader(r, leader, 0.1)
    assert all(o.state.value == "fault" and not o.q_dot.any() for o in outs)
    assert r.core.request_mode(Mode.COOPERATIVE)[0] is False
    assert r.core.reset_fault() and r.core.state.value == "idle"


def test_every_state_change_is_one_typed_event_with_its_cause_and_both_states():
    r = rig(Mode.TELEOPERATION)
    leader = ScriptedLeader(MOVING, engage_at=0.0)
    outs = run_leader(r, leader, 0.1)  # engage
    outs += [r.cycle(None) for _ in range(100)]  # the leader goes silent: the watchdog
    leader.epoch += 1
    leader.engage_at = r.world.t
    outs += run_leader(r, leader, 0.05)  # a new epoch
    outs.append(r.core.step(CycleInput(t=r.world.t, joints=r.world.read_joints(), fbg=r.world.read_fbg(),
                                       handle=r.world.read_wrench(), fault="the loop stalled 80 ms")))  # fmt: skip
    changes = [(e.kind, e.cause, e.before, e.after) for o in outs for e in o.events if e.before is not None]
    assert changes == [
        (Kind.ENGAGE, ev.LEADER_EPOCH, "idle", "following"),
        (Kind.TIMEOUT, ev.WATCHDOG, "following", "hold"),
        (Kind.ENGAGE, ev.LEADER_EPOCH, "hold", "following"),
        (Kind.FAULT, ev.LOOP_STALL, "following", "fault"),
    ]
    # as many changes as the states the cycles went through, and each names its reason for people
    states = [o.state.value for o in outs]
    assert sum(a != b for a, b in zip(["idle", *states], states)) == sum(b != a for _, _, b, a in changes)
    assert "the loop stalled 80 ms" in outs[-1].events[-1].text == str(outs[-1].events[-1])


def step_now(r, **requests):
    w = r.world
    return r.core.step(CycleInput(t=w.t, joints=w.read_joints(), fbg=w.read_fbg(), handle=w.read_wrench(), **requests))


def changes_of(out):
    return [(e.kind, e.before, e.after) for e in out.events if e.before is not None]


def test_a_reset_and_a_mode_change_are_events_too_and_a_reset_with_a_new_fault_is_two():
    """Found by review: a reset (fault -> idle) and a mode change (hold -> idle) changed the state
    with no event, and a reset with a new fault in its cycle gave one event for two changes."""
    r = rig(Mode.TELEOPERATION)
    step_now(r, fault="the loop stalled 80 ms")
    out = step_now(r, reset_requests=("operator",))
    assert out.reset_replies[0][1] and changes_of(out) == [(Kind.RESET, "fault", "idle")]
    step_now(r, fault="first")
    out = step_now(r, reset_requests=("operator",), backend_fault="galil: the drive faulted")
    assert changes_of(out) == [(Kind.RESET, "fault", "idle"), (Kind.FAULT, "idle", "fault")]
    assert out.reset_replies == (("operator", True, "first", "galil: the drive faulted", None),)  # says both
    assert out.events[-1].cause == ev.BACKEND
    step_now(r, reset_requests=("operator",))
    run_leader(r, ScriptedLeader(MOVING, engage_at=r.world.t, epoch=7), 0.1)
    [r.cycle(None) for _ in range(100)]  # the watchdog: hold
    assert r.core.state.value == "hold"
    out = step_now(r, mode_requests=(Mode.COOPERATIVE,))
    assert out.mode_replies[0][1] and changes_of(out) == [(Kind.MODE_CHANGE, "hold", "idle")]
    assert out.events[0].cause == ev.REQUEST and "teleoperation -> cooperative" in out.events[0].text


def test_resets_asked_twice_in_one_cycle_get_one_answer_and_a_reset_without_a_fault_is_refused():
    """Found by review: the second of two resets in one cycle read "not in fault" and, the
    status holding the newest reply, made the reset that had cleared the fault look refused."""
    r = rig(Mode.TELEOPERATION)
    step_now(r, fault="first")
    out = step_now(r, reset_requests=("A", "B"))
    assert out.reset_replies == (("A", True, "first", None, None), ("B", True, "first", None, None))
    assert changes_of(out) == [(Kind.RESET, "fault", "idle")]  # one reset, not two
    out = step_now(r, reset_requests=("C", "D"))
    assert out.reset_replies == (("C", False, None, None, None), ("D", False, None, None, None))


def test_invalid_leader_samples_cannot_even_be_built():
    from common.errors import InvalidInput
    from common.messages import ServoCr

    with pytest.raises(InvalidInput, match="non-finite"):
        ServoCr("x", 1, 1, 10, 0, True, 1.0, (0, 0, 0), (0, 0, 0), (math.nan, 0, 0), (0, 0, 0))


def test_watchdog_stops_user_motion_within_one_cycle_and_resume_needs_a_new_epoch():
    r, leader = engaged_rig()
    timeout = r.config.control.watchdog_ms * 1e-3
    last_rx = r.world.t - r.dt  # the last cycle received a sample
    outs = [r.cycle(None) for _ in range(int(1.5 * timeout / r.dt))]
    first_hold = next(i for i, o in enumerate(outs) if o.state.value == "hold")
    assert outs[first_hold].t - last_rx <= timeout + 2 * r.dt
    assert not outs[first_hold].q_dot.any()
    held = tip(r)
    # the same epoch comes back (a frozen leader resuming): no motion
    run_leader(r, leader, 0.3)
    assert r.core.state.value == "hold"
    assert np.linalg.norm(tip(r) - held) < 1e-8
    # a new engage (new epoch) follows only what happens after it
    fresh = ScriptedLeader(MOVING, engage_at=r.world.t, epoch=leader.epoch + 1)
    start = tip(r)
    run_leader(r, fresh, 0.4)
    assert r.core.state.value == "following"
    moved = tip(r) - start
    # 0.4 s at 2.5 mm/s = 1 mm commanded; what moved is bounded by the tip speed limit
    assert np.linalg.norm(moved) <= r.config.qp.tip_speed_max_m_s * 0.4 + 1e-6
    assert moved[0] > 0.5e-3


def test_a_watchdog_trip_names_a_stall_of_the_follower_itself():
    """The kernel can stop a real-time loop for 50 ms (a full machine): a trip after a gap of more
    than half the timeout says so, where a silent leader's does not, and the robot stops all the same."""

    def trip_after(silent_s: float, stall_s: float):
        r, _ = engaged_rig()
        for _ in range(round(silent_s / r.dt)):  # the leader silent, the loop running
            r.cycle(None)
        r.world.advance(stall_s)  # then no cycle at all for stall_s
        out = r.cycle(None)
        trips = [e for _, e in r.trace.events if e.kind == Kind.TIMEOUT]
        assert out.state.value == "hold" and not out.q_dot.any()
        assert len(trips) == 1 and r.core.watchdog_trips == 1
        return r, trips[0].text

    r, text = trip_after(0.0, 0.06)
    assert "this loop itself had not run for 61.0 ms" in text  # the stall and one period
    assert r.core.last_trip_gap_s == pytest.approx(0.06 + r.dt)
    assert r.core.last_trip_age_s == pytest.approx(0.06 + r.dt)
    assert "this loop itself had not run for 31.0 ms" in trip_after(0.025, 0.03)[1]
    r, text = trip_after(0.035, 0.02)  # 21 ms: below half the timeout
    assert "had not run" not in text and r.core.last_trip_gap_s == pytest.approx(0.021)
    r, text = trip_after(0.06, 0.0)  # the loop never stopped
    assert "had not run" not in text and r.core.last_trip_gap_s == pytest.approx(r.dt)


def test_cycles_whose_readings_were_refused_are_no_stall():
    """The loop ran every period, but 30 cycles refused a NaN reading (a fault only after 40 here):
    the trip that follows is the silent leader's, not a stall of the loop."""
    r, _ = engaged_rig(Mode.TELEOPERATION, "control.sensor_fault_cycles=40")
    for _ in range(25):
        r.cycle(None)
    for _ in range(30):
        j, f, h = readings(r)
        j = replace(j, q=np.array([np.nan, 0, 0, 0, 0.0]))
        r.core.step(CycleInput(t=r.world.t, joints=j, fbg=f, handle=h, servo=r.held(), pedal=False))
        r.world.advance(r.dt)
    out = r.cycle(None)
    trips = [e for e in out.events if e.kind == Kind.TIMEOUT]
    assert out.state.value == "hold" and len(trips) == 1 and "had not run" not in trips[0].text
    assert r.core.last_trip_gap_s == pytest.approx(r.dt)


def test_a_trip_on_the_first_cycle_blames_no_stall():
    """A sample that waited 60 ms for the follower's first cycle: engaged and tripped at once,
    nothing moves, and there was no previous cycle to have stalled."""
    r = rig(Mode.TELEOPERATION)
    r.receive(ScriptedLeader(MOVING, engage_at=0.0).sample(r.world.t))
    r.world.advance(0.06)
    start = tip(r)
    out = r.cycle(None)
    assert out.state.value == "hold" and not out.q_dot.any()
    trips = [e for _, e in r.trace.events if e.kind == Kind.TIMEOUT]
    assert len(trips) == 1 and "had not run" not in trips[0].text
    assert r.core.last_trip_gap_s is None
    r.world.advance(r.dt)
    assert np.linalg.norm(tip(r) - start) < 1e-9


def test_an_epoch_already_running_when_first_seen_is_not_engaged():
    r = rig(Mode.TELEOPERATION)
    leader = ScriptedLeader(MOVING, engage_at=0.0)
    for _ in range(200):  # the leader has been engaged for 200 ms before the follower hears it
        r.cycle(None)
    start = tip(r)
    run_leader(r, leader, 0.2)
    assert r.core.state.value == "idle"
    assert r.core.rejected["stale_engage"] == 1
    assert np.linalg.norm(tip(r) - start) < 1e-9


def test_a_second_leader_is_refused_while_the_first_is_engaged():
    r, first = engaged_rig()
    intruder = ScriptedLeader(line(np.array([0.0, 5e-3, 0.0]), 1.0), engage_at=r.world.t, leader_id="other", epoch=99)
    for _ in range(100):
        t = r.world.t
        s1, s2 = first.sample(t), intruder.sample(t)
        r.receive(s1)
        out = r.cycle(s2)  # the intruder's sample is the newest in the ring
    assert r.core.leader == "scripted"
    assert r.core.rejected["foreign_leader"] >= 50
    refusals = [e for _, e in r.trace.events if e.kind == Kind.LEADER_REFUSED]
    assert "'other'" in refusals[0].text
    assert len(refusals) == 1  # reported once, counted every time
    assert out.state.value == "following"


def test_mode_change_is_refused_while_engaged_and_taken_in_hold():
    r, _ = engaged_rig()
    ok, reason = r.core.request_mode(Mode.COOPERATIVE)
    assert not ok and "release" in reason
    for _ in range(100):
        r.cycle(None)  # watchdog -> hold
    ok, _ = r.core.request_mode(Mode.ADAPTIVE_TELEOPERATION)
    assert ok and r.core.mode == Mode.ADAPTIVE_TELEOPERATION and r.core.state.value == "idle"


def test_adaptive_relief_keeps_running_in_hold_and_nothing_moves_in_idle():
    r = rig(Mode.ADAPTIVE_TELEOPERATION, "sim.eye.sclera_stiffness_N_m=200")
    leader = ScriptedLeader(lambda t: np.array([4e-3 * t, 0.0, 0.0]), engage_at=0.0)
    outs = run_leader(r, leader, 0.6)
    assert any(o.adaptive and any(o.adaptive.active) for o in outs)
    # the leader vanishes mid-push: hold, but the sclera is still relieved
    outs = [r.cycle(None) for _ in range(1500)]
    assert outs[-1].state.value == "hold"
    assert any(o.q_dot.any() for o in outs if o.state.value == "hold")
    fs = np.linalg.norm(r.trace.arrays()["fs_body"][-500:], axis=1)
    assert fs.max() < 0.120
    # a fresh core in idle never moves, whatever the sclera force
    idle = rig(Mode.ADAPTIVE_COOPERATIVE)
    idle.world.robot.q[0] += 1e-3  # push the shaft sideways: about 200 mN on the sclera
    outs = [idle.cycle(pedal=False) for _ in range(200)]
    assert all(o.state.value == "idle" and not o.q_dot.any() for o in outs)


def test_clean_readings_are_passed_through_unchanged(model, config):
    r = rig(Mode.TELEOPERATION)
    j, f, h = readings(r)
    out = r.core.step(CycleInput(t=r.world.t, joints=j, fbg=f, handle=h))
    assert out.fbg is f and out.handle is h and out.events == ()
    assert isinstance(j, JointReading) and isinstance(f, FbgReading) and isinstance(h, WrenchReading)


def test_a_stop_while_the_joints_still_move_goes_through_the_qp_shaping():
    """Found by review: with nothing asked (a release, a hold, the deadband) the core sent zero
    straight to the drive, which brakes each joint at its own acceleration limit and can bend the
    stop into the eye (0.6 mm/s, 3.9 um; the QP's stop shaping is tested in test_qp). Now a stop is
    the QP's while the joints move, and zero once they are at rest."""
    r = rig(Mode.TELEOPERATION)
    leader = ScriptedLeader(line(np.array([0.004, 0.0, 0.0]), 0.8), engage_at=0.0, release_at=0.5)
    outs = run_leader(r, leader, 0.7)
    held = [o for o in outs if o.state.value == "hold"]
    assert held and held[0].qp is not None and not held[0].v_des_body.any()  # braking: shaped by the QP
    assert held[-1].qp is None and not held[-1].q_dot.any()  # at rest: zero, no QP


@pytest.mark.parametrize("reference", [False, True])
def test_a_qp_without_an_answer_commands_zero_is_an_event_and_a_run_of_them_faults(reference, monkeypatch):
    """A twist the QP cannot solve (not finite: a broken input to the law) gives no command, an event
    each cycle, and after ``qp_fault_cycles`` of them a fault; the compiled control kernel and the
    reference decide alike."""
    r = rig(Mode.COOPERATIVE)
    if reference:
        from follower.core import FollowerCore

        r.core = FollowerCore(r.model, r.config, Mode.COOPERATIVE, reference=True)
    for _ in range(10):
        r.cycle(pedal=True)
    assert r.core.state.value == "following"
    monkeypatch.setattr(r.core._admittance, "twist", lambda: np.array([np.nan, 0, 0, 0, 0, 0.0]))
    outs = [r.cycle(pedal=True) for _ in range(r.config.control.qp_fault_cycles)]
    assert all(not out.q_dot.any() for out in outs)
    assert all(Kind.QP_FAILED in [e.kind for e in out.events] for out in outs)
    assert [out.state.value for out in outs] == ["following"] * (len(outs) - 1) + ["fault"]
    assert "consecutive QP failures" in r.core.fault_reason and r.core.qp_failures_total == len(outs)


def test_in_a_leaders_session_only_it_or_an_operator_changes_the_mode_or_resets():
    """Found from outside: any leader certificate could put follower/mode and follower/reset, so omni-2
    switched the follower to cooperative during a 150 ms hold of engaged omni-1 (which left omni-1 out).
    From its engage until the follower is idle again (through a hold and a fault) the session is that
    leader's: another leader is refused, saying whose session it is; the leader and an operator are not."""
    from common.keys import LEADER, OPERATOR, Sender

    r, leader = engaged_rig()
    owner, other, op = Sender(LEADER, leader.leader_id), Sender(LEADER, "omni-2"), Sender(OPERATOR, "nurse")
    assert r.core.session_leader == leader.leader_id
    for _ in range(100):
        r.cycle(None)  # the leader's samples stop: the watchdog holds
    assert r.core.state.value == "hold"
    out = step_now(r, mode_requests=(Mode.COOPERATIVE,), mode_senders=(other,))
    (mode, ok, reason), = out.mode_replies
    assert not ok and f"leader {leader.leader_id!r}'s session" in reason and "leader omni-2" in reason
    assert r.core.mode == Mode.TELEOPERATION and r.core.state.value == "hold" and not changes_of(out)
    out = step_now(r, mode_requests=(Mode.ADAPTIVE_TELEOPERATION,), mode_senders=(owner,))
    assert out.mode_replies[0][1] and r.core.state.value == "idle" and r.core.session_leader is None
    # once idle, anyone may: the session ended
    out = step_now(r, mode_requests=(Mode.TELEOPERATION,), mode_senders=(other,))
    assert out.mode_replies[0][1] and r.core.mode == Mode.TELEOPERATION
    # a fault during a leader's session: only it or an operator resets it
    run_leader(r, ScriptedLeader(MOVING, engage_at=r.world.t, epoch=9, leader_id=leader.leader_id), 0.1)
    assert r.core.state.value == "following"
    step_now(r, fault="the loop stalled 80 ms")
    out = step_now(r, reset_requests=("mine now",), reset_senders=(other,))
    assert out.reset_replies[0][:2] == ("mine now", False) and "leader omni-2" in out.reset_replies[0][4]
    assert r.core.state.value == "fault"
    out = step_now(r, reset_requests=("checked", "again"), reset_senders=(op, other))  # the second: refused still
    assert [reply[1] for reply in out.reset_replies] == [True, False] and r.core.state.value == "idle"
    # the pedal of a cooperative mode is no leader's session
    step_now(r, mode_requests=(Mode.COOPERATIVE,), mode_senders=(other,))
    for _ in range(5):
        r.cycle(pedal=True)
    assert r.core.state.value == "following" and r.core.session_leader is None


def test_another_leader_taking_over_a_held_session_gets_no_say_on_its_mode():
    """Found by review: in A's hold, B engaged a fresh epoch for 20 ms and released, which made the
    session B's: B's mode change was then taken and A's refused. The session stays its first leader's
    until the follower is idle again."""
    from common.keys import LEADER, Sender

    r, leader = engaged_rig()
    for _ in range(100):
        r.cycle(None)  # A's samples stop: hold
    run_leader(r, ScriptedLeader(MOVING, engage_at=r.world.t, leader_id="omni-2"), 0.05)
    assert r.core.state.value == "following" and r.core.leader == "omni-2"
    for _ in range(100):
        r.cycle(None)
    assert r.core.state.value == "hold" and r.core.session_leader == leader.leader_id
    out = step_now(r, mode_requests=(Mode.COOPERATIVE,), mode_senders=(Sender(LEADER, "omni-2"),))
    assert not out.mode_replies[0][1] and r.core.mode == Mode.TELEOPERATION
    out = step_now(r, mode_requests=(Mode.COOPERATIVE,), mode_senders=(Sender(LEADER, leader.leader_id),))
    assert out.mode_replies[0][1] and r.core.mode == Mode.COOPERATIVE
