"""Every reading checked for freshness and consistency every cycle, with a named fault.

Faults are injected into the simulated world (``sim.fault``, the same injector as
``sher-teleop follower --set sim.fault.kind=K``); the true (simulated) motion after the
fault began must stay below 0.1 mm, in teleoperation and in the cooperative modes.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.modes import Mode
from follower.core import CycleInput
from follower.reading_health import ReadingHealth
from follower.reading_health_compiled import CompiledReadingHealth
from sim.scripted import ScriptedLeader, constant_push
from tests.helpers import line, rig, tip

pytestmark = pytest.mark.slow  # a second of simulation per case

FAULT_AT = 0.3
MAX_MOTION_M = 1e-4


def _run(mode: Mode, kind: str, *extra: str, seconds: float = 1.0, push=(0.0, 1.0, 0, 0, 0, 0)):
    """A 4 mm move along y of {S} over 0.8 s (5 mm/s, the tip speed limit) in teleoperation, a
    1 N push (5 mm/s) in the cooperative modes; ``kind`` injected at 0.3 s. Returns the rig,
    the cycles' outputs and the true tip position when the fault began."""
    sets = [f"sim.fault.kind={kind}", f"sim.fault.at_s={FAULT_AT}", *extra]
    hand = None if mode.is_teleoperation else constant_push(np.array(push))
    r = rig(mode, *sets, hand=hand)
    leader = ScriptedLeader(line(np.array([0.0, 0.004, 0.0]), 0.8), engage_at=0.0, leader_id="L1")
    outs, p_fault = [], None
    for _ in range(int(round(seconds / r.dt))):
        if p_fault is None and r.world.t >= FAULT_AT:
            p_fault = tip(r)
        s = leader.sample(r.world.t) if mode.is_teleoperation else None
        outs.append(r.cycle(s, pedal=True))
    return r, outs, p_fault


IMPLEMENTATIONS = {"reference": ReadingHealth, "compiled": CompiledReadingHealth}


@pytest.fixture(params=sorted(IMPLEMENTATIONS))
def health_class(request, monkeypatch):
    """The tests that build the checks themselves run on the reference and on the compiled checks
    (the core's, which every rig here runs)."""
    monkeypatch.setitem(globals(), "ReadingHealth", IMPLEMENTATIONS[request.param])
    return IMPLEMENTATIONS[request.param]


def _health():
    """The reading checks alone, with the default configuration and the simulated drive's timeout."""
    from common.config import load_config
    from common.kinematics import SherModel

    config = load_config()
    return ReadingHealth(config.control.readings, SherModel().limits, config.sim.robot.command_timeout_s)


def _fault_kind(r) -> str:
    assert r.core.state.value == "fault", (r.core.state, dict(r.core.rejected))
    return r.core.fault_reason.split(":")[0]


@pytest.mark.parametrize("mode", [Mode.TELEOPERATION, Mode.COOPERATIVE, Mode.ADAPTIVE_COOPERATIVE])
def test_a_frozen_joint_reading_faults_and_the_stage_stops_within_a_tenth_of_a_millimetre(mode):
    r, outs, p_fault = _run(mode, "encoder-freeze")
    assert _fault_kind(r) == "joints_stale"
    moved = np.linalg.norm(tip(r) - p_fault)
    assert moved < MAX_MOTION_M, moved
    # it was moving when the reading froze (the test is not trivially still)
    k = int(FAULT_AT / r.dt)
    assert np.abs(outs[k - 1].q_dot).max() > 1e-3
    assert not outs[-1].q_dot.any()


def test_the_frozen_encoder_of_the_report_no_longer_runs_away():
    """The reproduction of the issue: the core fed the reading captured at 0.3 s, time stamp and all."""
    for mode in (Mode.TELEOPERATION, Mode.COOPERATIVE):
        r = rig(mode, hand=None if mode.is_teleoperation else constant_push(np.array([0.0, 1.0, 0, 0, 0, 0])))
        leader = ScriptedLeader(line(np.array([0.0, 0.004, 0.0]), 0.8), engage_at=0.0, leader_id="L1")
        frozen, p_fault = None, None
        for k in range(1000):
            w = r.world
            if mode.is_teleoperation:
                s = leader.sample(w.t)
                if s is not None:
                    r.receive(s)
            j = w.read_joints()
            if k == 300:
                frozen, p_fault = j, tip(r)
            out = r.core.step(CycleInput(t=w.t, joints=frozen or j, fbg=w.read_fbg(), handle=w.read_wrench(),
                                         servo=tuple(r._newest.values()), pedal=True))  # fmt: skip
            w.command_joint_velocity(out.q_dot)
            w.advance(r.dt)
        assert r.core.state.value == "fault" and r.core.fault_reason.startswith("joints_stale"), r.core.fault_reason
        assert np.linalg.norm(tip(r) - p_fault) < MAX_MOTION_M


