"""Receivers that keep only the newest sample, and a logger that speaks once per kind.

Zenoh calls subscriber callbacks on its own threads; these classes hand samples to the
control loop under a lock, newest only (a ring of one, per sender where that matters).
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from typing import Generic, TypeVar

T = TypeVar("T")


class Newest(Generic[T]):
    """A ring of one: ``put`` replaces, ``get`` returns the newest value and its receive time."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: tuple[T, int] | None = None

    def put(self, value: T, t_rx_ns: int) -> None:
        with self._lock:
            self._value = (value, t_rx_ns)

    def get(self) -> tuple[T, int] | None:
        with self._lock:
            return self._value

    def take(self) -> tuple[T, int] | None:
        """Return and clear (for one-shot requests such as a scale change)."""
        with self._lock:
            value, self._value = self._value, None
            return value


class NewestPerSender(Generic[T]):
    """A ring of one per sender id, at most ``limit`` senders (the oldest is dropped)."""

    def __init__(self, limit: int = 16) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, tuple[T, int]] = {}
        self.limit = limit

    def put(self, sender: str, value: T, t_rx_ns: int) -> None:
        with self._lock:
            if sender not in self._values and len(self._values) >= self.limit:
                oldest = min(self._values, key=lambda k: self._values[k][1])
                del self._values[oldest]
            self._values[sender] = (value, t_rx_ns)

    def put_if_newer(self, sender: str, value: T, t_rx_ns: int, order) -> T | None:
        """Put unless the held value of this sender is newer or the same by ``order(value)``
        (e.g. (epoch, seq)): an old sample never displaces a newer one. Returns None when
        put, else the held value that stays."""
        with self._lock:
            held = self._values.get(sender)
            if held is not None and order(value) <= order(held[0]):
                return held[0]
            if held is None and len(self._values) >= self.limit:
                oldest = min(self._values, key=lambda k: self._values[k][1])
                del self._values[oldest]
            self._values[sender] = (value, t_rx_ns)
            return None

    def snapshot(self) -> tuple[tuple[T, int], ...]:
        with self._lock:
            return tuple(self._values.values())


class Rejections:
    """Counts rejected inputs by kind and logs the first of each kind with its reason."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self.counts: Counter[str] = Counter()
        self.last_reason: dict[str, str] = {}
        self._lock = threading.Lock()

    def add(self, kind: str, reason: str) -> None:
        with self._lock:
            self.counts[kind] += 1
            first = kind not in self.last_reason
            self.last_reason[kind] = reason
        if first:
            self.logger.warning("%s (further rejections of this kind are only counted)", reason)

    def as_dict(self) -> dict:
        with self._lock:
            return {"counts": dict(self.counts), "last_reason": dict(self.last_reason)}
