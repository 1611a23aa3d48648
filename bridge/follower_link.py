"""The follower's side of the wire over Zenoh (keys and rules: docs/protocol.md).

Subscribes ``servo_cr/*``, ``follower/mode`` (queued, at most a few taken per cycle) and
``follower/reset`` (queued);
publishes ``measured`` with the control QoS; answers the ``status/follower`` queryable from a
document rebuilt at most every ``security.status_refresh_ms``; holds the ``alive/follower``
liveliness token.

A ``servo_cr`` sample is taken only from a key that is exactly ``servo_cr/<leader id>``
(not a wildcard put that happens to reach the subscriber) and whose payload names that same
leader: the id the follower acts on is the key's, which the access control of ``sher-teleop
certs`` binds to one leader's certificate. The newest sample per leader is kept (a ring of
one; at most ``security.max_senders`` leaders, least recently heard out, the engaged one
never); the core decides what to do with it. A payload that fails validation, a wrong key
or an id mismatch is dropped, counted by kind and logged once per kind. While a leader is
engaged, other senders' samples are dropped unread (``foreign_unread``) but one per 10 ms,
which the core sees (and refuses, ``foreign_leader``); every sample of the stream the core
follows is ordered (``bridge.intake.StreamOrder``: a second sender under its id shows there).

Two subscribers share that handling, so that a flood cannot starve the engaged leader or the
loop: one on the exact key of the engaged (or last engaged) leader, and the ``servo_cr/*``
one, into a ring of ``RING_CAPACITY`` samples that Zenoh fills without Python (the oldest are
overwritten) and a thread of this link drains, at most ``DRAIN_PER_PERIOD`` every
``DRAIN_PERIOD_S`` (every 10 ms while a leader is engaged). Whatever rate of samples other
senders put, the interpreter lock they cost is bounded; the ring's copies of the exact
subscriber's leader are skipped. The exact subscriber's callback only notes the sample and
its arrival time (the phase lock and the echo need it) in an inbox of ``INBOX_CAPACITY``; the
control loop decodes and checks them when it takes the samples (``servo``), at its own
priority: a Zenoh thread holds the interpreter lock a microsecond or two per sample, not the
tens a decode takes, while the real-time loop may be waiting for it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

import zenoh

from bridge.intake import FOREIGN_LOOK_NS, ServoIntake
from bridge.receivers import CachedDocument, Rejections, answer_queries, decoded_exact, from_ring
from bridge.session import CONTROL_QOS
from common.codec import decode_mode, decode_reset_request
from common.keys import Keys, Sender
from common.modes import Mode

log = logging.getLogger("sher.follower")

RING_CAPACITY = 64  # samples of servo_cr/* waiting for the drain thread (Zenoh overwrites the oldest)
DRAIN_PERIOD_S = 0.002
DRAIN_PER_PERIOD = 8  # at most about 4000 samples/s of servo_cr/* reach Python, however many are put
DRAIN_ERROR_BACKOFF_S = 0.1
INBOX_CAPACITY = 256  # the engaged leader's samples not yet taken by the loop (the oldest dropped)
INBOX_PER_CYCLE = 64  # at most this many decoded a cycle, the newest (64 ms of a stall): what a flood costs the loop
# Command keys and the status queryable have no Python callback: Zenoh keeps the newest few in a ring of its
# own (a flood overwrites the oldest there), which the loop reads a few of a cycle and the drain thread a few
# status queries of a period: what a flood on them costs Python is bounded, whatever its rate.
COMMAND_RING = 64  # follower/mode and follower/reset samples waiting in Zenoh's rings (a burst: read over a few cycles)
COMMAND_READS_PER_CYCLE = 8  # of each, read (key checked, decoded) by the loop per cycle
STATUS_RING = 16  # status queries waiting
STATUS_PER_PERIOD = 2  # answered per drain period (2 ms; 10 ms while a leader is engaged)


class ZenohFollowerLink(ServoIntake):
    def __init__(
        self, session: zenoh.Session, keys: Keys, status: Callable[[], dict], max_senders: int = 16,
        mode_requests_per_cycle: int = 2, status_refresh_s: float = 0.1, max_sample_rate_hz: float = 10000.0,
    ) -> None:  # fmt: skip
        """``max_sample_rate_hz``: the fastest one leader may put (``security.max_sample_rate_hz``): more
        samples than that on the engaged leader's key between two cycles, some dropped unread, count as
        a second sender's (``StreamOrder.unread``)."""
        self.session = session
        self.keys = keys
        ServoIntake.__init__(self, keys, Rejections(log), max_senders)
        self._modes: deque[tuple[Mode, Sender]] = deque(maxlen=8)
        self._resets: deque[tuple[str, Sender]] = deque(maxlen=4)
        self._rebias = self._rebias_taken = False  # a reset asked for a re-bias: since the last read, in it
        self._modes_per_cycle = mode_requests_per_cycle
        self._status = CachedDocument(status, status_refresh_s)
        self._lock = threading.Lock()
        self._publisher = session.declare_publisher(keys.measured, **CONTROL_QOS)
        self._ring = session.declare_subscriber(keys.servo_cr_all, zenoh.handlers.RingChannel(RING_CAPACITY))
        self._exact: zenoh.Subscriber | None = None  # on servo_cr/<self._exact_leader>, declared by the drain thread
        self._exact_leader: str | None = None
        self._inbox: deque[tuple[str, zenoh.ZBytes, int]] = deque(maxlen=INBOX_CAPACITY)  # (key, payload, t_rx ns)
        self._max_sample_rate_hz = max_sample_rate_hz
        self._t_taken_ns: int | None = None  # when the loop last took the inbox
        self._mode_ring = session.declare_subscriber(keys.follower_mode_all, zenoh.handlers.RingChannel(COMMAND_RING))
        self._reset_ring = session.declare_subscriber(keys.follower_reset_all, zenoh.handlers.RingChannel(COMMAND_RING))
        self._subscribers = [self._mode_ring, self._reset_ring]
        self._queryable = session.declare_queryable(keys.status_follower, zenoh.handlers.RingChannel(STATUS_RING))
        self._token = session.liveliness().declare_token(keys.alive_follower)  # keep a reference
        self._closed = threading.Event()
        self._drainer = threading.Thread(target=self._drain, name="servo-drain", daemon=True)
        self._drainer.start()

    # the drain thread --------------------------------------------------------
    def _drain(self) -> None:
        period = DRAIN_PERIOD_S
        while not self._closed.wait(period):
            # while a leader is engaged the others are looked at once per FOREIGN_LOOK_NS: waking up as often is enough
            period = DRAIN_PERIOD_S if self.engaged is None else FOREIGN_LOOK_NS * 1e-9
            try:
                self._follow_engaged()
                self._answer_status()
                for _ in range(DRAIN_PER_PERIOD):
                    sample = self._ring.try_recv()
                    if sample is None:
                        break
                    exact = self._exact_leader
                    if exact is not None and str(sample.key_expr) == f"{self._servo_prefix}/{exact}":
                        continue  # its exact subscriber has it (_on_servo parses the others' keys)
                    self._on_servo(sample)
            except Exception as exc:  # never let a sample or a closing session end the thread silently
                if self._closed.is_set():
                    return
                self.rejections.add("servo_drain", f"servo_cr drain: {exc!r}")
                period = DRAIN_ERROR_BACKOFF_S  # e.g. the session closed under the link: counted, not spun on

    def _follow_engaged(self) -> None:
        """Move the exact subscriber to the engaged leader when it changes (kept when none is).
        Declared first: if that fails, nothing changes and the next period tries again (the
        leader's samples still come through the ring meanwhile)."""
        leader = self.engaged
        if leader is None or leader == self._exact_leader or self._closed.is_set():
            return
        key = f"{self._servo_prefix}/{leader}"
        inbox, now_ns = self._inbox, time.monotonic_ns

        def note(sample: zenoh.Sample) -> None:  # a Zenoh thread: no decoding here (deque.append is atomic)
            if str(sample.key_expr) == key:  # a wildcard put that covers the key is not on it (the ring counts it)
                inbox.append((key, sample.payload, now_ns()))

        new = self.session.declare_subscriber(key, note)
        # only this thread takes from the ring: the copies there are skipped from now on, so no sample is
        # handled twice (those that came before the declaration are lost: a sample or two)
        old, self._exact, self._exact_leader = self._exact, new, leader
        if old is not None:
            old.undeclare()

    # Zenoh threads -------------------------------------------------------------
    def _on_servo(self, sample: zenoh.Sample) -> None:
        self.take_servo(str(sample.key_expr), sample.payload, time.monotonic_ns())

    def _answer_status(self) -> None:
        """The drain thread: the status queries waiting in Zenoh's ring, a few a period."""
        document = lambda: self._status.get("follower")  # noqa: E731
        answer_queries(self._queryable, self.keys.status_follower, document, STATUS_PER_PERIOD)

    def _command(self, sample: zenoh.Sample, what: str, decode):
        """(sender, decoded value) of a command put on a sender's own key (``Keys.sender_of``), else None,
        counted: the sender is the key's, which under TLS only its certificate may put on."""
        kind = f"follower/{what}"
        sender = self.keys.sender_of(str(sample.key_expr), what)
        if sender is None:
            self.rejections.add(f"{kind}_key", f"rejected {kind} on key {str(sample.key_expr)[:120]!r}: only "
                                f"{kind}/<leader-id> and {kind}/operator/<name> are taken")  # fmt: skip
            return None
        value = decoded_exact(self.rejections, sample, str(sample.key_expr), kind, decode)
        return None if value is None else (sender, value)

    def _on_mode(self, sample: zenoh.Sample) -> None:
        got = self._command(sample, "mode", decode_mode)
        if got is not None:
            with self._lock:
                self._modes.append((got[1], got[0]))

    def _on_reset(self, sample: zenoh.Sample) -> None:
        got = self._command(sample, "reset", decode_reset_request)
        if got is not None:
            sender, (note, rebias) = got
            with self._lock:
                self._resets.append((note, sender))
                self._rebias = self._rebias or rebias

    # control loop --------------------------------------------------------------
    def servo(self):
        """The engaged leader's samples noted since the last cycle, decoded and checked now, then
        the newest sample of each leader heard."""
        inbox, take = self._inbox, self.take_servo
        now_ns, last_ns = time.monotonic_ns(), self._t_taken_ns
        self._t_taken_ns = now_ns
        waiting = len(inbox)
        backlog = waiting - INBOX_PER_CYCLE
        if backlog > 0:  # a flood on the exact key, or a stalled loop: the oldest dropped unread, counted
            for _ in range(backlog):
                inbox.popleft()
            self.rejections.tally("servo_backlog", lambda: (
                f"{waiting} samples on the engaged leader's key waited for one cycle: the oldest dropped "
                f"unread (at most {INBOX_PER_CYCLE} a cycle are read, the newest)"), backlog)  # fmt: skip
        for _ in range(min(len(inbox), INBOX_PER_CYCLE)):
            key, payload, t_rx = inbox.popleft()
            take(key, payload, t_rx)
        if backlog > 0 and last_ns is not None:
            gap_s = (now_ns - last_ns) * 1e-9
            if waiting > 2 + gap_s * self._max_sample_rate_hz:  # more than one sender puts: the unread samples
                self.order.unread(waiting, gap_s)  # may hide a second sender's stream (after a stall, they cannot)
        return ServoIntake.servo(self)

    def mode_requests(self) -> list[tuple[Mode, Sender]]:
        """The oldest few queued mode requests and their senders (a flood of them is taken a few per cycle)."""
        for sample in from_ring(self._mode_ring, COMMAND_READS_PER_CYCLE):
            self._on_mode(sample)
        with self._lock:
            n = min(self._modes_per_cycle, len(self._modes))
            return [self._modes.popleft() for _ in range(n)]

    def reset_requests(self) -> list[tuple[str, Sender]]:
        """The queued reset requests: (note, sender)."""
        for sample in from_ring(self._reset_ring, COMMAND_READS_PER_CYCLE):
            self._on_reset(sample)
        with self._lock:
            out = list(self._resets)
            self._resets.clear()
            self._rebias_taken, self._rebias = self._rebias, False
        return out

    def rebias_requested(self) -> bool:
        """Whether one of the resets the last ``reset_requests`` returned asked for a re-bias."""
        return self._rebias_taken

    def publish_measured(self, payload: bytes) -> None:
        self._publisher.put(payload)

    def close(self) -> None:
        """Withdraw everything; the session itself is closed by its owner."""
        self._closed.set()
        self._drainer.join(1.0)
        for entity in (self._token, self._queryable, self._publisher, self._ring, self._exact, *self._subscribers):
            if entity is None:
                continue
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass
