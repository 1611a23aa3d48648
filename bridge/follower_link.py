"""The follower's side of the wire over Zenoh (keys and rules: docs/protocol.md).

Subscribes ``servo_cr`` (decoded and validated in the callback, newest per leader kept: an
older (epoch, seq) never displaces a newer one, it is counted as ``old_epoch`` or
``stale_seq``) and
``follower/mode`` and ``follower/reset`` (queued); publishes ``measured`` with the control QoS; answers the
``status/follower`` queryable with JSON; holds the ``alive/follower`` liveliness token.
A payload that fails validation is dropped, counted by kind and logged once per kind.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable

import zenoh

from bridge.receivers import NewestPerSender, Rejections
from bridge.session import CONTROL_QOS
from common.codec import decode_mode, decode_reset, decode_servo
from common.errors import InvalidInput
from common.keys import Keys
from common.latency import SequenceLoss
from common.messages import Echo, ServoCr
from common.modes import Mode

log = logging.getLogger("sher.follower")


def _order(item: tuple[ServoCr, Echo | None]) -> tuple[int, int]:
    return item[0].epoch, item[0].seq


class ZenohFollowerLink:
    def __init__(self, session: zenoh.Session, keys: Keys, status: Callable[[], dict]) -> None:
        self.session = session
        self.keys = keys
        self.rejections = Rejections(log)
        self._servo: NewestPerSender[tuple[ServoCr, Echo | None]] = NewestPerSender()
        self._modes: deque[Mode] = deque(maxlen=8)
        self._resets: deque[str] = deque(maxlen=4)
        self._status = status
        self._lock = threading.Lock()
        self.loss: dict[str, SequenceLoss] = {}  # per leader, counted on every sample received
        self._publisher = session.declare_publisher(keys.measured, **CONTROL_QOS)
        self._subscribers = [
            session.declare_subscriber(keys.servo_cr, self._on_servo),
            session.declare_subscriber(keys.follower_mode, self._on_mode),
            session.declare_subscriber(keys.follower_reset, self._on_reset),
        ]
        self._queryable = session.declare_queryable(keys.status_follower, self._on_status)
        self._token = session.liveliness().declare_token(keys.alive_follower)  # keep a reference

    # Zenoh threads -------------------------------------------------------------
    def _on_servo(self, sample: zenoh.Sample) -> None:
        t_rx = time.monotonic_ns()
        try:
            servo, echo = decode_servo(sample.payload.to_bytes())
        except InvalidInput as exc:
            self.rejections.add(exc.kind, str(exc))
            return
        except Exception as exc:  # never let a payload kill the callback thread
            self.rejections.add("servo_cr", f"rejected servo_cr: {exc!r}")
            return
        loss = self.loss.get(servo.leader)
        if loss is None:
            if len(self.loss) >= 16:
                self.loss.pop(next(iter(self.loss)))
            loss = self.loss[servo.leader] = SequenceLoss(2000)
        loss.add(servo.seq)
        held = self._servo.put_if_newer(servo.leader, (servo, echo), t_rx, _order)
        if held is not None:
            kind = "old_epoch" if servo.epoch < held[0].epoch else "stale_seq"
            self.rejections.add(
                kind,
                f"rejected servo_cr: {kind.replace('_', ' ')} from leader {servo.leader!r} "
                f"(epoch {servo.epoch}, seq {servo.seq}) behind the newest sample held",
            )

    def _on_mode(self, sample: zenoh.Sample) -> None:
        try:
            mode = decode_mode(sample.payload.to_bytes())
        except InvalidInput as exc:
            self.rejections.add(exc.kind, str(exc))
            return
        with self._lock:
            self._modes.append(mode)

    def _on_reset(self, sample: zenoh.Sample) -> None:
        try:
            note = decode_reset(sample.payload.to_bytes())
        except InvalidInput as exc:
            self.rejections.add(exc.kind, str(exc))
            return
        with self._lock:
            self._resets.append(note)

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            body = json.dumps(self._status(), default=str, allow_nan=True)
        except Exception as exc:  # report rather than leave the querier waiting
            body = json.dumps({"role": "follower", "error": f"status failed: {exc!r}"})
        query.reply(self.keys.status_follower, body, encoding=zenoh.Encoding.APPLICATION_JSON)

    # control loop --------------------------------------------------------------
    def servo(self) -> tuple[tuple[tuple[ServoCr, Echo | None], int], ...]:
        return self._servo.snapshot()

    def mode_requests(self) -> list[Mode]:
        with self._lock:
            out = list(self._modes)
            self._modes.clear()
        return out

    def reset_requests(self) -> list[str]:
        with self._lock:
            out = list(self._resets)
            self._resets.clear()
        return out

    def publish_measured(self, payload: bytes) -> None:
        self._publisher.put(payload)

    def close(self) -> None:
        """Withdraw everything; the session itself is closed by its owner."""
        for entity in (self._token, self._queryable, self._publisher, *self._subscribers):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass
