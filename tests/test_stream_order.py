"""``bridge.intake.StreamOrder``: what the follower's link counts of the followed stream, on
every sample (the core sees the newest per cycle): a seq that came before with other content,
or one deeper than ``REORDER_DEPTH`` below the newest, and nothing else."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from bridge.intake import REORDER_DEPTH, StreamOrder
from common.messages import ServoCr


def sample(seq: int, leader: str = "L1", epoch: int = 7, y: float = 0.0) -> ServoCr:
    z = (0.0, 0.0, 0.0)
    return ServoCr(leader, epoch, seq, 1_000_000 * seq, 0, True, 1.0, z, z, (0.0, y, 0.0), z)


def test_only_the_followed_stream_is_counted_and_a_new_one_starts_from_nothing():
    order = StreamOrder()
    assert order.report() is None
    order.add(sample(5))
    order.add(replace(sample(5), t=1))  # not followed yet: nothing is looked at
    order.follow(("L1", 7))
    for seq in (10, 11, 12):
        order.add(sample(seq))
    order.add(sample(11, leader="L2"))  # another id, another epoch: not this stream
    order.add(sample(11, epoch=8, y=1e-3))
    assert order.report().count == 0
    order.add(sample(11, y=1e-3))
    report = order.report()
    assert (report.leader, report.epoch, report.count, report.seq) == ("L1", 7, 1, 11)
    assert "other content" in report.why
    order.follow(("L1", 8))
    assert order.report().count == 0


def test_reordering_within_the_depth_and_identical_copies_are_one_sender():
    order = StreamOrder()
    order.follow(("L1", 7))
    rng = np.random.default_rng(1)
    seqs = np.arange(1, 5001)
    for start in range(0, 5000, REORDER_DEPTH):  # each block shuffled: at most depth - 1 below the newest
        block = seqs[start : start + REORDER_DEPTH].copy()
        rng.shuffle(block)
        for seq in block:
            order.add(sample(int(seq)))
            order.add(sample(int(seq)))  # a second route
    assert order.report().count == 0


def test_a_sample_deeper_than_the_depth_is_counted_and_says_how_deep():
    order = StreamOrder()
    order.follow(("L1", 7))
    order.add(sample(100))
    order.add(sample(100 - REORDER_DEPTH))  # just within
    assert order.report().count == 0
    order.add(sample(99 - REORDER_DEPTH))
    report = order.report()
    assert report.count == 1 and f"{REORDER_DEPTH + 1} below the newest seq seen (100)" in report.why


def test_its_memory_stays_bounded_whatever_is_put():
    order = StreamOrder()
    order.follow(("L1", 7))
    rng = np.random.default_rng(2)
    newest = 0
    for _ in range(50_000):
        newest += int(rng.integers(0, 3))
        order.add(sample(max(0, int(newest - rng.integers(0, 3 * REORDER_DEPTH)))))
        assert len(order._recent) <= 2 * REORDER_DEPTH + 2