def test_an_encoder_stuck_with_fresh_time_stamps_while_motion_is_commanded_faults():
    """The counts stop changing but the driver keeps stamping them: only the commanded motion tells."""
    for mode in (Mode.TELEOPERATION, Mode.COOPERATIVE):
        r = rig(mode, hand=None if mode.is_teleoperation else constant_push(np.array([0.0, 1.0, 0, 0, 0, 0])))
        leader = ScriptedLeader(line(np.array([0.0, 0.004, 0.0]), 0.8), engage_at=0.0, leader_id="L1")
        stuck, p_fault = None, None
        for k in range(1000):
            w = r.world
            if mode.is_teleoperation and (s := leader.sample(w.t)) is not None:
                r.receive(s)
            j = w.read_joints()
            if k == 300:
                stuck, p_fault = j, tip(r)
            if stuck is not None:
                j = replace(stuck, t=j.t, q_dot=np.zeros(5))  # counts and velocity stuck, time fresh
            out = r.core.step(CycleInput(t=w.t, joints=j, fbg=w.read_fbg(), handle=w.read_wrench(),
                                         servo=tuple(r._newest.values()), pedal=True))  # fmt: skip
            w.command_joint_velocity(out.q_dot)
            w.advance(r.dt)
        assert r.core.state.value == "fault", mode
        assert r.core.fault_reason.split(":")[0] in ("encoder_frozen", "tracking_error"), r.core.fault_reason
        assert np.linalg.norm(tip(r) - p_fault) < MAX_MOTION_M


def test_positions_that_disagree_with_the_readings_velocities_fault():
    r, _, p_fault = _run(Mode.TELEOPERATION, "encoder-jump")
    assert _fault_kind(r) == "velocity_mismatch"
    assert np.linalg.norm(tip(r) - p_fault) < MAX_MOTION_M


@pytest.mark.parametrize("mode", [Mode.TELEOPERATION, Mode.COOPERATIVE])
def test_a_stalled_drive_faults_and_a_runaway_drive_faults_and_is_powered_off(mode):
    r, _, p_fault = _run(mode, "drive-stall")
    assert _fault_kind(r) in ("encoder_frozen", "tracking_error")
    assert np.linalg.norm(tip(r) - p_fault) < MAX_MOTION_M
    r, _, p_fault = _run(mode, "drive-runaway", "sim.fault.joint=1")
    assert _fault_kind(r) == "tracking_error"
    assert np.linalg.norm(tip(r) - p_fault) < MAX_MOTION_M
    assert not r.world.powered


@pytest.mark.parametrize(
    "kind, reason", [("fbg-freeze", "fbg_frozen"), ("fbg-nan", "fbg"), ("fbg-drift", "fbg_mismatch")]
)
def test_fbg_faults_fault_the_adaptive_modes_and_are_only_refused_where_the_fbg_is_not_used(kind, reason):
    r, _, p_fault = _run(Mode.ADAPTIVE_TELEOPERATION, kind)
    assert _fault_kind(r) == reason
    assert np.linalg.norm(tip(r) - p_fault) < MAX_MOTION_M
    r, outs, _ = _run(Mode.TELEOPERATION, kind)
    assert r.core.state.value == "following" and r.core.rejected[reason] > 0
    assert outs[-1].fbg is None  # refused: published as null, not used


def test_an_fbg_reading_that_stops_arriving_faults_the_adaptive_modes():
    r = rig(Mode.ADAPTIVE_COOPERATIVE)
    w = r.world
    for _ in range(50):
        r.cycle(pedal=True)
    old = w.read_fbg()
    for _ in range(100):
        out = r.core.step(CycleInput(t=w.t, joints=w.read_joints(), fbg=old, handle=w.read_wrench(), pedal=True))
        w.advance(r.dt)
    assert out.state.value == "fault" and r.core.fault_reason.startswith("fbg_stale")


