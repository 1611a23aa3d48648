"""``measured`` carries the rejections table when it changes and at 10 Hz, not every cycle.

A consumer that keeps the last table it received has, at every sample, the table of that
sample: its total is the sample's ``rejected`` (sent every cycle)."""

from __future__ import annotations

from common.codec import decode_measured, encode_measured
from common.config import load_config
from common.modes import Mode
from follower.node import REJECTS_PERIOD_S
from study.rigs import NodeRig


def test_the_table_comes_on_change_and_at_ten_hertz_and_a_consumer_always_has_the_current_one():
    rig = NodeRig(load_config(), Mode.ADAPTIVE_TELEOPERATION)
    seen = []
    for k in range(1500):
        if k in (700, 701, 1100):  # another publisher's bad samples, two in a row, then one more later
            rig.wire.put(rig.wire.keys.servo_cr_of("intruder"), b"\xc1")
        rig.step()
        seen.append(decode_measured(encode_measured(rig.follower.last_measured)))  # as a consumer receives it
    carried = [i for i, m in enumerate(seen) if m.rejects is not None]
    assert carried[0] == 0  # the first sample has it
    period = round(REJECTS_PERIOD_S / rig.config.control.dt)
    gaps_s = [(seen[b].t - seen[a].t) * 1e-9 for a, b in zip(carried, carried[1:])]
    assert max(gaps_s) <= REJECTS_PERIOD_S + 1.5 * rig.config.control.dt  # the first cycle at or past 100 ms
    assert len(carried) <= len(seen) / period + 10  # at 10 Hz, plus the changes: not every cycle
    table = None
    for m in seen:
        table = m.rejects if m.rejects is not None else table
        assert sum(table.values()) == m.rejected
    assert sum(v for kind, v in table.items() if kind.startswith("wire:")) == 3  # (one unread: a rate limit)
    first = next(i for i, m in enumerate(seen) if m.rejected)
    assert seen[first].rejects == {**seen[first].rejects, "wire:servo_cr": 1}  # carried by the first sample after


def test_the_last_sample_of_a_stopping_follower_carries_the_table():
    rig = NodeRig(load_config(), Mode.ADAPTIVE_TELEOPERATION)
    for _ in range(300):
        rig.step()
    sent = []
    rig.follower.link.publish_measured = sent.append
    rig.follower.shutdown()
    assert decode_measured(sent[-1]).rejects is not None
