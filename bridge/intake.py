"""What a link does with a sample that arrived, whatever carried it (Zenoh, or the study's
simulated wire): one copy of the rules of docs/protocol.md for both.

``ServoIntake``: the follower's ``servo_cr`` (key, size, decode, the payload's leader against
the key's, loss per leader, the newest sample per leader; while a leader is engaged, other
senders' samples are dropped unread but one per ``FOREIGN_LOOK_NS``; every sample of the
followed stream goes through ``StreamOrder``). ``MeasuredIntake``: the
leader's ``measured`` (decode, loss, the newest kept). A payload is anything with ``len`` and
``to_bytes()`` (a Zenoh ``ZBytes``, or ``Payload`` around bytes): its size is checked before
it is copied out.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Protocol

from bridge.receivers import Newest, NewestPerSender, Rejections
from common.codec import MAX_SERVO_BYTES, decode_measured, decode_servo
from common.errors import InvalidInput
from common.keys import Keys
from common.latency import SequenceLoss
from common.lru import LruDict
from common.messages import Echo, FollowerMeasured, OutOfOrder, ServoCr

FOREIGN_LOOK_NS = 10_000_000  # while a leader is engaged, one other sender's sample per 10 ms is decoded
REORDER_DEPTH = 20  # a followed stream's sample may arrive this many seq numbers below the newest (20 ms at 1 kHz)


class StreamOrder:
    """Every sample of the followed stream (leader id, epoch), in arrival order, which the core
    (taking the newest sample per cycle) cannot see; it counts those that one sender cannot
    have put. A leader never reuses a seq in an epoch, so a seq seen before with other content
    is another sender's; a sample more than ``REORDER_DEPTH`` seq numbers below the newest is
    too (Zenoh keeps one sender's order over a link), and so is a sample of an older epoch of
    that id once more than ``REORDER_DEPTH`` of the followed stream's have arrived (one sender
    never goes back to an older epoch). Such a sender may be a mimic that copies the id, epoch
    and start and stays a few samples ahead of the real leader, or one that begins a newer
    epoch under its id: the core, following it, would see the real samples as merely stale
    or old. A reordered sample within the depth, and a byte-identical copy (a second route),
    are one sender's and are not counted. Thread-safe: ``add`` runs on the transport's
    threads, ``follow`` and ``report`` on the node's."""

    def __init__(self, depth: int = REORDER_DEPTH) -> None:
        self.depth = depth
        self._lock = threading.Lock()
        self._stream: tuple[str, int] | None = None
        self._count = 0
        self._newest: ServoCr | None = None  # the newest sample counted
        self._why = ""  # and why
        self._unread = False  # the newest count is of samples dropped unread (``unread``)
        self._report: OutOfOrder | None = None
        self._max_seq = -1
        self._arrivals = 0  # samples of the followed stream taken since it began to be followed
        self._recent: OrderedDict[int, ServoCr] = OrderedDict()  # seq -> sample, within depth of the newest

    def follow(self, stream: tuple[str, int] | None) -> None:
        """The stream the core follows now (None: none); a new one starts from nothing."""
        if stream == self._stream:
            return
        with self._lock:
            self._stream, self._count, self._newest, self._max_seq = stream, 0, None, -1
            self._arrivals, self._unread = 0, False
            self._recent.clear()
            self._report = None

    def add(self, s: ServoCr) -> None:
        stream = self._stream
        if stream is None or s.leader != stream[0] or s.epoch > stream[1]:
            return
        with self._lock:
            if self._stream != stream:  # the node followed another stream meanwhile
                return
            if s.epoch < stream[1]:  # an older epoch of the followed id
                if self._arrivals > self.depth:
                    self._count, self._newest = self._count + 1, s
                    self._why = (f"it is of epoch {s.epoch}, older than the followed one, {self._arrivals} samples "
                                 "after that one began (one sender never goes back to an older epoch)")  # fmt: skip
                return
            self._arrivals += 1
            recent = self._recent
            seen = recent.get(s.seq)
            if seen is not None:
                if seen != s:
                    self._count, self._newest, self._why = self._count + 1, s, "it came before with other content"
                return
            if s.seq < self._max_seq - self.depth:
                self._count, self._newest = self._count + 1, s
                self._why = f"it is {self._max_seq - s.seq} below the newest seq seen ({self._max_seq})"
                return
            recent[s.seq] = s
            if s.seq > self._max_seq:
                self._max_seq = s.seq
                floor = s.seq - self.depth
                while recent:  # insertion order is seq order but for reordered samples: at most 2 x depth kept
                    first = next(iter(recent))
                    if first >= floor:
                        break
                    del recent[first]

    def unread(self, waiting: int, gap_s: float) -> None:
        """More samples came on the followed id's key since the last cycle than one sender may put in
        that time, and the oldest of them were dropped unread (``bridge.follower_link``): they cannot
        be checked, so they count as another sender's (found by review: a mimic that buried each real
        sample under copies of its own was never seen here, and the core followed it)."""
        with self._lock:
            if self._stream is None:
                return
            self._count += 1
            self._why = (f"{waiting} samples came on its key within {1e3 * gap_s:.1f} ms, more than one sender may "
                         "put (security.max_sample_rate_hz), and the oldest were dropped unread")  # fmt: skip
            self._unread = True

    def report(self) -> OutOfOrder | None:
        """The followed stream's count so far (None while nothing is followed); the same
        object while nothing changed (the node asks every cycle)."""
        with self._lock:
            stream, newest, count = self._stream, self._newest, self._count
            cached = self._report  # (follow() drops it for a new stream)
            if stream is None:
                return None
            if cached is not None and cached.count == count:
                return cached
            if self._unread:  # the other sender's samples were not read: no seq or time of theirs to name
                self._unread = False
                self._report = OutOfOrder(stream[0], stream[1], count, -1, 0, self._why)
            elif newest is None:
                self._report = OutOfOrder(stream[0], stream[1], 0, -1, 0, "")
            else:
                self._report = OutOfOrder(stream[0], stream[1], count, newest.seq, newest.t, self._why)
            return self._report


