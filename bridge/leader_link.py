"""The leader's side of the wire over Zenoh (docs/protocol.md).

Publishes ``servo_cr/<id>`` with the control QoS and ``leader/measured/<id>``; subscribes
``measured`` (newest kept) and ``leader/scale`` (newest request kept), each taken only from
exactly that key (a wildcard put that reaches the subscriber is dropped and counted); watches
the follower's liveliness token; answers ``status/leader/<id>`` from a document rebuilt at
most every ``status_refresh_s``; holds ``alive/leader/<id>``. Which ``measured`` samples reach
the haptic rendering is the core's decision (ordering by seq, force plausibility).

``measured`` samples are decoded by the control loop when it reads ``measured``, not on a Zenoh
thread: the subscriber's callback only checks the key and size and notes the payload and its
arrival time (a 1 kHz decode on a Python callback thread took the interpreter lock from the
real-time loop). Up to ``INBOX_PER_CYCLE`` waiting are all decoded, in order. More (a stall of
the loop, or a flood on the key) are read newest first until one is valid, at most
``BACKLOG_DECODES``; either way for at most ``DECODE_BUDGET_S`` a cycle (a payload over
``MAX_MEASURED_BYTES`` is refused before it is copied). The newest state is what the operator
needs; the rest are dropped unread and
counted as ``measured_backlog`` (as are those the inbox, ``INBOX_CAPACITY``, had no room for),
and the sequence count starts anew there instead of calling them lost.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

import zenoh

from bridge.intake import MeasuredIntake
from bridge.receivers import CachedDocument, Newest, Rejections, answer_queries, decoded_exact, exact_sample, from_ring
from bridge.session import CONTROL_QOS
from common.codec import decode_scale
from common.keys import Keys

log = logging.getLogger("sher.leader")
INBOX_CAPACITY = 256  # measured samples not yet taken by the loop (the oldest dropped, counted)
INBOX_PER_CYCLE = 8  # up to this many waiting are all decoded, in order
BACKLOG_DECODES = 32  # more waiting: decoded newest first until a valid one, at most this many
DECODE_BUDGET_S = 250e-6  # and never for longer than this a cycle (a crafted payload can take 0.7 ms to refuse)
MAX_MEASURED_BYTES = 4096  # a valid measured is under 2 KiB (a 512-character fault, every rejection kind)
# leader/scale and the status queryable have no Python callback: Zenoh keeps the newest few in a ring of its
# own; the loop reads a few scale samples a cycle, a thread of this link answers a few status queries a period
SCALE_RING, SCALE_READS_PER_CYCLE = 64, 8  # (a burst is read over a few cycles)
STATUS_RING, STATUS_PER_PERIOD, STATUS_PERIOD_S = 16, 2, 0.005


class ZenohLeaderLink(MeasuredIntake):
    def __init__(
        self, session: zenoh.Session, keys: Keys, leader_id: str, status: Callable[[], dict],
        status_refresh_s: float = 0.1,
    ) -> None:  # fmt: skip
        self.session = session
        self.keys = keys
        MeasuredIntake.__init__(self, Rejections(log))
        self._inbox: deque[tuple[zenoh.ZBytes, int]] = deque(maxlen=INBOX_CAPACITY)  # (payload, t_rx ns)
        self._overflowed = 0  # samples the full inbox dropped (counted by Zenoh's thread)
        self._overflow_seen = 0  # of those, the ones the loop has counted
        self._scale_newest: Newest[float] = Newest()
        self.follower_alive = False
        self._status = CachedDocument(status, status_refresh_s)
        self._servo = session.declare_publisher(keys.servo_cr_of(leader_id), **CONTROL_QOS)
        self._measured_pub = session.declare_publisher(keys.leader_measured_of(leader_id))
        self._subscribers = [
            session.declare_subscriber(keys.measured, self._on_measured),
            session.declare_subscriber(keys.leader_scale_of(leader_id), zenoh.handlers.RingChannel(SCALE_RING)),
            session.liveliness().declare_subscriber(keys.alive_follower, self._on_alive, history=True),
        ]
        self._scale_ring = self._subscribers[1]
        self._status_key = keys.status_leader_of(leader_id)
        self._scale_key = keys.leader_scale_of(leader_id)
        self._queryable = session.declare_queryable(self._status_key, zenoh.handlers.RingChannel(STATUS_RING))
        self._token = session.liveliness().declare_token(keys.alive_leader(leader_id))
        self._closed = threading.Event()
        self._answerer = threading.Thread(target=self._answer_status, name="leader-status", daemon=True)
        self._answerer.start()

    def _on_measured(self, sample: zenoh.Sample) -> None:  # a Zenoh thread: no decoding here
        t_rx = time.monotonic_ns()
        if exact_sample(self.rejections, sample, self.keys.measured, "measured", MAX_MEASURED_BYTES):
            inbox = self._inbox
            if len(inbox) == INBOX_CAPACITY:
                self._overflowed += 1
            inbox.append((sample.payload, t_rx))  # (deque.append is atomic)

    @property
    def measured(self) -> Newest:
        """The newest follower sample taken, after decoding those noted since the last read (the loop's)."""
        inbox = self._inbox
        waiting = len(inbox)
        overflow = self._overflowed - self._overflow_seen
        clock = time.perf_counter
        start = clock()
        if waiting <= INBOX_PER_CYCLE and not overflow:
            for _ in range(waiting):  # in order; past the time budget the rest wait for the next cycle
                payload, t_rx = inbox.popleft()
                self.take_measured(payload, t_rx)
                if clock() - start > DECODE_BUDGET_S:
                    break
            return self.newest
        self._overflow_seen += overflow
        pending = [inbox.popleft() for _ in range(waiting)]
        read, taken = 0, False
        for payload, t_rx in reversed(pending):  # newest first, until one is valid
            read += 1
            taken = self.take_measured(payload, t_rx, resync=True)
            if taken or read == BACKLOG_DECODES or clock() - start > DECODE_BUDGET_S:
                break
        if not taken:  # the dropped ones count as backlog, not again as lost before the next sample
            self.loss.skip()
        unread = waiting - read + overflow
        if unread:
            self.rejections.tally("measured_backlog", lambda: (
                f"{waiting + overflow} measured samples waited for one cycle: read newest first until one was "
                f"valid (at most {BACKLOG_DECODES}), the others dropped unread"), unread)  # fmt: skip
        return self.newest

    @property
    def scale_request(self) -> Newest[float]:
        """The newest valid scale request (``take()`` it), after reading the ring (the loop's)."""
        for sample in from_ring(self._scale_ring, SCALE_READS_PER_CYCLE):
            scale = decoded_exact(self.rejections, sample, self._scale_key, "leader/scale", decode_scale)
            if scale is not None:
                self._scale_newest.put(scale, time.monotonic_ns())
        return self._scale_newest

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.follower_alive = sample.kind == zenoh.SampleKind.PUT
        log.info("follower %s", "present" if self.follower_alive else "gone")

    def _answer_status(self) -> None:
        """A thread: the status queries waiting in Zenoh's ring, a few a period, until ``close``."""
        while not self._closed.wait(STATUS_PERIOD_S):
            try:
                answer_queries(self._queryable, self._status_key, lambda: self._status.get("leader"), STATUS_PER_PERIOD)
            except Exception as exc:  # a closing session: counted, the thread goes on until close
                if self._closed.is_set():
                    return
                self.rejections.tally("status_answer", lambda e=exc: f"status answer failed: {e!r}")

    def publish_servo(self, payload: bytes) -> None:
        self._servo.put(payload)

    def publish_measured(self, payload: bytes) -> None:
        self._measured_pub.put(payload)

    def close(self) -> None:
        self._closed.set()
        self._answerer.join(1.0)
        for entity in (self._token, self._queryable, self._servo, self._measured_pub, *self._subscribers):
            try:
                entity.undeclare()
            except Exception:
                pass
