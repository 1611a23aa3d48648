"""The periodic loop's bounded deadline shift and the phase lock the follower runs with it.

The lock is simulated on a virtual clock: a leader sending at the same rate from a chance
phase, with a random network delay, and the follower's deadlines computed by the loop's own
arithmetic (``next_deadline``), so no test here depends on this machine's timing.
"""

from __future__ import annotations

import logging
import math
import re

import numpy as np
import pytest

from common.clock import PeriodicLoop, PhaseLock
from common.config import load_config
from common.kinematics import SherModel
from common.modes import Mode
from follower.core import FollowerCore
from follower.node import FollowerNode
from sim.live import LiveSimBackend
from sim.scripted import ScriptedLeader
from tests.helpers import RecordingLink

P = 1e-3


def simulate(phase_s, seed, cycles=600, leader_period=P, lead=0.25e-3, delay=(0.12e-3, 0.30e-3), lock=True):
    """Follower cycle starts, the age of the sample each cycle took (None: no new one), and the
    deadlines, for a leader whose samples leave at ``phase_s + k * leader_period``."""
    rng = np.random.default_rng(seed)
    sends = phase_s + leader_period * np.arange(cycles + 50)
    arrivals = np.sort(sends + rng.uniform(*delay, sends.size))
    loop, phase_lock = PeriodicLoop(1.0 / P), PhaseLock(P, lead)
    t, taken, starts, ages = 0.0, -1, [], []
    for _ in range(cycles):
        starts.append(t)
        newest = int(np.searchsorted(arrivals, t, side="right")) - 1
        if newest > taken and newest >= 0:
            taken = newest
            ages.append(t - arrivals[newest])
            if lock:
                loop.shift_next(phase_lock.correction(t, arrivals[newest]))
        else:
            ages.append(None)
        t = loop.next_deadline(t)
    return np.array(starts), ages, loop


@pytest.mark.parametrize("phase_frac", np.linspace(0.0, 0.95, 20))
def test_from_any_phase_the_lock_brings_samples_lead_before_each_cycle(phase_frac):
    starts, ages, _ = simulate(phase_frac * P, seed=int(phase_frac * 100))
    settled = ages[300:]
    assert all(a is not None for a in settled), "a locked cycle went without a new sample"
    settled = np.array(settled)
    # the delay jitters by 0.18 ms; the lock holds the median age at the lead
    assert abs(np.median(settled) - 0.25e-3) < 0.05e-3
    assert settled.max() < 0.5e-3


def test_without_the_lock_a_phase_near_the_cycle_start_gives_empty_and_stale_cycles():
    # the counter-example the lock exists for: arrivals straddling the cycle starts
    _, ages, _ = simulate(-0.21e-3, seed=3, lock=False)
    assert sum(a is None for a in ages[300:]) > 10
    _, locked, _ = simulate(-0.21e-3, seed=3)
    assert sum(a is None for a in locked[300:]) == 0


@pytest.mark.parametrize("leader_period", [P, P * 1.0005, P / 0.9, P * 0.5])
def test_every_period_stays_within_the_bound_whatever_the_leader_does(leader_period):
    starts, _, loop = simulate(0.4e-3, seed=1, cycles=2000, leader_period=leader_period)
    intervals = np.diff(starts)
    assert loop.max_shift == pytest.approx(0.02 * P)
    assert intervals.min() >= P - loop.max_shift - 1e-12
    assert intervals.max() <= P + loop.max_shift + 1e-12


def test_locked_to_a_leader_at_the_same_rate_the_average_period_is_unchanged():
    starts, _, _ = simulate(0.7e-3, seed=2, cycles=3000)
    assert np.mean(np.diff(starts[1000:])) == pytest.approx(P, rel=1e-4)


def test_a_clock_500_ppm_slow_is_tracked():
    starts, ages, _ = simulate(0.1e-3, seed=4, cycles=3000, leader_period=P * 1.0005)
    assert np.mean(np.diff(starts[1000:])) == pytest.approx(P * 1.0005, rel=1e-4)
    assert all(a is not None for a in ages[1000:])


def test_a_sample_that_just_missed_a_cycle_start_delays_the_loop():
    lock = PhaseLock(P, 0.25e-3)
    assert lock.correction(10.0, 10.0 - 0.99e-3) > 0  # age near a period: it came just after the last start
    assert lock.correction(10.0, 10.0 - 0.60e-3) < 0  # came too early: start earlier
    assert lock.correction(10.0, 10.0 - 0.25e-3) == pytest.approx(0.0)


