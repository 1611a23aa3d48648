"""One thread that serves the emulators' sockets and ticks the simulated world in real time.

Sockets are served as soon as they are readable (``selectors``); between reads, every
``period_s`` the registered tick callbacks run with the time elapsed, in registration order
(the emulated controllers first, then the world's physics, then the streams that read it).
"""

from __future__ import annotations

import gc
import logging
import os
import selectors
import threading
import time
from collections.abc import Callable

log = logging.getLogger("sher.emulator")


class EmulatorLoop:
    def __init__(self, period_s: float = 0.001, realtime_priority: int | None = 30, manage_gc: bool = False) -> None:
        self.period_s = period_s
        self.realtime_priority = realtime_priority  # SCHED_FIFO for this thread if allowed: it plays hardware
        self.manage_gc = manage_gc  # a process of its own: no automatic collections, young ones in the slack
        self.selector = selectors.DefaultSelector()
        self.ticks: list[Callable[[float, float], None]] = []  # (t, dt)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0 = time.monotonic()
        self.errors = 0
        self.tick_gap_max = 0.0  # worst time between two ticks (s): the scheduling noise seen

    def add_socket(self, sock, on_readable: Callable[[], None]) -> None:
        self.selector.register(sock, selectors.EVENT_READ, on_readable)

    def remove_socket(self, sock) -> None:
        try:
            self.selector.unregister(sock)
        except (KeyError, ValueError):
            pass

    def add_tick(self, tick: Callable[[float, float], None]) -> None:
        self.ticks.append(tick)

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="emulators", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def run(self) -> None:
        if self.realtime_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))  # this thread
            except (AttributeError, PermissionError, OSError):
                pass  # the normal scheduler: the emulator is then as late as the machine makes it
        if self.manage_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
        collected_at = time.monotonic()
        t_prev = time.monotonic()
        next_tick = t_prev + self.period_s
        while not self._stop.is_set():
            timeout = max(next_tick - time.monotonic(), 0.0)
            for key, _ in self.selector.select(timeout):
                self._call(key.data)
            now = time.monotonic()
            if now >= next_tick:
                self.tick_gap_max = max(self.tick_gap_max, now - t_prev)
                dt = min(now - t_prev, 0.05)  # after a long stall of this process the world jumps at most 50 ms
                t_prev = now
                for tick in self.ticks:
                    self._call(tick, now, dt)
                next_tick = max(next_tick + self.period_s, now + 0.2 * self.period_s)
                if self.manage_gc and now - collected_at > 0.2 and next_tick - time.monotonic() > 0.5 * self.period_s:
                    gc.collect(0)
                    collected_at = now

    def _call(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception:  # an emulator bug must not silently stop the world
            self.errors += 1
            log.exception("emulator callback failed")
