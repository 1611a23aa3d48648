"""The follower's operating state machine, as an explicit transition table.

States (CRTK-like): ``idle`` enabled, not following; ``following`` user motion is applied;
``hold`` user motion stopped by the watchdog or a clutch, waiting for a new engage;
``fault`` nothing moves until the fault is reset.

Events: ``engage`` (a new epoch from the leader, or the cooperative pedal pressed),
``release`` (clutch / disengage / pedal released), ``timeout`` (watchdog), ``fault``,
``reset`` (operator clears a fault), ``mode_change`` (accepted only when not following).
"""

from __future__ import annotations

from enum import StrEnum


class State(StrEnum):
    IDLE = "idle"
    FOLLOWING = "following"
    HOLD = "hold"
    FAULT = "fault"


class Event(StrEnum):
    ENGAGE = "engage"
    RELEASE = "release"
    TIMEOUT = "timeout"
    FAULT = "fault"
    RESET = "reset"
    MODE_CHANGE = "mode_change"


S, E = State, Event

#: Every (state, event) pair has an entry; the test suite checks the table exhaustively.
TRANSITIONS: dict[tuple[State, Event], State] = {
    (S.IDLE, E.ENGAGE): S.FOLLOWING,
    (S.IDLE, E.RELEASE): S.IDLE,
    (S.IDLE, E.TIMEOUT): S.IDLE,
    (S.IDLE, E.FAULT): S.FAULT,
    (S.IDLE, E.RESET): S.IDLE,
    (S.IDLE, E.MODE_CHANGE): S.IDLE,
    (S.FOLLOWING, E.ENGAGE): S.FOLLOWING,  # a new epoch while following re-anchors
    (S.FOLLOWING, E.RELEASE): S.HOLD,
    (S.FOLLOWING, E.TIMEOUT): S.HOLD,
    (S.FOLLOWING, E.FAULT): S.FAULT,
    (S.FOLLOWING, E.RESET): S.FOLLOWING,
    (S.FOLLOWING, E.MODE_CHANGE): S.FOLLOWING,  # refused while engaged
    (S.HOLD, E.ENGAGE): S.FOLLOWING,
    (S.HOLD, E.RELEASE): S.HOLD,
    (S.HOLD, E.TIMEOUT): S.HOLD,
    (S.HOLD, E.FAULT): S.FAULT,
    (S.HOLD, E.RESET): S.HOLD,
    (S.HOLD, E.MODE_CHANGE): S.IDLE,
    (S.FAULT, E.ENGAGE): S.FAULT,
    (S.FAULT, E.RELEASE): S.FAULT,
    (S.FAULT, E.TIMEOUT): S.FAULT,
    (S.FAULT, E.FAULT): S.FAULT,
    (S.FAULT, E.RESET): S.IDLE,
    (S.FAULT, E.MODE_CHANGE): S.FAULT,  # refused in fault: reset first
}


def transition(state: State, event: Event) -> State:
    """The state after ``event`` in ``state``."""
    return TRANSITIONS[(state, event)]


def accepts_mode_change(state: State) -> bool:
    """A mode change is taken only while not engaged and not faulted."""
    return state in (State.IDLE, State.HOLD)
