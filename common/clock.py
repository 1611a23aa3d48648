"""The periodic loop both nodes run (and the benchmarks' bare baseline runs too).

Deadlines on the monotonic clock: ``cycle(now)`` is called once per period; the loop sleeps
until the next deadline. A cycle starting more than one period after its deadline is a
deadline miss; after one, the loop resynchronises instead of running late cycles back to
back. ``slack(seconds_left)`` is called after each cycle (the follower collects garbage
there).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

REALTIME_PRIORITY = 20  # default SCHED_FIFO priority of the nodes (below the kernel's IRQ threads at 50)


class PeriodicLoop:
    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.cycles = 0
        self.misses = 0

    def run(
        self,
        cycle: Callable[[float], object],
        stop: threading.Event | None = None,
        duration_s: float | None = None,
        slack: Callable[[float], None] | None = None,
    ) -> None:
        period = self.period
        t_next = time.monotonic()
        t_end = t_next + duration_s if duration_s else math.inf
        while stop is None or not stop.is_set():
            now = time.monotonic()
            if now >= t_end:
                return
            if now - t_next > period:
                self.misses += 1
                t_next = now
            cycle(now)
            self.cycles += 1
            t_next += period
            if slack is not None:
                slack(t_next - time.monotonic())
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
