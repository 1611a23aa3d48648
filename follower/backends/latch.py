"""A streaming device's fault, latched: what the HYPERION and Net F/T backends share.

The fault is latched by whichever sees it first, the follower's cycle (``sync``: a stale
stream, a status word) or the device's receiving thread (a lost connection), and stays
through the device's reconnection: only the operator's reset clears it, and only while the
device gives good data again (``_condition`` says nothing is wrong now).
"""

from __future__ import annotations

import logging
import math
import threading


class LatchedDevice:
    """Mixin. The device sets ``device`` (its name in the log), ``no_data`` (what is wrong before
    its first sample), ``clock``, ``_newest`` (None until the first sample) and ``_log``, calls
    ``_init_latch()`` and defines ``_condition(t)``: what is wrong at ``t`` (None: good)."""

    device: str
    no_data: str
    _log: logging.Logger

    def _init_latch(self) -> None:
        self._fault: str | None = None  # latched: cleared only by reset_fault
        self._fault_lock = threading.Lock()  # latched by the cycle's sync or the receiving thread
        self._since: float | None = None  # the first cycle's time: ages count from it
        self.latches = 0  # faults latched since the start: the node tells a new one from one it has given the core

    def _condition(self, t: float) -> str | None:
        raise NotImplementedError

    def _stale_from(self, arrival: float) -> float:
        """The time a sample's age counts from: its arrival, or the first cycle if later (the
        node's start-up may pause the process)."""
        return max(arrival, self._since if self._since is not None else -math.inf)

    def _condition_now(self) -> str | None:
        return self._condition(self.clock()) if self._newest is not None else self.no_data

    def sync(self, t: float) -> None:
        if self._fault is not None or self._newest is None:
            return
        if self._since is None:
            self._since = t
        self._latch(self._condition(t))

    def _latch(self, reason: str | None) -> None:
        if reason is None:
            return
        with self._fault_lock:
            if self._fault is not None:
                return
            self._fault = reason
            self.latches += 1
        self._log.error("%s fault: %s", self.device, reason)

    def fault(self) -> str | None:
        """The first fault since the start or the last accepted reset (latched)."""
        return self._fault

    def reset_fault(self, latches: int | None = None) -> str | None:
        """The operator's reset: clears the fault if good data arrive now (None); otherwise says
        why not, and the fault stays. ``latches``: the count the caller read with the fault it
        handed on; a fault latched since is not cleared (no one has seen it yet)."""
        with self._fault_lock:
            if self._fault is None:
                return None
            if latches is not None and latches != self.latches:
                return f"a fault latched while the reset was taken: {self._fault}"
            why = self._condition_now()
            if why is not None:
                return why
            was, self._fault = self._fault, None
        self._log.warning("%s fault cleared by the operator's reset (it was: %s)", self.device, was)
        return None
