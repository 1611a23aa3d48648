"""The clocks and the periodic loop both nodes run (and the benchmarks' bare baseline runs too).

A ``Clock`` says the time and sleeps until a time: ``MONOTONIC`` is the host's
(``time.monotonic``, ``time.sleep``), a ``VirtualClock`` is moved on by its sleeps, at once
(the study, the tests: the same node code on simulated time). ``LoopScheduler`` runs several
loops on one clock, each cycle at its deadline in time order (both nodes in one process).

Deadlines on the monotonic clock: ``cycle(now)`` is called once per period; the loop sleeps
until the next deadline. A cycle starting more than one period after its deadline is a
deadline miss; after one, the loop resynchronises instead of running late cycles back to
back. ``slack(seconds_left)`` is called after each cycle (the follower collects garbage
there). A cycle may ask for the next deadline to move by a few microseconds
(``shift_next``, bounded to ``max_shift_fraction`` of a period): ``PhaseLock`` uses that to
keep the loop in step with a stream that arrives at the same rate.
"""

from __future__ import annotations

import heapq
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Protocol

log = logging.getLogger("sher.loop")

REALTIME_PRIORITY = 20  # default SCHED_FIFO priority of the nodes (below the kernel's IRQ threads at 50)


class Clock(Protocol):
    real: bool  # the host's time: a stall of the process is a stall of the clock's time too

    def now(self) -> float:
        """Seconds, monotonic."""
        ...

    def now_ns(self) -> int:
        """The same, in integer nanoseconds (stamps on the wire)."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return at ``t`` (s) or later; at once if it has passed."""
        ...

    def perf_counter(self) -> float:
        """For timing code (s): the host's high-resolution counter; on a virtual clock its own time,
        which stands still while code runs (every computation takes 0, so a run stays reproducible)."""
        ...


class MonotonicClock:
    """The host's CLOCK_MONOTONIC: ``time.monotonic``, ``time.sleep``."""

    real = True

    def now(self) -> float:
        return time.monotonic()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def perf_counter(self) -> float:
        return time.perf_counter()


MONOTONIC = MonotonicClock()


class VirtualClock:
    """Simulated time, in integer nanoseconds: it stands still while code runs and a sleep moves
    it on to the time slept until, at once. It never goes back."""

    real = False

    def __init__(self, t0_s: float = 0.0) -> None:
        self._ns = round(t0_s * 1e9)

    def now(self) -> float:
        return self._ns * 1e-9

    def now_ns(self) -> int:
        return self._ns

    def sleep_until(self, t: float) -> None:
        self._ns = max(self._ns, round(t * 1e9))

    def perf_counter(self) -> float:
        return self.now()


def stalled_for_the_watchdog(gap: float, timeout: float) -> bool:
    """Whether a gap between two of a loop's cycles is long enough to be what tripped a watchdog
    of ``timeout`` (over half of it; any unit, the same for both): the samples may have waited
    for the loop, not the network. An infinite gap (no cycle before) is none."""
    return 0.5 * timeout < gap < math.inf


class MissWatch:
    """Whether a loop missed more than ``threshold`` of its deadlines over a window of
    ``window_s``; said at most once every ``repeat_s``."""

    def __init__(self, window_s: float = 10.0, threshold: float = 0.05, repeat_s: float = 60.0) -> None:
        self.window_s, self.threshold, self.repeat_s = window_s, threshold, repeat_s
        self._start: tuple[float, int, int] | None = None  # (time, cycles, misses) when the window began
        self._said = -math.inf

    def update(self, now: float, cycles: int, misses: int) -> float | None:
        """The window's fraction of missed cycles, when a window ends above the threshold and it
        was not said within ``repeat_s``; else None."""
        start = self._start
        if start is None or now - start[0] >= self.window_s:
            self._start = (now, cycles, misses)
            if start is not None:
                fraction = (misses - start[2]) / max(cycles - start[1], 1)
                if fraction > self.threshold and now - self._said >= self.repeat_s:
                    self._said = now
                    return fraction
        return None