def test_shift_next_is_clamped_applies_once_and_ignores_nonsense():
    loop = PeriodicLoop(1000.0)
    assert loop.shift_next(1.0) == pytest.approx(0.02e-3)
    assert loop.next_deadline(5.0) == pytest.approx(5.0 + 1.02e-3)
    assert loop.next_deadline(5.0) == pytest.approx(5.001)  # once only
    assert loop.shift_next(-1.0) == pytest.approx(-0.02e-3)
    for bad in (math.nan, math.inf, -math.inf):
        assert loop.shift_next(bad) == 0.0
    assert loop.next_deadline(5.0) == pytest.approx(5.001)


@pytest.mark.parametrize("lead, gain", [(0.0, 0.5), (P, 0.5), (-1e-4, 0.5), (2.5e-4, 0.0), (2.5e-4, 1.5)])
def test_a_phase_lock_outside_its_range_is_refused(lead, gain):
    with pytest.raises(ValueError):
        PhaseLock(P, lead, gain)


def _drive_node(
    release_at: float, cycles: int = 400, phase_s: float = 0.63e-3, delay_s: float = 0.15e-3, every=P, jitter_s=0.0
):
    """A follower node on the simulated robot, cycled at the deadlines its own loop computes, with
    a leader at the same rate whose samples arrive ``delay_s`` after they leave."""
    config = load_config(["control.phase_lock_lead_ms=0.4"])
    model = SherModel()
    t0 = 100.0
    node = FollowerNode(FollowerCore(model, config, Mode("teleoperation")), LiveSimBackend(config.sim, model, t0), 1e3)
    link = RecordingLink()
    node.attach(link)
    leader = ScriptedLeader(lambda tau: np.zeros(3), engage_at=t0, release_at=release_at)
    rng = np.random.default_rng(5)
    t, send, starts = t0, t0 + phase_s, []
    arrival = send + delay_s + rng.uniform(0, jitter_s)
    for _ in range(cycles):
        while arrival <= t:
            sample = leader.sample(send)
            link.held = ((sample, None), int(round(arrival * 1e9)))
            send += every
            arrival = max(arrival, send + delay_s + rng.uniform(0, jitter_s))  # in order, like one TCP link
        starts.append(t)
        node.cycle(t)
        t = node.loop.next_deadline(t)
    return node, np.array(starts)


def test_the_follower_node_locks_its_cycles_to_the_engaged_leader():
    node, _ = _drive_node(release_at=math.inf)
    assert node.core.leader == "scripted"
    loop = node.status()["loop"]
    assert loop["phase_lock_lead_us"] == pytest.approx(400.0)
    assert abs(loop["leader_sample_age_us_p50"] - 400.0) < 20.0
    assert loop["fresh_sample_pct"] > 90.0


def test_the_follower_node_locks_out_of_a_phase_where_samples_straddle_its_cycle_starts():
    # arrivals 0.85 ms + 0.15 ms (+ up to 0.1 ms jitter) after the sends: right at the cycle starts
    node, _ = _drive_node(release_at=math.inf, phase_s=0.85e-3, jitter_s=0.1e-3, cycles=600)
    ages = list(node._sample_age_us.ordered())[-200:]
    assert abs(np.median(ages) - 400.0) < 60.0
    assert node._fresh.values().mean() > 0.9


def test_the_follower_node_does_not_lock_to_a_leader_sending_faster_than_it_runs():
    node, starts = _drive_node(release_at=math.inf, every=P / 2)
    assert node.core.leader == "scripted"
    assert np.allclose(np.diff(starts), P, rtol=0, atol=1e-12)


def test_the_follower_node_does_not_lock_to_a_leader_that_is_not_engaged():
    node, starts = _drive_node(release_at=0.0)
    assert node.core.leader is None
    assert np.allclose(np.diff(starts), P, rtol=0, atol=1e-12)


def test_a_virtual_clock_moves_only_by_its_sleeps_and_never_back():
    from common.clock import VirtualClock

    clock = VirtualClock(5.0)
    assert clock.now() == 5.0 and clock.now_ns() == 5_000_000_000 and not clock.real
    clock.sleep_until(5.25)
    clock.sleep_until(4.0)  # a time that has passed: at once, and no step back
    assert clock.now_ns() == 5_250_000_000


