"""An in-process link on a virtual clock, with delay, jitter and loss (for the study and tests).

``send(t, item)`` at virtual time ``t`` (s); ``deliver(t)`` returns the items whose arrival
time has come, in arrival order. Each item is lost with probability ``loss`` and otherwise
delayed by ``delay_s`` plus a uniform jitter in [0, ``jitter_s``]: with jitter, samples
can arrive out of order, as on a real network.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Generic, TypeVar

import numpy as np

T = TypeVar("T")


class SimLink(Generic[T]):
    def __init__(self, delay_s: float = 0.0, jitter_s: float = 0.0, loss: float = 0.0, seed: int = 0) -> None:
        if delay_s < 0 or jitter_s < 0 or not 0 <= loss < 1:
            raise ValueError("delay and jitter must be >= 0 and loss in [0, 1)")
        self.delay_s, self.jitter_s, self.loss = delay_s, jitter_s, loss
        self.rng = np.random.default_rng(seed)
        self._queue: list[tuple[float, int, T]] = []
        self._order = itertools.count()
        self.sent = 0
        self.dropped = 0

    def send(self, t: float, item: T) -> None:
        self.sent += 1
        if self.loss and self.rng.random() < self.loss:
            self.dropped += 1
            return
        arrival = t + self.delay_s + (self.rng.random() * self.jitter_s if self.jitter_s else 0.0)
        heapq.heappush(self._queue, (arrival, next(self._order), item))

    def deliver(self, t: float) -> list[tuple[float, T]]:
        """Items arrived by ``t``, as (arrival time, item)."""
        out = []
        while self._queue and self._queue[0][0] <= t:
            arrival, _, item = heapq.heappop(self._queue)
            out.append((arrival, item))
        return out
