"""The nodes' status windows: a ring buffer and percentiles from one partition."""

from __future__ import annotations

import numpy as np
import pytest

from common.latency import RingBuffer, order_statistics


def test_order_statistics_and_the_ring_buffer():
    ring = RingBuffer(5)
    for v in range(1, 9):  # 8 values into 5 places: 4..8 kept
        ring.append(float(v))
    assert sorted(ring.values().tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]
    assert ring.ordered().tolist() == [4.0, 5.0, 6.0, 7.0, 8.0] and ring.newest() == 8.0
    assert RingBuffer(3).newest(-1.0) == -1.0
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 50, 2000):
        values = rng.normal(size=n)
        assert order_statistics(values.copy(), (0, 50, 99, 100)) == pytest.approx(
            np.percentile(values, [0, 50, 99, 100]).tolist(), abs=1e-12)  # fmt: skip