@pytest.mark.parametrize("kind, reason", [("handle-freeze", "handle_frozen"), ("handle-saturate", "handle_saturated")])
def test_handle_sensor_faults_fault_the_cooperative_modes_only(kind, reason):
    for mode in (Mode.COOPERATIVE, Mode.ADAPTIVE_COOPERATIVE):
        r, _, p_fault = _run(mode, kind)
        assert _fault_kind(r) == reason
        assert np.linalg.norm(tip(r) - p_fault) < MAX_MOTION_M
    r, outs, _ = _run(Mode.TELEOPERATION, kind)
    assert r.core.state.value == "following" and r.core.rejected[reason] > 0 and outs[-1].handle is None


def test_a_handle_wrench_that_stops_arriving_faults_the_cooperative_modes():
    r = rig(Mode.COOPERATIVE, hand=constant_push(np.array([0.0, 1.0, 0, 0, 0, 0])))
    w = r.world
    for _ in range(50):
        r.cycle(pedal=True)
    old = w.read_wrench()
    for _ in range(100):
        out = r.core.step(CycleInput(t=w.t, joints=w.read_joints(), fbg=w.read_fbg(), handle=old, pedal=True))
        w.command_joint_velocity(out.q_dot)
        w.advance(r.dt)
    assert out.state.value == "fault" and r.core.fault_reason.startswith("handle_stale")


def test_a_reset_clears_the_checks_and_the_follower_runs_again():
    r, _, _ = _run(Mode.TELEOPERATION, "drive-stall", "sim.fault.duration_s=0.2")
    assert r.core.state.value == "fault"
    assert r.core.reset_fault()
    leader = ScriptedLeader(line(np.array([0.0, 0.002, 0.0]), 0.5), engage_at=r.world.t, epoch=99, leader_id="L1")
    r.world.power(True)
    for _ in range(600):
        r.cycle(leader.sample(r.world.t))
    assert r.core.state.value == "following", r.core.fault_reason


def test_an_encoder_jump_across_a_long_gap_between_readings_is_still_seen(health_class):
    """Found by bench faults: a jump that came with a 5+ ms stall of the loop was taken as the new position."""
    from common.errors import SensorFault
    from common.readings import JointReading

    health = _health()
    v = np.array([0.002, 0, 0, 0, 0])
    q = np.zeros(5)
    health.joints(0.0, JointReading(0.0, q, v), np.zeros(5))
    gap = 0.02  # 4 x the resync gap
    health.joints(gap, JointReading(gap, q + v * gap, v), v)  # consistent: taken
    with pytest.raises(SensorFault, match="velocity_mismatch"):
        jumped = q + v * 2 * gap + np.array([5e-4, 0, 0, 0, 0])
        health.joints(2 * gap, JointReading(2 * gap, jumped, v), v)


