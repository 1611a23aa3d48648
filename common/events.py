"""What the cores report from a cycle, as typed events.

Each event has a ``kind`` (what happened), a ``cause`` (why, in the vocabulary of the
rejection counters and docs/faults.md: ``conflicting_stream``, ``encoder_frozen``,
``watchdog`` ...), the sentence a person reads (``text``, what the nodes log; ``str(event)``)
and, for a change of the follower's state, the states before and after. Programs and tests
match ``kind`` and ``cause``; only people read ``text``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum


class Kind(StrEnum):
    # the follower's state machine (the values of its events: follower.state_machine.Event)
    ENGAGE = "engage"
    RELEASE = "release"
    TIMEOUT = "timeout"
    FAULT = "fault"
    RESET = "reset"  # the operator's reset took the follower out of fault
    MODE_CHANGE = "mode_change"  # the operator's mode request (out of hold into idle, or idle again)
    # the follower's other reports
    READING_REJECTED = "reading_rejected"  # first refusal of a reading of that kind until the sensor is good again
    ADAPTIVE_ON = "adaptive_on"  # an axis of the adaptive sclera force controller took over (cause: "x" or "y")
    ADAPTIVE_OFF = "adaptive_off"
    QP_FAILED = "qp_failed"  # no answer this cycle: zero joint velocity commanded
    LEADER_REFUSED = "leader_refused"  # another leader holds the engagement
    EPOCH_IGNORED = "epoch_ignored"  # an engage seen too long after it began
    # the leader's
    CLUTCH = "clutch"
    SCALE = "scale"


# causes that are not a reading's rejection kind (those are InvalidInput.kind, e.g. "joints_stale")
LEADER_EPOCH = "leader_epoch"  # engage: a new epoch from the leader
LEADER_RELEASED = "leader_released"  # release: the leader's sample says engaged false
PEDAL = "pedal"  # engage/release: the cooperative pedal
CONFLICTING_STREAM = "conflicting_stream"  # release: two streams claim the engaged leader's id
WATCHDOG = "watchdog"  # timeout: no valid leader sample (or handle wrench) within the watchdog window
STOPPING = "stopping"  # release: the node is shutting down
OUTSIDE = "outside"  # fault: asked from outside the cycle (FollowerCore.fault without a cause)
LOOP_STALL = "loop_stall"  # fault: the node's loop guard found the control loop stalled (CycleInput.fault)
EXCEPTION = "exception"  # fault: the node's control cycle raised
BACKEND = "backend"  # fault: the robot backend reported one
READINGS_REFUSED = "readings_refused"  # fault: a needed reading refused for too many cycles
QP_FAILURES = "qp_failures"  # fault: the QP failed for too many cycles
LIMITS = "limits"  # fault: a computed command was not within the limits
BUTTON = "button"  # the leader's engage button / clutch
DEVICE = "device"  # release: the input device's sample is not a pose (non-finite, or not a rotation)
REQUEST = "request"  # an operator's request: the follower's reset or mode, the leader's scale


@dataclass(frozen=True, slots=True)
class CoreEvent:
    kind: Kind
    cause: str
    text: str
    before: str | None = None  # the follower's state before and after (transitions only)
    after: str | None = None

    def __str__(self) -> str:
        return self.text

    @property
    def level(self) -> int:
        """The logging level a node reports it at."""
        return logging.WARNING if self.kind in (Kind.FAULT, Kind.QP_FAILED) else logging.INFO