class PayloadLike(Protocol):
    def __len__(self) -> int: ...

    def to_bytes(self) -> bytes: ...


class Payload(bytes):
    """Bytes as a Zenoh payload looks (``to_bytes``), for links that carry bytes themselves."""

    def to_bytes(self) -> bytes:
        return bytes(self)


class ServoIntake:
    """The follower link's ``servo_cr`` rules; ``engaged`` is set by the node every cycle (its
    ring and loss counter are never dropped), ``servo()`` is what the loop takes."""

    def __init__(self, keys: Keys, rejections: Rejections, max_senders: int = 16) -> None:
        self.keys = keys
        self.rejections = rejections
        self.engaged: str | None = None
        self.order = StreamOrder()  # the node tells it the followed stream every cycle
        self._servo: NewestPerSender[tuple[ServoCr, Echo | None]] = NewestPerSender(max_senders, lambda: self.engaged)
        self._servo_prefix = keys.root + "/servo_cr"
        self._t_foreign = -FOREIGN_LOOK_NS  # when another sender's sample was last looked at (ns)
        # per leader, counted on every sample received
        self.loss: LruDict[str, SequenceLoss] = LruDict(max_senders, lambda: self.engaged)

    def take_servo(self, key: str, payload: PayloadLike, t_rx: int) -> None:
        """A sample put on ``key``, received at ``t_rx`` (ns, the node's clock)."""
        leader = self.keys.leader_of(key, self._servo_prefix)
        if leader is None:
            self.rejections.add("servo_cr_key", f"rejected servo_cr on key {key[:120]!r}: not servo_cr/<leader id>")
            return
        if len(payload) > MAX_SERVO_BYTES:  # before copying it out of Zenoh's buffer
            self.rejections.tally("servo_cr", lambda: f"rejected servo_cr: payload of {len(payload)} bytes")
            return
        engaged = self.engaged
        foreign = engaged is not None and leader != engaged
        if foreign:  # another sender while a leader is engaged: the core only counts and refuses it, so a
            if t_rx - self._t_foreign < FOREIGN_LOOK_NS:  # flood costs the loop a key comparison per sample
                self.rejections.tally("foreign_unread", lambda: f"servo_cr from {leader!r} while {engaged!r} is "
                                      "engaged: dropped unread (one such sample per 10 ms is looked at)")  # fmt: skip
                return
            self._t_foreign = t_rx
        try:
            servo, echo = decode_servo(payload.to_bytes())
        except InvalidInput as exc:
            self.rejections.add(exc.kind, str(exc))
            return
        except Exception as exc:  # never let a payload kill the callback thread
            self.rejections.add("servo_cr", f"rejected servo_cr: {exc!r}")
            return
        if servo.leader != leader:
            self.rejections.add(
                "leader_mismatch", f"rejected servo_cr on {key!r}: its payload names leader {servo.leader!r}"
            )
            return
        if not foreign:
            self.order.add(servo)
        loss = self.loss.get(leader)
        if loss is None:  # one counter per leader even if two transports' threads get here at once
            loss = self.loss.setdefault(leader, SequenceLoss(2000))
        if foreign:  # most of its samples went unread: not lost on the way
            loss.resync(servo.seq)
        else:
            loss.add(servo.seq)
        self._servo.put(leader, (servo, echo), t_rx)

    def servo(self) -> tuple[tuple[tuple[ServoCr, Echo | None], int], ...]:
        """The newest sample of each leader heard, with its receive time (ns)."""
        return self._servo.snapshot()

    def follow(self, stream: tuple[str, int] | None) -> None:
        """The node, every cycle: the stream (leader id, epoch) its core follows, or None."""
        self.engaged = None if stream is None else stream[0]
        self.order.follow(stream)

    def out_of_order(self) -> OutOfOrder | None:
        return self.order.report()


class MeasuredIntake:
    """The leader link's ``measured`` rules: ``newest`` holds the newest sample taken,
    ``loss`` counts the follower's stream on every sample."""

    def __init__(self, rejections: Rejections) -> None:
        self.rejections = rejections
        self.newest: Newest[FollowerMeasured] = Newest()
        self.loss = SequenceLoss(2000)

    def take_measured(self, payload: PayloadLike, t_rx: int, resync: bool = False) -> bool:
        """Decode and keep a sample (whether it was valid); ``resync``: others were dropped unread
        around it, so no gap in the sequence counts as lost."""
        try:
            measured = decode_measured(payload.to_bytes())
        except InvalidInput as exc:
            self.rejections.add(exc.kind, str(exc))
            return False
        except Exception as exc:
            self.rejections.add("measured", f"rejected measured: {exc!r}")
            return False
        if resync:
            self.loss.resync(measured.seq)
        else:
            self.loss.add(measured.seq)
        self.newest.put(measured, t_rx)
        return True
