"""One thread that serves the emulators' sockets and ticks the simulated world in real time.

Sockets are served as soon as they are readable (``selectors``); between reads, every
``period_s`` the registered tick callbacks run with the time elapsed, in registration order
(the emulated controllers first, then the world's physics, then the streams that read it).
A real device does not stall with the PC: after this loop was late (a stalled or throttled
PC), the physics ticks catch up in steps of ``period_s`` (so a stage decelerating meanwhile
follows its profile, not one straight step), the stream ticks run once with the newest state.
"""

from __future__ import annotations

import gc
import logging
import os
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable

log = logging.getLogger("sher.emulator")

MAX_CATCH_UP_S = 0.1  # after a longer stall of this process the world jumps: it catches up this much at most


def accept(server: socket.socket) -> socket.socket | None:
    """A connection waiting on a listening socket, as the emulators serve it (non-blocking, no
    Nagle delay, as a controller's own stack answers), or None if the loop woke for nothing."""
    try:
        conn, _ = server.accept()
    except BlockingIOError:
        return None
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn.setblocking(False)
    return conn


class EmulatorLoop:
    def __init__(self, period_s: float = 0.001, realtime_priority: int | None = 30, manage_gc: bool = False) -> None:
        self.period_s = period_s
        self.realtime_priority = realtime_priority  # SCHED_FIFO for this thread if allowed: it plays hardware
        self.manage_gc = manage_gc  # a process of its own: no automatic collections, young ones in the slack
        self.selector = selectors.DefaultSelector()
        self._physics: list[Callable[[float, float], None]] = []  # (t, dt), in registration order
        self._streams: list[Callable[[float, float], None]] = []
        self._t_prev: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._calls: deque[Callable[[], None]] = deque()  # run in the loop's thread (see ``call``)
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

    def call(self, fn: Callable[[], object], timeout_s: float = 2.0) -> object:
        """``fn()`` run in the loop's thread (the emulators are not thread-safe: a test that changes
        their sockets goes through here); its result. Without a running loop, run here."""
        if self._thread is None or not self._thread.is_alive():
            return fn()
        done, box = threading.Event(), {}

        def run() -> None:
            try:
                box["value"] = fn()
            except BaseException as exc:  # raised again in the caller's thread
                box["error"] = exc
            finally:
                done.set()

        self._calls.append(run)
        if not done.wait(timeout_s):
            raise TimeoutError(f"the emulator loop did not run {fn} within {timeout_s:g} s")
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def add_tick(self, tick: Callable[[float, float], None], physics: bool = False) -> None:
        """``tick(t, dt)`` every period; a ``physics`` tick catches up a late period in steps of ``period_s``."""
        (self._physics if physics else self._streams).append(tick)

    def tick(self, now: float) -> None:
        """Run the ticks for the time since the previous call (the first call only starts the clock):
        the physics ticks in steps of about ``period_s`` (at most ``MAX_CATCH_UP_S`` in all), each
        step through all of them in order, then the others once."""
        if self._t_prev is None:
            self._t_prev = now
            return
        elapsed = now - self._t_prev
        self.tick_gap_max = max(self.tick_gap_max, elapsed)
        dt = min(elapsed, MAX_CATCH_UP_S)
        steps = max(1, round(dt / self.period_s))
        h = dt / steps
        self._t_prev = now
        for k in range(steps):
            t = now - (steps - 1 - k) * h
            for tick in self._physics:
                self._call(tick, t, h)
        for tick in self._streams:
            self._call(tick, now, dt)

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
        self.tick(time.monotonic())
        next_tick = time.monotonic() + self.period_s
        while not self._stop.is_set():
            timeout = max(next_tick - time.monotonic(), 0.0)
            for key, _ in self.selector.select(timeout):
                self._call(key.data)
            while self._calls:
                self._calls.popleft()()
            now = time.monotonic()
            if now >= next_tick:
                self.tick(now)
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
