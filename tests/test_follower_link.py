"""The follower link's receive path on fake Zenoh samples (no network): what a flood or a bad key
can and cannot do to the engaged leader's stream and to another leader's bookkeeping."""

from __future__ import annotations

import pytest

import bridge.follower_link as follower_link
from bridge.follower_link import FOREIGN_LOOK_NS, ZenohFollowerLink
from common.codec import encode_servo
from common.keys import Keys
from common.messages import ServoCr

KEYS = Keys("sher21")


class _Declared:
    def __init__(self, **kw) -> None:
        self.__dict__.update(kw)

    def undeclare(self) -> None:
        pass


class FakeSession:
    def declare_publisher(self, *a, **k):
        return _Declared(put=lambda payload: None)

    def declare_subscriber(self, *a, **k):
        return _Declared()

    def declare_queryable(self, *a, **k):
        return _Declared()

    def liveliness(self):
        return _Declared(declare_token=lambda key: _Declared())


class Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        return self.data


class Sample:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload = key, Payload(data)


def servo(leader: str, seq: int) -> Sample:
    s = ServoCr(leader, 1, seq, 10**9 + seq * 10**6, 10**9, True, 1.0, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3)
    return Sample(KEYS.servo_cr_of(leader), encode_servo(s))


@pytest.fixture
def clock(monkeypatch):
    now = [10**12]
    monkeypatch.setattr(follower_link.time, "monotonic_ns", lambda: now[0])
    return now


def seen(link, leader: str) -> list[int]:
    return [s.seq for (s, _), _t in link.servo() if s.leader == leader]


def test_oversized_junk_on_another_key_does_not_take_the_one_look_per_10_ms(clock):
    """Found by review: junk arriving just before another leader's samples used up the slot."""
    link = ZenohFollowerLink(FakeSession(), KEYS, status=dict)
    link.engaged = "A"
    looked = set()
    for ms in range(200):
        clock[0] += 1_000_000
        link._on_servo(Sample(KEYS.servo_cr_of("junk"), b"\x00" * 2048))
        link._on_servo(servo("B", ms))
        looked.update(seen(link, "B"))
    assert len(looked) >= 200 * 1_000_000 // FOREIGN_LOOK_NS - 1
    assert link.rejections.counts["servo_cr"] == 200  # refused by size, before any copy


def test_another_leaders_unread_samples_are_not_counted_as_lost(clock):
    """Found by review: B's samples dropped unread while A was engaged showed as 89 % loss, and the
    node reports that loss once B engages."""
    link = ZenohFollowerLink(FakeSession(), KEYS, status=dict)
    link.engaged = "A"
    for ms in range(300):
        clock[0] += 1_000_000
        link._on_servo(servo("B", ms))
    link.engaged = None  # A let go: every sample is read again
    for ms in range(300, 400):
        clock[0] += 1_000_000
        link._on_servo(servo("B", ms))
    assert link.loss["B"].lost == 0
    assert link.rejections.counts["foreign_unread"] > 250


def test_a_key_with_a_trailing_newline_is_not_a_leader_stream():
    assert KEYS.leader_of(KEYS.servo_cr_all[:-1] + "A\n", KEYS.root + "/servo_cr") is None
    assert KEYS.leader_of(KEYS.servo_cr_all[:-1] + "A", KEYS.root + "/servo_cr") == "A"
