"""HYPERION frames stamped with the instrument's time plus the smallest arrival offset
(``_measured_at``), attacked by a second review: a stream behind was absorbed as drift after
(lag - stale) / 2e-4 s, one frame with a wrong instrument time wedged the stream, and frames
sharing a stamp were read as the first of them.

The stream thread's bookkeeping per frame is replayed without sockets: for each frame the fake
clock is set to its arrival and ``_newest`` is set as ``_receive`` sets it; the follower's checks
(``sync``, ``reset_fault``) then run at that arrival (a cycle right when the frame came: the
freshest the reading can look). Simulated hours take seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.config import load_config
from common.fbg_model import example_calibration
from follower.backends.hyperion import CLOCK_DRIFT, HyperionFbg

STALE = 0.020  # hardware.hyperion.stale_ms default
LATENCY = 0.001  # the instrument's frame to our arrival, normally


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Replay:
    def __init__(self) -> None:
        self.clock = FakeClock()
        cfg = load_config().hardware.hyperion
        assert cfg.stale_ms * 1e-3 == STALE
        self.fbg = HyperionFbg(cfg, calibration=example_calibration(), clock=self.clock)
        self.stamps: list[tuple[float, float]] = []  # (arrival, stamp)
        self.faulted_at: float | None = None

    def frame(self, arrival: float, t_instrument: float) -> float:
        arrival = max(arrival, self.clock.t)  # one TCP stream read in order: arrivals never go back
        self.clock.t = arrival
        stamp = self.fbg._measured_at(arrival, t_instrument)
        self.fbg._newest = (stamp, np.zeros(9))
        self.fbg.frames += 1
        self.stamps.append((arrival, stamp))
        self.fbg.sync(arrival)
        if self.faulted_at is None and self.fbg.fault() is not None:
            self.faulted_at = arrival
        return stamp

    def stream(self, t0: float, seconds: float, period: float, inst=lambda t: t, latency=lambda t: LATENCY):
        """Frames measured every ``period`` from host time t0, stamped by the instrument ``inst(t)``."""
        t = t0
        for _ in range(round(seconds / period)):
            t += period
            self.frame(t + latency(t), inst(t))
        return t

    def reset_taken(self) -> bool:
        return self.fbg.reset_fault() is None

    def monotone_and_not_after_arrival(self) -> bool:
        s = np.array(self.stamps)
        return bool((np.diff(s[:, 1]) >= 0).all() and (s[:, 1] <= s[:, 0]).all())


def first_reset_taken(r: Replay, t0: float, seconds: float, period: float, inst, check_every: float) -> float | None:
    t = t0
    while t < t0 + seconds:
        t = r.stream(t, check_every, period, inst)
        if r.reset_taken():
            return t - t0
    return None


@pytest.mark.parametrize("ppm", [-100, 100])
def test_an_instrument_clock_off_by_100_ppm_for_2_hours_gives_no_false_stale(ppm):
    r = Replay()
    r.stream(0.0, 7200.0, 0.05, inst=lambda t: 5000.0 + t * (1 + ppm * 1e-6))  # frames every 50 ms here
    assert r.faulted_at is None, f"a false stale fault at {r.faulted_at:.0f} s"
    assert r.monotone_and_not_after_arrival()


def test_an_instrument_clock_step_forward_is_absorbed():
    r = Replay()
    t = r.stream(0.0, 1.0, 0.001, inst=lambda t: 5000.0 + t)
    r.stream(t, 1.0, 0.001, inst=lambda t: 5000.0 + t + 3600.0)  # +1 h (an NTP/PTP step)
    assert r.faulted_at is None and r.monotone_and_not_after_arrival()


@pytest.mark.parametrize("step_s", [0.1, 1.0])
def test_after_an_instrument_clock_step_back_the_fbg_stays_stale(step_s):
    """Not told from a stream that runs behind: the frames look ``step_s`` old, so the reading
    stays stale and the reset is refused (a false fault, on the safe side: docs/hardware.md says
    to restart the follower)."""
    r = Replay()
    t = r.stream(0.0, 1.0, 0.001, inst=lambda t: 5000.0 + t)
    stepped = lambda t: 5000.0 + t - step_s  # noqa: E731
    t = r.stream(t, 0.05, 0.001, stepped)
    assert r.fbg.fault() is not None
    t = r.stream(t, 60.0, 0.01, stepped)
    assert not r.reset_taken() and r.monotone_and_not_after_arrival()


@pytest.mark.parametrize("outlier_s", [0.025, 1000.0])
def test_one_frame_with_a_wrong_instrument_time_does_not_wedge_the_stream(outlier_s):
    """One frame stamped ``outlier_s`` late by the instrument (a timestamp glitch, a corrupt seconds
    field): the floor drops by that much at once and every later good frame is then stamped in the
    past (held at that frame's stamp): stale, until the floor climbs back at 2e-4 s/s."""
    r = Replay()
    t = r.stream(0.0, 1.0, 0.001, inst=lambda t: 5000.0 + t)
    r.frame(t + 0.001 + LATENCY, 5000.0 + t + 0.001 + outlier_s)
    t += 0.001
    taken = first_reset_taken(r, t, 120.0, 0.01, lambda t: 5000.0 + t, check_every=1.0)
    assert taken is not None and taken <= 2.0, (
        f"one frame {outlier_s} s off: the reset refused for {'ever' if taken is None else f'{taken:.0f} s'} "
        "of good frames 1 ms old"
    )


@pytest.mark.parametrize("lag_s", [0.030, 0.300])
def test_a_stream_running_behind_keeps_its_age_while_it_runs_behind(lag_s):
    """After a stall the stream runs ``lag_s`` behind for good (the backlog carried at the instrument's
    rate): stale and refused at first. But the floor climbs by 2e-4 s/s whatever the cause, so after
    (lag - stale) / 2e-4 the lag reads as clock drift and the reset is taken on frames ``lag_s`` old."""
    r = Replay()
    t = r.stream(0.0, 1.0, 0.001, inst=lambda t: 5000.0 + t)
    behind = lambda t: LATENCY + lag_s  # noqa: E731
    t = r.stream(t, 0.1, 0.001, inst=lambda t: 5000.0 + t, latency=behind)
    assert r.fbg.fault() is not None and not r.reset_taken()
    horizon = 2 * lag_s / CLOCK_DRIFT
    taken = None
    while t < 1.1 + horizon:
        t = r.stream(t, 5.0, 0.01, inst=lambda t: 5000.0 + t, latency=behind)
        if r.reset_taken():
            taken = t - 1.1
            break
    assert taken is None, (
        f"the reset was taken {taken:.0f} s into a stream that still runs {1e3 * lag_s:.0f} ms behind "
        f"(stale_ms {1e3 * STALE:g}); newest frame's shown age {1e3 * (r.clock.t - r.fbg._newest[0]):.1f} ms"
    )


def test_a_burst_at_connect_then_live_frames():
    """The first 50 frames arrive together (a backlog at connect), then the live stream: stamps never go
    back nor exceed the arrival; the burst's frames share one stamp (the reading of the first is then
    served for all of them: read_fbg caches by stamp)."""
    r = Replay()
    for k in range(50):
        r.frame(0.051, 5000.0 + 0.001 * k)
    r.stream(0.050, 1.0, 0.001, inst=lambda t: 5000.0 + t)
    assert r.monotone_and_not_after_arrival()
    assert len({s for a, s in r.stamps[:50]}) == 1  # one stamp for the whole burst
    assert r.reset_taken() and r.fbg.fault() is None


def test_jitter_that_drops_the_floor_by_more_than_a_frame_period():
    """Latency 5 ms, one frame in 1000 delivered in 0.1 ms: the floor drops by 4.9 ms; ages read
    about 5 ms older (not stale at 20 ms); with 18 ms typical latency the same jitter would fault."""
    r = Replay()
    rng = np.random.default_rng(1)
    fast = set(rng.choice(20000, 20, replace=False).tolist())
    k = [0]

    def latency(t):
        k[0] += 1
        return 0.0001 if k[0] in fast else 0.005 + rng.uniform(0, 0.002)

    r.stream(0.0, 20.0, 0.001, inst=lambda t: 5000.0 + t, latency=latency)
    assert r.faulted_at is None and r.monotone_and_not_after_arrival()


def test_frames_sharing_a_stamp_are_each_read():
    """The first frames after connect, in a burst, get one stamp (each clamped to the arrival: no
    floor learnt yet); read_fbg caches its forces by stamp, so it serves the first frame's forces
    while the newest frame's wavelengths differ."""
    from common.fbg_model import FbgForceModel

    r = Replay()
    cal = example_calibration()
    a = FbgForceModel.inverse(cal, [0.0, 0.0], [0.0, 0.0], 0.01)
    b = FbgForceModel.inverse(cal, [0.2, 0.0], [0.0, 0.0], 0.01)
    arrival = r.clock.t = 0.050  # two frames together, the first ones
    r.fbg._newest = (r.fbg._measured_at(arrival, 5000.001), a)
    first = r.fbg.read_fbg()
    r.fbg._newest = (r.fbg._measured_at(arrival, 5000.002), b)
    second = r.fbg.read_fbg()
    assert first.t == second.t  # one stamp
    assert second.fs_body[0] == pytest.approx(0.2, abs=1e-6), f"the newest frame's 0.2 N read as {second.fs_body[0]}"