class PeriodicLoop:
    def __init__(
        self, rate_hz: float, max_shift_fraction: float = 0.02, name: str | None = None, rate_key: str = ""
    ) -> None:
        """With ``name`` (a node's loop), a window of 10 s in which more than 5 % of the cycles
        missed their deadline is logged as a warning, which names ``rate_key``."""
        self.period = 1.0 / rate_hz
        self.max_shift = max_shift_fraction * self.period
        self.cycles = 0
        self.misses = 0
        self.due: float | None = None  # the deadline of the next cycle, once one has run
        self._shift = 0.0
        self.name, self.rate_key = name, rate_key
        self._misses_watch = MissWatch() if name is not None else None

    def shift_next(self, seconds: float) -> float:
        """Move the next deadline by ``seconds`` (negative: earlier), clamped to
        +-``max_shift``; once, for the next deadline only. Returns the shift that will apply."""
        self._shift = max(-self.max_shift, min(self.max_shift, seconds)) if math.isfinite(seconds) else 0.0
        return self._shift

    def next_deadline(self, t_next: float) -> float:
        """The deadline after ``t_next``: one period on, plus the shift asked for (then cleared)."""
        t, self._shift = t_next + self.period + self._shift, 0.0
        return t

    def run(
        self,
        cycle: Callable[[float], object],
        stop: threading.Event | None = None,
        duration_s: float | None = None,
        slack: Callable[[float], None] | None = None,
        clock: Clock = MONOTONIC,
    ) -> None:
        t_next = clock.now()
        t_end = t_next + duration_s if duration_s else math.inf
        while stop is None or not stop.is_set():
            now = clock.now()
            if now >= t_end:
                return
            t_next = self.turn(cycle, now, t_next)
            if slack is not None:
                slack(t_next - clock.now())
            clock.sleep_until(t_next)

    def turn(self, cycle: Callable[[float], object], now: float, t_next: float) -> float:
        """One cycle at ``now`` for the deadline ``t_next`` (a miss if more than a period late:
        the loop then resynchronises); returns the next deadline."""
        if now - t_next > self.period:
            self.misses += 1
            t_next = now
        cycle(now)
        self.cycles += 1
        if self._misses_watch is not None:
            fraction = self._misses_watch.update(now, self.cycles, self.misses)
            if fraction is not None:
                self._overloaded(fraction)
        self.due = self.next_deadline(t_next)
        return self.due

    def _overloaded(self, fraction: float) -> None:
        w = self._misses_watch
        log.warning(
            "the %s's %g Hz loop missed %.0f %% of its deadlines over the last %g s: this computer cannot keep "
            "the rate beside what else runs on it. Linux stops a real-time loop that fills its core for up to 50 ms "
            "at a time (the follower's watchdog then holds): leave it a core, or lower the rate (--set %s=...); "
            "docs/performance.md, 'A full machine'.",
            self.name, 1.0 / self.period, 100 * fraction, w.window_s, self.rate_key,
        )  # fmt: skip


class LoopCounts:
    """What a node tells of its ``loop`` (a ``PeriodicLoop``): cycles run and deadlines missed."""

    loop: PeriodicLoop

    @property
    def cycles(self) -> int:
        return self.loop.cycles

    @property
    def misses(self) -> int:
        return self.loop.misses


class LoopScheduler:
    """Several loops on one clock: the cycle whose deadline comes first runs next (ties in list
    order), each at its own deadline. A loop's first cycle is at the scheduler's start, or at
    its next deadline if it ran before (under an earlier scheduler: ``run_loops`` called again
    goes on where the last call stopped, with no extra cycle at the seam). On a
    ``VirtualClock`` no cycle is ever late, and a run takes the time its cycles compute."""

    def __init__(self, loops: list[tuple[PeriodicLoop, Callable[[float], object]]], clock: Clock) -> None:
        self.loops, self.clock = loops, clock
        start = clock.now()
        self._due = [(start if loop.due is None else max(loop.due, start), i) for i, (loop, _) in enumerate(loops)]
        heapq.heapify(self._due)
        self.results: list[object] = [None] * len(loops)  # each loop's last cycle's return value

    def run_until(self, t_end: float, stop: threading.Event | None = None) -> None:
        """Run every cycle due before ``t_end``, then wait for ``t_end`` (unless stopped)."""
        while self._due[0][0] < t_end:
            if stop is not None and stop.is_set():
                return
            self._next()
        self.clock.sleep_until(t_end)

    def run_cycle_of(self, index: int) -> object:
        """Run cycles in time order until loop ``index`` has run one; returns what it returned."""
        while self._next() != index:
            pass
        return self.results[index]

    def _next(self) -> int:
        t, i = heapq.heappop(self._due)
        self.clock.sleep_until(t)
        loop, cycle = self.loops[i]

        def call(now: float) -> None:
            self.results[i] = cycle(now)

        heapq.heappush(self._due, (loop.turn(call, self.clock.now(), t), i))
        return i


def run_loops(
    loops: list[tuple[PeriodicLoop, Callable[[float], object]]],
    clock: Clock,
    duration_s: float,
    stop: threading.Event | None = None,
) -> None:
    """``LoopScheduler(loops, clock)`` run for ``duration_s`` from now."""
    LoopScheduler(loops, clock).run_until(clock.now() + duration_s, stop)


class PhaseLock:
    """Keeps a stream's samples arriving ``lead_s`` before this loop's cycles start.

    The follower runs it on the engaged leader's ``servo_cr``: both loops run at the same
    rate, so without it the age of the leader's sample when a cycle uses it is fixed by the
    chance phase of the two loops (anywhere in [0, period)), and a phase near a cycle start
    makes samples fall alternately before and after it (cycles with no new sample, then two).
    ``correction`` is the shift of the next deadline that moves the phase a ``gain``
    fraction of the way to the target; ``PeriodicLoop.shift_next`` bounds it, so no period
    differs from the nominal one by more than that bound (2 %). Locked, the loop runs at the
    stream's rate: the same as its own, or a few ppm off for a leader on another PC's clock.
    """

    def __init__(self, period_s: float, lead_s: float, gain: float = 0.5) -> None:
        if not 0.0 < lead_s < period_s:
            raise ValueError(f"lead {lead_s!r} s must lie inside the period (0, {period_s!r}) s")
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain {gain!r} must lie in (0, 1]")
        self.period, self.lead, self.gain = period_s, lead_s, gain

    def correction(self, cycle_start_s: float, arrival_s: float) -> float:
        """Shift (s) for the next deadline, from a cycle starting at ``cycle_start_s`` that took
        a new sample received at ``arrival_s`` (same clock). The phase error is wrapped into
        half a period either way: a sample that just missed the previous cycle start (age near a
        whole period) delays the loop rather than advancing it by almost a period."""
        p = self.period
        error = (cycle_start_s - arrival_s) - self.lead
        error = (error + p / 2) % p - p / 2
        return -self.gain * error