@pytest.mark.parametrize("late_ms", [10, 19, 40, 90])
def test_a_late_cycle_in_a_reversal_is_not_a_jump_but_a_jump_in_a_late_cycle_is(late_ms, health_class):
    """Found by the emulated demo on a loaded machine (0.103 mm of ``velocity_mismatch``): the
    follower stalled in a reversal, and across the long step between two readings the
    trapezoid of the end velocities is not the motion; nor is one drive-model step the motion
    commanded; nor does the command hold past the drive's own timeout. A reversing stage read
    every cycle, with every fourth cycle ``late_ms`` late (below the resync gap) and no command
    sent meanwhile, must not fault; the same with a 30 um jump (the bound is 20 um) in a late
    cycle must."""
    from common.config import load_config
    from common.errors import InvalidInput, SensorFault
    from common.kinematics import SherModel
    from sim.robot import SimRobot

    config, model = load_config(), SherModel()
    cfg = replace(config.control.readings, resync_gap_ms=150.0, joint_stale_ms=100.0)

    def run(jump_at_cycle: int | None) -> dict | str:
        health = ReadingHealth(cfg, model.limits, config.sim.robot.command_timeout_s)
        robot = SimRobot(model.limits, config.sim.robot, np.zeros(5))
        t, due, cycle, command = 0.0, 0.0, 0, np.zeros(5)
        for _ in range(3000):
            robot.advance(1e-3)  # a late cycle sends nothing: past its timeout the drive ramps to zero
            t += 1e-3
            if t < due:
                continue
            reading = robot.read_joints()
            if cycle == jump_at_cycle:
                reading = replace(reading, q=reading.q + np.array([3e-5, 0, 0, 0, 0]))
            try:
                health.joints(t, reading, command)
            except SensorFault as exc:
                return exc.kind
            except InvalidInput:
                pass
            command = np.array([0.004 if (t // 0.03) % 2 == 0 else -0.004, 0, 0, 0, 0])  # reverses every 30 ms
            robot.command_joint_velocity(command)
            cycle += 1
            due = t + (late_ms if cycle % 4 == 0 else 1) * 1e-3 - 1e-9
        return health.peaks

    peaks = run(None)
    assert isinstance(peaks, dict), peaks
    assert max(peaks.values()) < 0.5, peaks
    assert run(jump_at_cycle=24) == "velocity_mismatch"  # a late one, 4 reversals in


@pytest.mark.parametrize("sensor", ["fbg", "handle"])
@pytest.mark.parametrize("spacing_ms", [1.0, 2.5, 4.0])
def test_a_frozen_sensor_is_found_after_20_ms_of_its_samples_however_late_the_loop_reads_them(
    sensor, spacing_ms, health_class
):
    """Found by ``bench faults``: counted in new samples, a frozen FBG was found after 28-29 cycles
    (bound 27) on a loaded machine, where late cycles see fewer new samples. The bound is on the
    samples' own time: with new samples every 1, 2.5 or 4 ms, the fault comes once their stamps span
    20 ms of an unchanged value, and not before; a sample read twice counts once."""
    from common.errors import SensorFault
    from common.readings import FbgReading, WrenchReading

    health = _health()
    rng = np.random.default_rng(3)
    spacing = spacing_ms * 1e-3

    def reading(t, value):
        if sensor == "fbg":
            return FbgReading(t=t, fs_body=value[:2].copy(), ftip=float(value[2]), depth=float(value[3]))
        return WrenchReading(t=t, wrench_body=value.copy())

    def check(r):
        if sensor == "fbg":
            health.fbg(r.t, r, stale_s=0.02)
        else:
            health.handle(r.t, r)

    t = 0.0
    for _ in range(50):  # noisy samples: never frozen
        t += spacing
        r = reading(t, 1e-3 * rng.standard_normal(6))
        check(r)
        check(r)  # read twice by a fast cycle: not a new sample
    frozen = reading(t, r.wrench_body if sensor == "handle" else np.array([*r.fs_body, r.ftip, r.depth, 0, 0]))
    t_frozen = t
    with pytest.raises(SensorFault, match=f"{sensor}_frozen") as found:
        while True:
            t += spacing
            check(replace(frozen, t=t))
            assert t - t_frozen < 0.02 - 1e-9, "not found once 20 ms of its samples had the same value"
    assert 0.02 - 1e-9 <= t - t_frozen <= 0.02 + spacing, str(found.value)


def test_a_value_repeated_by_a_slow_or_coarse_sensor_is_not_a_freeze_until_it_repeats_five_times(health_class):
    """By stamps alone, two equal samples 25 ms apart (a slow interrogator, or a quantised reading
    that happens to repeat) would be a freeze; five new samples with the first one's value are."""
    from common.errors import SensorFault
    from common.readings import WrenchReading
    from follower.reading_health import MIN_REPEATS

    health = _health()
    value = np.array([0.01, 0.02, 0.03, 0.0, 0.0, 0.0])
    for k in range(MIN_REPEATS):
        health.handle(0.025 * k, WrenchReading(t=0.025 * k, wrench_body=value.copy()))  # 0 .. 4 repeats
    with pytest.raises(SensorFault, match="handle_frozen"):
        health.handle(0.025 * MIN_REPEATS, WrenchReading(t=0.025 * MIN_REPEATS, wrench_body=value.copy()))


@pytest.mark.parametrize("stamp", [0.022, float("nan")])  # 3 ms back: within the stale bounds
def test_an_fbg_or_handle_stamp_that_goes_back_or_is_not_a_number_faults(stamp, health_class):
    """Found by review: an FBG stamp 15 ms back delayed the frozen check by 15 ms, and a NaN stamp
    (past the per-reading checks) turned it off; the joints already fault on such stamps."""
    from common.errors import SensorFault
    from common.readings import FbgReading, WrenchReading

    health = _health()
    health.fbg(0.025, FbgReading(t=0.025, fs_body=np.array([0.01, 0.0]), ftip=0.0, depth=0.01), stale_s=0.02)
    with pytest.raises(SensorFault, match="fbg_stamp"):
        health.fbg(0.025, FbgReading(t=stamp, fs_body=np.array([0.02, 0.0]), ftip=0.0, depth=0.01), stale_s=0.02)
    health.handle(0.025, WrenchReading(t=0.025, wrench_body=np.full(6, 0.01)))
    with pytest.raises(SensorFault, match="handle_stamp"):
        health.handle(0.025, WrenchReading(t=stamp, wrench_body=np.full(6, 0.02)))


def _late_stop(jump_m: float = 0.0) -> dict | str:
    """The emulated lab's bounds (``SHARED_PC_BOUNDS``); a stage at 5 mm/s along x, read every
    millisecond; the follower commands a stop and then stalls 52 ms (SCHED_FIFO throttling), and
    the stop reaches the drive only when the stall ends, so the stage runs on in a straight line
    across the long step where the drive model has it stop within 10 ms. Returns the checks'
    peaks, or the kind of the fault."""
    from common.config import load_config
    from common.errors import SensorFault
    from common.kinematics import SherModel
    from sim.emulators.lab import SHARED_PC_BOUNDS
    from sim.robot import SimRobot

    config, model = load_config(SHARED_PC_BOUNDS), SherModel()
    timeout = config.hardware.galil.watchdog_ms * 1e-3
    health = ReadingHealth(config.control.readings, model.limits, timeout)
    robot = SimRobot(model.limits, replace(config.sim.robot, command_timeout_s=timeout), np.zeros(5))
    run = np.array([0.005, 0, 0, 0, 0])
    command, t = run, 0.0
    robot.command_joint_velocity(run)
    for cycle in range(300):
        stalled = cycle == 100
        for _ in range(52 if stalled else 1):
            robot.advance(1e-3)
            t += 1e-3
        reading = robot.read_joints()
        if stalled:
            reading = replace(reading, q=reading.q + np.array([jump_m, 0, 0, 0, 0]))
            robot.command_joint_velocity(np.zeros(5))  # the stop sent before the stall arrives now
        try:
            health.joints(t, reading, command)
        except SensorFault as exc:
            return exc.kind
        command = run if cycle < 99 else np.zeros(5)
        if cycle < 99:
            robot.command_joint_velocity(command)
    return health.peaks


def test_a_stop_that_reached_the_drive_only_after_a_stall_is_not_a_jump(health_class):
    """Found by CI on the emulated demo (0.110 mm of ``velocity_mismatch`` against 0.100 mm):
    across a 52 ms step the drive model's curve (-97 um against the trapezoid) was taken from
    a stage that did not follow the model. The model's curve is used only where the model
    agrees with the reading's velocities at both ends; elsewhere the positions are held to
    what any motion within the acceleration limit can do. The stage then runs on for 20 ms
    with nothing commanded: a deceleration from its measured speed, not a drift at rest."""
    peaks = _late_stop()
    assert isinstance(peaks, dict), peaks
    assert peaks["velocity_mismatch"] < 0.2 and peaks["drift_at_rest"] < 0.2, peaks


def test_a_jump_across_a_stall_the_drive_model_did_not_foresee_is_still_seen(health_class):
    """The acceleration limit bounds a 52 ms step to within 0.35 mm of its trapezoid: a 1 mm
    jump there is seen."""
    assert _late_stop(jump_m=1e-3) == "velocity_mismatch"


# Found by an adversarial review of the two tests above's first fix (the acceleration envelope wherever the model's
# end velocities disagreed with the reading's, and the rest re-anchored while a joint stopped): each of these passed
# unnoticed on it. The default configuration, 1 ms cycles, the simulated drive.


def _default_health_and_robot():
    from common.config import load_config
    from common.kinematics import SherModel
    from sim.robot import SimRobot

    config, model = load_config(), SherModel()
    health = ReadingHealth(config.control.readings, model.limits, config.sim.robot.command_timeout_s)
    return health, SimRobot(model.limits, config.sim.robot, np.zeros(5))


def test_a_jump_in_a_late_step_under_velocities_a_little_off_the_model_is_still_seen(health_class):
    """A 45 um jump across a 19 ms late step of a stage at 2 mm/s, the two readings around it
    reporting 0.95 mm/s too much (under velocity_error's 1 mm/s): faults (38 um passes, as before)."""
    from common.errors import SensorFault

    def run(jump: float) -> str | None:
        health, robot = _default_health_and_robot()
        command, t = np.array([0.002, 0, 0, 0, 0]), 0.0
        robot.command_joint_velocity(command)
        sent = np.zeros(5)
        for k in range(400):
            for _ in range(19 if k == 200 else 1):
                robot.advance(1e-3)
                t += 1e-3
            r = robot.read_joints()
            q = r.q + np.array([jump if k >= 200 else 0.0, 0, 0, 0, 0])
            q_dot = r.q_dot + np.array([0.95e-3 if k in (199, 200) else 0.0, 0, 0, 0, 0])
            try:
                health.joints(t, replace(r, q=q, q_dot=q_dot), sent)
            except SensorFault as exc:
                return exc.kind
            sent = command
            robot.command_joint_velocity(command)
        return None

    assert run(38e-6) is None
    assert run(45e-6) == "velocity_mismatch"


def test_motion_hidden_as_a_stop_at_rest_start_is_bounded_by_the_braking_distance(health_class):
    """The drive model stops; the readings then claim a 4 ms burst at 8.75 mm/s (one cycle short of
    velocity_error) carrying 35 um of motion: drift_at_rest (its bound 20 um, plus at most the
    braking distance from 1 mm/s, 10 um)."""
    from common.errors import SensorFault

    def run(offset: float) -> str | None:
        health, robot = _default_health_and_robot()
        run_v, t, sent, hidden, rest_at = np.array([0.005, 0, 0, 0, 0]), 0.0, np.zeros(5), 0.0, None
        robot.command_joint_velocity(run_v)
        for k in range(700):
            robot.advance(1e-3)
            t += 1e-3
            r = robot.read_joints()
            q_dot = r.q_dot.copy()
            if rest_at is not None and rest_at < k <= rest_at + 4:
                hidden += offset / 4
                q_dot[0] += offset / 4e-3
            if rest_at is not None and k == rest_at:
                q_dot[0] += 1e-3  # the rest starts with the stage claimed at 1 mm/s: the most braking allowed
            try:
                health.joints(t, replace(r, q=r.q + np.array([hidden, 0, 0, 0, 0]), q_dot=q_dot), sent)
            except SensorFault as exc:
                return exc.kind
            if rest_at is None and health._q_rest is not None:
                rest_at = k + 1  # (the lie starts at the next reading)
            sent = run_v if k < 200 else np.zeros(5)
            robot.command_joint_velocity(sent)
        return None

    assert run(0.0) is None
    assert run(35e-6) == "drift_at_rest"


def test_a_creep_at_rest_across_repeated_stalls_of_the_loop_faults(health_class):
    """Idle, the drive creeping at 0.9 mm/s with an honest encoder, the loop stalling 25 ms every
    40 cycles (each stall past the resync gap): the checks used to restart at each gap and the
    stage crept 5.5 mm in 4 s unnoticed; at rest the gap now keeps where the joints came to rest."""
    from common.errors import SensorFault

    health, robot = _default_health_and_robot()
    t, crept = 0.0, 0.0
    for k in range(4000):
        for _ in range(25 if k >= 205 and (k - 205) % 40 == 0 else 1):
            robot.advance(1e-3)
            t += 1e-3
            if k > 200:
                crept += 0.9e-6
        r = robot.read_joints()
        creep = np.array([crept, 0, 0, 0, 0])
        try:
            health.joints(t, replace(r, q=r.q + creep, q_dot=r.q_dot + (creep > 0) * 0.9e-3), np.zeros(5))
        except SensorFault as exc:
            assert exc.kind == "drift_at_rest" and crept < 30e-6, (exc.kind, crept)
            return
    raise AssertionError(f"no fault after {1e3 * crept:.1f} mm of creep")
