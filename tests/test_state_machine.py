"""The transition table, checked exhaustively against an independent statement of the rules."""

from __future__ import annotations

import itertools

from follower.state_machine import TRANSITIONS, Event, State, accepts_mode_change, transition

IDLE, F, H, X = State.IDLE, State.FOLLOWING, State.HOLD, State.FAULT
# rows: states; columns: engage, release, timeout, fault, reset, mode_change
EXPECTED = {
    IDLE: (F, IDLE, IDLE, X, IDLE, IDLE),
    F: (F, H, H, X, F, F),
    H: (F, H, H, X, H, IDLE),
    X: (X, X, X, X, IDLE, X),
}
ORDER = (Event.ENGAGE, Event.RELEASE, Event.TIMEOUT, Event.FAULT, Event.RESET, Event.MODE_CHANGE)


def test_every_state_event_pair_is_defined_and_as_specified():
    assert set(TRANSITIONS) == set(itertools.product(State, Event))
    for state, row in EXPECTED.items():
        for event, expected in zip(ORDER, row):
            assert transition(state, event) == expected, (state, event)


def test_following_is_entered_only_by_engage():
    for (state, event), after in TRANSITIONS.items():
        if after == F and state != F:
            assert event == Event.ENGAGE


def test_fault_is_left_only_by_reset_and_only_to_idle():
    for event in Event:
        assert transition(X, event) == (IDLE if event == Event.RESET else X)


def test_watchdog_and_clutch_stop_following_and_any_fault_wins():
    for event in (Event.TIMEOUT, Event.RELEASE):
        assert transition(F, event) == H
    for state in State:
        assert transition(state, Event.FAULT) == X


def test_mode_change_is_accepted_only_when_not_engaged():
    assert [s for s in State if accepts_mode_change(s)] == [IDLE, H]
    assert transition(F, Event.MODE_CHANGE) == F


def test_no_sequence_of_events_reaches_following_without_an_engage():
    # Breadth-first over all event sequences of length <= 4 that contain no engage.
    frontier = {IDLE}
    for _ in range(4):
        frontier = {transition(s, e) for s in frontier for e in Event if e != Event.ENGAGE}
        assert F not in frontier