def test_the_scheduler_runs_each_loop_at_its_deadlines_in_time_order():
    from common.clock import LoopScheduler, PeriodicLoop, VirtualClock

    clock, ran = VirtualClock(), []
    fast, slow = PeriodicLoop(1000.0), PeriodicLoop(250.0)
    loops = LoopScheduler([(fast, lambda t: ran.append(("fast", round(t * 1e6)))),
                           (slow, lambda t: ran.append(("slow", round(t * 1e6))) or "s")], clock)  # fmt: skip
    loops.run_until(0.0045)
    assert [t for _, t in ran] == sorted(t for _, t in ran)  # in time order, the fast loop first on a tie
    assert ran[:3] == [("fast", 0), ("slow", 0), ("fast", 1000)]
    assert fast.cycles == 5 and slow.cycles == 2 and fast.misses == slow.misses == 0
    assert loops.run_cycle_of(1) == "s" and ran[-1] == ("slow", 8000) and clock.now() == 0.008
    fast.shift_next(-1e-5)  # asked for before a cycle's end (the phase lock), it moves the deadline after it
    loops.run_cycle_of(0)
    loops.run_cycle_of(0)
    assert ran[-2:] == [("fast", 9000), ("fast", 9990)]


def test_run_loops_called_again_goes_on_where_it_stopped():
    """A thousand 1 ms runs are one 1 s run: no loop runs twice at a seam, the clock advances."""
    from common.clock import PeriodicLoop, VirtualClock, run_loops

    def run(pieces: int) -> list[tuple[str, int]]:
        clock, ran = VirtualClock(), []
        a, b = PeriodicLoop(1000.0), PeriodicLoop(400.0)
        loops = [(a, lambda t: ran.append(("a", round(t * 1e6)))), (b, lambda t: ran.append(("b", round(t * 1e6))))]
        for _ in range(pieces):
            run_loops(loops, clock, 1.0 / pieces)
        return ran

    whole, pieces = run(1), run(1000)
    assert pieces == whole
    for name, period_us in (("a", 1000), ("b", 2500)):  # each loop a period apart all along
        times = [t for n, t in whole if n == name]
        assert set(np.diff(times)) == {period_us} and times[-1] >= 1_000_000 - period_us - 1, name


def test_a_loop_on_a_virtual_clock_runs_its_duration_at_once():
    from common.clock import PeriodicLoop, VirtualClock

    clock, loop = VirtualClock(), PeriodicLoop(1000.0)
    seen = []
    loop.run(seen.append, duration_s=2.0, clock=clock)
    assert 1999 <= loop.cycles <= 2001 and loop.misses == 0 and seen[1] - seen[0] == pytest.approx(1e-3)


def test_a_node_loop_that_misses_over_5_percent_says_so_at_most_once_a_minute(caplog):
    """Every 8th cycle takes 2.5 periods (12.5 % of the cycles miss): one warning after the first
    10 s window, none in the next 50 s, one again at 70 s; a loop that keeps up says nothing."""
    from common.clock import PeriodicLoop, VirtualClock

    def run(slow_every: int, seconds: float) -> PeriodicLoop:
        clock = VirtualClock()
        loop = PeriodicLoop(100.0, name="follower", rate_key="control.rate_hz")

        def cycle(now):
            if slow_every and loop.cycles % slow_every == 0:
                clock.sleep_until(now + 2.5 * loop.period)  # a long computation

        loop.run(cycle, duration_s=seconds, clock=clock)
        return loop

    with caplog.at_level(logging.WARNING, logger="sher.loop"):
        loop = run(8, 65.0)
    warnings = [r.getMessage() for r in caplog.records if r.name == "sher.loop"]
    assert 0.1 < loop.misses / loop.cycles < 0.15
    assert len(warnings) == 1
    assert re.search(r"the follower's 100 Hz loop missed 1[23] % of its deadlines over the last 10 s", warnings[0])
    assert "--set control.rate_hz=" in warnings[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sher.loop"):
        run(8, 75.0)
    assert len([r for r in caplog.records if r.name == "sher.loop"]) == 2
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sher.loop"):
        quiet = run(0, 30.0)
    assert quiet.misses == 0 and not [r for r in caplog.records if r.name == "sher.loop"]
