"""An in-process link on a virtual clock, with delay, jitter and loss (for the study and tests),
and ``SimWire``: both nodes' links over such links, through the real codec and intake rules.

``send(t, item)`` at virtual time ``t`` (s); ``deliver(t)`` returns the items whose arrival
time has come, in arrival order. Each item is lost with probability ``loss`` and otherwise
delayed by ``delay_s`` plus a uniform jitter in [0, ``jitter_s``], but never delivered before
an item sent earlier: one Zenoh link (TCP or TLS) keeps a sender's order, and the follower
takes a sample of the followed stream that arrives far out of order for another sender's
(``bridge.intake.StreamOrder``).
"""

from __future__ import annotations

import heapq
import itertools
import logging
from typing import Generic, TypeVar

import numpy as np

from bridge.intake import MeasuredIntake, Payload, ServoIntake
from bridge.receivers import Newest, Rejections

T = TypeVar("T")


class SimLink(Generic[T]):
    def __init__(self, delay_s: float = 0.0, jitter_s: float = 0.0, loss: float = 0.0, seed: int = 0) -> None:
        if delay_s < 0 or jitter_s < 0 or not 0 <= loss < 1:
            raise ValueError("delay and jitter must be >= 0 and loss in [0, 1)")
        self.delay_s, self.jitter_s, self.loss = delay_s, jitter_s, loss
        self.rng = np.random.default_rng(seed)
        self._queue: list[tuple[float, int, T]] = []
        self._order = itertools.count()
        self._last_arrival = -float("inf")
        self.sent = 0
        self.dropped = 0

    def send(self, t: float, item: T) -> None:
        self.sent += 1
        if self.loss and self.rng.random() < self.loss:
            self.dropped += 1
            return
        arrival = t + self.delay_s + (self.rng.random() * self.jitter_s if self.jitter_s else 0.0)
        arrival = self._last_arrival = max(arrival, self._last_arrival)  # in order, as over one link
        heapq.heappush(self._queue, (arrival, next(self._order), item))

    def deliver(self, t: float) -> list[tuple[float, T]]:
        """Items arrived by ``t``, as (arrival time, item)."""
        out = []
        while self._queue and self._queue[0][0] <= t:
            arrival, _, item = heapq.heappop(self._queue)
            out.append((arrival, item))
        return out


class SimWire:
    """The two nodes' wire in one process, on one clock: the payloads the nodes publish (bytes,
    through the real codec) cross ``SimLink`` queues with delay, jitter and loss in both
    directions, and are taken on arrival by the same rules as over Zenoh (``bridge.intake``).
    ``follower`` is the follower node's link; ``leader(id)`` a leader node's. ``put(key, payload)``
    is any other publisher on the bus (a test's intruder, a monitor's request)."""

    def __init__(
        self, clock, keys, delay_s: float = 0.0005, jitter_s: float = 0.0, loss: float = 0.0, seed: int = 0,
        max_senders: int = 16,
    ) -> None:  # fmt: skip
        self.clock, self.keys = clock, keys
        self.delay_s, self.jitter_s, self.loss, self.seed = delay_s, jitter_s, loss, seed
        self.up: SimLink[tuple[str, bytes]] = SimLink(delay_s, jitter_s, loss, seed)
        self.follower = SimFollowerLink(self, max_senders)
        self.leaders: dict[str, SimLeaderLink] = {}

    def leader(self, leader_id: str) -> SimLeaderLink:
        if leader_id not in self.leaders:
            down: SimLink[bytes] = SimLink(self.delay_s, self.jitter_s, self.loss, self.seed + 1 + len(self.leaders))
            self.leaders[leader_id] = SimLeaderLink(self, leader_id, down)
        return self.leaders[leader_id]

    def put(self, key: str, payload: bytes) -> None:
        """A sample put on ``key`` now by a publisher that is neither node (servo_cr keys only)."""
        self.up.send(self.clock.now(), (key, payload))


class SimFollowerLink(ServoIntake):
    """The follower node's ``Link`` on a ``SimWire``: ``servo`` takes what has arrived when read."""

    def __init__(self, wire: SimWire, max_senders: int) -> None:
        super().__init__(wire.keys, Rejections(logging.getLogger("sher.follower")), max_senders)
        self.wire = wire
        self._modes: list = []
        self._resets: list[str] = []
        self.published = 0

    def servo(self):
        for arrival, (key, payload) in self.wire.up.deliver(self.wire.clock.now()):
            self.take_servo(key, Payload(payload), round(arrival * 1e9))
        return super().servo()

    def request_mode(self, mode) -> None:
        self._modes.append(mode)

    def request_reset(self, note: str = "") -> None:
        self._resets.append(note)

    def mode_requests(self) -> list:
        """(mode, sender): a request given to this in-process link has no sender (the rig's own)."""
        out, self._modes = self._modes, []
        return [(mode, None) for mode in out]

    def reset_requests(self) -> list:
        out, self._resets = self._resets, []
        return [(note, None) for note in out]

    def publish_measured(self, payload: bytes) -> None:
        self.published += 1
        now = self.wire.clock.now()
        for leader in self.wire.leaders.values():
            leader.down.send(now, payload)

    def close(self) -> None:
        pass


class SimLeaderLink:
    """A leader node's ``Link`` on a ``SimWire``: ``measured`` takes what has arrived when read."""

    def __init__(self, wire: SimWire, leader_id: str, down: SimLink[bytes]) -> None:
        self.wire, self.leader_id, self.down = wire, leader_id, down
        self.intake = MeasuredIntake(Rejections(logging.getLogger("sher.leader")))
        self.rejections, self.loss = self.intake.rejections, self.intake.loss
        self.scale_request: Newest[float] = Newest()
        self.follower_alive = True
        self.key = wire.keys.servo_cr_of(leader_id)
        self.leader_measured: list[bytes] = []  # what it published on leader/measured

    @property
    def measured(self):
        for arrival, payload in self.down.deliver(self.wire.clock.now()):
            self.intake.take_measured(Payload(payload), round(arrival * 1e9))
        return self.intake.newest

    def request_scale(self, scale: float) -> None:
        self.scale_request.put(scale, self.wire.clock.now_ns())

    def publish_servo(self, payload: bytes) -> None:
        self.wire.up.send(self.wire.clock.now(), (self.key, payload))

    def publish_measured(self, payload: bytes) -> None:
        self.leader_measured.append(payload)

    def close(self) -> None:
        pass
