"""Galil data records are stamped with the controller's sample time, not their arrival time."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import InvalidInput, SensorFault
from common.readings import JointReading
from follower.backends.galil_protocol import RecordClock
from follower.reading_health import ReadingHealth

SAMPLE_S = 1e-3  # TM 1024: 1 ms per sample
RECORD = 2  # DR 2: a record every 2 samples


def _arrivals(n: int, seed: int, delay_max_s: float, base_delay_s: float = 1e-4):
    """Device times of ``n`` records and their arrival times: each waits up to ``delay_max_s``
    for the receiving thread, in order (a record cannot overtake one still waiting)."""
    rng = np.random.default_rng(seed)
    device = np.arange(n) * RECORD * SAMPLE_S
    delays = base_delay_s + rng.uniform(0.0, delay_max_s, n) * (rng.random(n) < 0.05)
    arrival = np.maximum.accumulate(device + delays)
    return device, arrival


def test_a_late_record_keeps_its_sample_time():
    clock = RecordClock(SAMPLE_S)
    device, arrival = _arrivals(5000, seed=1, delay_max_s=0.04)
    host_offset = 1234.5  # the host's clock reads this much more than the device's
    stamps = np.array([clock.take(int(i * RECORD) % RecordClock.WRAP, host_offset + a)[0]
                       for i, a in enumerate(arrival)])  # fmt: skip
    true = host_offset + device
    assert (stamps <= host_offset + arrival + 1e-12).all()  # never after the arrival
    settled = slice(100, None)  # once a record with the least delay has been seen
    assert np.abs(stamps - true)[settled].max() < 2e-4  # the jitter of up to 40 ms is gone
    assert np.abs((host_offset + arrival) - true)[settled].max() > 0.03  # (the arrival times were that far off)


def test_the_sample_number_wraps_and_long_gaps_map_through_the_host_clock():
    clock = RecordClock(SAMPLE_S)
    t0, _ = clock.take(65530, 10.0)
    t1, step = clock.take(2, 10.0 + 8 * SAMPLE_S)  # wrapped: 8 samples later
    assert step == 8 and t1 - t0 == pytest.approx(8 * SAMPLE_S)
    # 100 s without a record (more than one wrap of 65.5 s), then the stream resumes
    samples = 2 + round(100.0 / SAMPLE_S)
    t2, step = clock.take(samples % RecordClock.WRAP, 10.0 + 8 * SAMPLE_S + 100.0)
    assert step == samples - 2 and t2 - t1 == pytest.approx(100.0, abs=1e-6)


def test_duplicates_and_overtaken_records_are_refused():
    clock = RecordClock(SAMPLE_S)
    assert clock.take(100, 1.0) is not None
    assert clock.take(102, 1.002) is not None
    assert clock.take(102, 1.003) is None  # the same record again
    assert clock.take(100, 1.004) is None  # an older record, overtaken on the way
    stamp, step = clock.take(104, 1.004)
    assert step == 2 and stamp == pytest.approx(1.004)


def test_the_offset_follows_a_device_crystal_that_runs_slow():
    clock = RecordClock(SAMPLE_S)
    ppm = 100e-6  # the device counts 100 ppm slow: its samples are longer in host time
    errors = []
    for i in range(0, 60000, RECORD):  # one minute
        true = i * SAMPLE_S * (1.0 + ppm)
        stamp, _ = clock.take(i % RecordClock.WRAP, true + 1e-4)
        errors.append(stamp - true)
    assert max(abs(e) for e in errors) < 1e-3


def _drive_readings(stamp_with_clock: bool, seed: int):
    """A joint moving at 4 mm/s read through a jittery receiver: (cycle time, reading) per 1 ms cycle."""
    device, arrival = _arrivals(1500, seed, delay_max_s=0.04)
    clock = RecordClock(SAMPLE_S)
    v = 0.004
    newest, k = None, 0
    for cycle in range(int(device[-1] / 1e-3)):
        t = cycle * 1e-3
        while k < len(arrival) and arrival[k] <= t:
            stamp, _ = clock.take(int(k * RECORD) % RecordClock.WRAP, arrival[k])
            q = np.array([v * device[k], 0.0, 0.0, 0.0, 0.0])
            newest = JointReading(t=stamp if stamp_with_clock else arrival[k], q=q,
                                  q_dot=np.array([v, 0.0, 0.0, 0.0, 0.0]))  # fmt: skip
            k += 1
        if newest is not None:
            yield t, newest


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_jittered_arrivals_no_longer_look_like_a_position_velocity_mismatch(config, model, seed):
    """The emulated demo's velocity_mismatch fault: the same stream stamped at arrival faults,
    stamped with the sample time it does not."""

    def run(stamp_with_clock: bool) -> str | None:
        health = ReadingHealth(config.control.readings, model.limits, config.sim.robot.command_timeout_s)
        command = np.array([0.004, 0.0, 0.0, 0.0, 0.0])
        for t, reading in _drive_readings(stamp_with_clock, seed):
            try:
                health.joints(t, reading, command)
            except SensorFault as exc:
                return exc.kind
            except InvalidInput as exc:  # a stale reading: that cycle commands zero
                assert exc.kind == "joints_stale", exc
        return None

    assert run(stamp_with_clock=False) == "velocity_mismatch"
    assert run(stamp_with_clock=True) is None


def test_records_buffered_through_a_long_stall_keep_their_age_and_the_live_ones_are_taken():
    """The receiver stalls 33 s (more than half a wrap at TM 1000); the kernel kept the oldest
    records. They used to be unwrapped by the host's time between arrivals: stamped as fresh,
    and every live record after them refused."""
    clock = RecordClock(SAMPLE_S)
    t = 0.0
    for i in range(0, 1000, RECORD):  # 1 s of normal records
        t = i * SAMPLE_S + 1e-4
        clock.take(i % RecordClock.WRAP, t)
    stall_end = 1.0 + 33.0
    buffered = range(1000, 1000 + 200 * RECORD, RECORD)  # the oldest 200 records, waiting since before the stall
    for k, i in enumerate(buffered):
        stamp, _ = clock.take(i % RecordClock.WRAP, stall_end + k * 1e-5)
        assert stall_end - stamp > 32.5  # they are 33 s old, and look it
    live = range(round(stall_end / SAMPLE_S), round(stall_end / SAMPLE_S) + 2000, RECORD)
    taken = [clock.take(i % RecordClock.WRAP, i * SAMPLE_S + 1e-4) for i in live]
    assert all(x is not None for x in taken)
    assert max(abs(stamp - i * SAMPLE_S) for (stamp, _), i in zip(taken, live)) < 0.01


def test_a_fast_controller_late_record_is_not_taken_for_fresh():
    """TM 62 (half a wrap is 2 s): a record 2.5 s late was stamped as just taken."""
    sample_s = 62 / 1024 * 1e-3
    clock = RecordClock(sample_s)
    for i in range(0, 2000, 2):
        clock.take(i, i * sample_s + 1e-4)
    late = 2000  # taken just after the last one, delivered 2.5 s later
    t_arrival = late * sample_s + 2.5
    stamp, _ = clock.take(late, t_arrival)
    assert t_arrival - stamp > 2.4
