"""The follower core against a second stream under the engaged leader's id, in virtual time:
a hijack (seq + 10^9 with the copied id, epoch and t0) holds instead of steering the tip; a
lockout packet (epoch 2^53, engaged or not) keeps the real leader out for no longer than the
watchdog window; cp jumps are refused; the engaged leader's ring and tables survive a flood
of other ids."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bridge.intake import REORDER_DEPTH
from bridge.receivers import NewestPerSender
from common.events import CONFLICTING_STREAM, Kind
from common.lru import LruDict
from common.messages import MAX_EPOCH
from common.modes import Mode
from sim.scripted import ScriptedLeader
from tests.helpers import line, rig, run_leader, tip

SLOW = line(np.array([1e-3, 0.0, 0.0]), 2.0)  # 0.5 mm/s along x


def following(leader_id="L1", epoch=1000):
    r = rig(Mode.TELEOPERATION)
    leader = ScriptedLeader(SLOW, engage_at=0.0, leader_id=leader_id, epoch=epoch)
    run_leader(r, leader, 0.2)
    assert r.core.state.value == "following" and r.core.leader == leader_id
    return r, leader


def events_of(outs) -> list[str]:
    return [e.text for o in outs for e in o.events]


def conflicts_of(outs) -> list[str]:
    """The holds for two streams under one leader id (their sentences)."""
    return [e.text for o in outs for e in o.events if e.kind == Kind.RELEASE and e.cause == CONFLICTING_STREAM]


def test_a_hijack_with_the_copied_id_and_epoch_holds_and_names_both_streams():
    r, leader = following()
    real = leader.sample(r.world.t)
    y0 = tip(r)[1]
    outs = []
    for k in range(1500):  # 1.5 s: the attacker's sample after each real one, 4 mm along y
        s = leader.sample(r.world.t)
        r.receive(s)
        attack = replace(s, seq=real.seq + 10**9 + k, cp=(s.cp[0], s.cp[1] + 0.004, s.cp[2]))
        outs.append(r.cycle(attack))
    assert outs[0].state.value == "hold"
    assert all(o.state.value == "hold" for o in outs)
    conflict = [e for e in conflicts_of(outs) if "leader 'L1'" in e]
    assert conflict and "seq advanced by" in conflict[0] and f"seq {real.seq + 10**9}" in conflict[0]
    assert abs(tip(r)[1] - y0) < 1e-5  # the attacker wanted 4 mm
    assert r.core.rejected["conflicting_stream"] >= 1


def test_a_hijack_with_a_later_send_time_and_an_older_seq_holds():
    r, leader = following()
    s = leader.sample(r.world.t)
    r.cycle(s)
    out = r.cycle(replace(s, seq=s.seq - 5, t=s.t + 1_000_000, cp=(0.0, 0.004, 0.0)))
    assert out.state.value == "hold" and "an older seq with a later send time" in " ".join(conflicts_of([out]))


@pytest.mark.parametrize("lead, ahead_ms", [(1, 2.0), (2, 4.0), (20, 30.0), (21, 30.0), (400, 45.0)])
def test_a_mimic_that_stays_ahead_of_the_real_leader_holds_and_names_both_streams(lead, ahead_ms):
    """The copied id, epoch and start, a seq ``lead`` ahead and a send time ``ahead_ms`` ahead
    (within the clock slack, and later than the real sample of the same seq: no sample of
    either stream is implausible on its own). The core takes the newest sample: here always
    the mimic's (the real ones, when it sees them, only look stale)."""
    r, leader = following()
    y0 = tip(r)[1]
    outs = []
    for k in range(1000):  # 1 s: every real sample arrives, the mimic's right after it, steering 4 mm along y
        s = leader.sample(r.world.t)
        r.receive(s)
        mimic = replace(s, seq=s.seq + lead, t=s.t + int(ahead_ms * 1e6), cp=(s.cp[0], s.cp[1] + 4e-6 * k, s.cp[2]))
        outs.append(r.cycle(mimic))
        if outs[-1].state.value != "following":
            break
    assert r.core.state.value == "hold"
    assert len(outs) <= lead + 2  # at the latest when the real leader reaches the mimic's first seq
    conflict = [e for e in conflicts_of(outs) if "leader 'L1'" in e]
    assert conflict and "epoch 1000" in conflict[0], events_of(outs)
    assert abs(tip(r)[1] - y0) < 0.2e-3  # the mimic wanted 4 mm
    assert r.core.rejected["conflicting_stream"] == 1


@pytest.mark.parametrize("epochs, ahead_ms", [(1, 0.5), (1, 40.0), (1, 3.6e6), (10**6, 40.0), (10**6, 3.6e6)])
def test_a_mimic_that_begins_a_newer_epoch_under_the_engaged_id_holds(epochs, ahead_ms):
    """It starts epoch + ``epochs`` at a send time ``ahead_ms`` ahead, and its samples always
    arrive last: the core, taking the newest, would follow it and see none of the real ones,
    which the link still sees (of an older epoch: one sender never goes back to one)."""
    r, leader = following()
    y0 = tip(r)[1]
    ahead = int(ahead_ms * 1e6)
    first = leader.sample(r.world.t)
    outs = []
    for k in range(500):
        s = leader.sample(r.world.t)
        r.receive(s)
        mimic = replace(s, epoch=s.epoch + epochs, seq=k + 1, t=s.t + ahead, t0=first.t + ahead,
                        cp=(0.0, 4e-6 * k, 0.0))  # fmt: skip
        outs.append(r.cycle(mimic))
        if r.core.state.value != "following":
            break
    assert r.core.state.value == "hold", [e for e in events_of(outs)]
    assert len(outs) <= REORDER_DEPTH + 3
    assert any("leader 'L1'" in e for e in conflicts_of(outs))
    assert abs(tip(r)[1] - y0) < 0.2e-3  # the mimic wanted 2 mm


def test_a_late_sample_of_the_previous_epoch_after_a_genuine_re_engage_is_no_second_stream():
    r, leader = following()
    old = [leader.sample(r.world.t + k * r.dt) for k in range(3)]
    again = ScriptedLeader(SLOW, engage_at=r.world.t, leader_id="L1", epoch=leader.epoch + 1)
    outs = [r.cycle(again.sample(r.world.t)) for _ in range(REORDER_DEPTH)]
    outs += [r.cycle(s) for s in old]  # still within the depth of the new epoch's start
    outs += [r.cycle(again.sample(r.world.t)) for _ in range(100)]
    assert r.core.state.value == "following" and r.core._tracker.epoch == again.epoch, events_of(outs)
    assert r.core.rejected["conflicting_stream"] == 0


def test_reordered_and_duplicated_samples_of_one_sender_are_not_a_second_stream():
    """Blocks of 20 samples arriving reversed (the reorder depth), every one twice: the
    cumulative increments lose no motion, and nothing is taken for another sender."""
    r, leader = following()
    x0 = tip(r)[0]
    samples = [leader.sample(r.world.t + k * r.dt) for k in range(200)]
    order = [s for i in range(0, 200, 20) for s in reversed(samples[i : i + 20]) for _ in range(2)]
    outs = [r.cycle(s) for s in order]
    assert all(o.state.value == "following" for o in outs), [e for e in events_of(outs)][:2]
    run_leader(r, leader, 0.3)
    assert r.core.state.value == "following" and r.core.rejected["conflicting_stream"] == 0
    assert tip(r)[0] - x0 > 0.1e-3  # it followed the leader's 0.5 mm/s along x


def test_the_same_epoch_with_another_start_or_a_new_epoch_begun_in_the_past_holds():
    for change in (dict(t0=123), dict(epoch=5000, t0=1)):
        r, leader = following()
        s = leader.sample(r.world.t)
        out = r.cycle(replace(s, seq=s.seq + 1, **change))
        assert out.state.value == "hold", change
        assert conflicts_of([out])


def test_a_send_time_far_ahead_of_its_arrival_holds():
    r, leader = following()
    s = leader.sample(r.world.t)
    out = r.cycle(replace(s, t=s.t + 10**12))  # 1000 s ahead of its arrival
    assert out.state.value == "hold" and "ahead of what the stream" in " ".join(conflicts_of([out]))


def test_one_not_engaged_packet_with_the_largest_epoch_locks_no_one_out():
    r, leader = following()
    lockout = replace(leader.sample(r.world.t), epoch=MAX_EPOCH, seq=2**62, t=1, t0=1, engaged=False)
    run_leader(r, leader, 0.05, deliver=lambda k, s: lockout if k == 0 else s)
    assert r.core.state.value == "following"  # not engaged: it changes nothing
    # the leader clutches and re-engages with a new epoch, far below the packet's
    leader.release_at = r.world.t
    run_leader(r, leader, 0.02)
    assert r.core.state.value == "hold"
    again = ScriptedLeader(SLOW, engage_at=r.world.t, leader_id="L1", epoch=leader.epoch + 1)
    run_leader(r, again, 0.01)
    assert r.core.state.value == "following" and r.core.leader == "L1"


def test_an_engaged_packet_with_the_largest_epoch_keeps_the_leader_out_only_for_the_watchdog_window():
    r = rig(Mode.TELEOPERATION)
    watchdog = r.core.config.control.watchdog_ms * 1e-3
    t_attack = r.world.t
    packet = ScriptedLeader(SLOW, engage_at=t_attack, leader_id="L1", epoch=MAX_EPOCH).sample(t_attack)
    r.cycle(packet)
    assert r.core.state.value == "following"  # without TLS anyone may command (docs/security.md) ...
    # ... but the real L1, restarted with a fresh (smaller) epoch, is back within the window
    engaged_at = None
    for attempt in range(10):
        real = ScriptedLeader(SLOW, engage_at=r.world.t, leader_id="L1", epoch=1000 + attempt)
        for _ in range(20):
            r.cycle(real.sample(r.world.t))
            if r.core.state.value == "following" and r.core._tracker.epoch == real.epoch:
                engaged_at = r.world.t
                break
        if engaged_at is not None:
            break
    assert engaged_at is not None and engaged_at - t_attack <= watchdog + 0.025  # + one re-engage attempt


def test_a_cp_jump_is_refused_and_counted_and_following_goes_on():
    r, leader = following()
    p0 = tip(r)
    jump = True

    def deliver(k, s):
        nonlocal jump
        if k == 0:
            return replace(s, cp=(s.cp[0], s.cp[1] + 0.005, s.cp[2]))  # 5 mm in one sample
        return s

    run_leader(r, leader, 0.1, deliver=deliver)
    assert r.core.rejected["cp_jump"] == 1
    assert r.core.state.value == "following"
    assert abs(tip(r)[1] - p0[1]) < 1e-5


def test_an_epoch_that_begins_away_from_zero_motion_is_not_engaged():
    r = rig(Mode.TELEOPERATION)
    s = ScriptedLeader(lambda t: np.array([0.0, 0.005, 0.0]), engage_at=0.0, leader_id="L1").sample(0.0)
    out = r.cycle(s)
    assert out.state.value == "idle" and r.core.rejected["cp_jump"] == 1


def test_the_engaged_leader_is_never_evicted_by_a_flood_of_ids():
    engaged = "L1"
    ring: NewestPerSender[str] = NewestPerSender(16, lambda: engaged)
    ring.put(engaged, "real", 0)
    table: LruDict[str, int] = LruDict(16, lambda: engaged)
    table[engaged] = 1
    for i in range(100_000):
        ring.put(f"x{i}", "flood", i + 1)
        table[f"x{i}"] = i
    assert len(ring) == 16 and ("real", 0) in ring.snapshot()
    assert len(table) == 16 and table.peek(engaged) == 1 and table.dropped == 100_000 - 15


def test_the_core_tables_stay_bounded_under_many_leader_ids():
    r, leader = following()
    for i in range(2000):
        s = ScriptedLeader(SLOW, engage_at=r.world.t, leader_id=f"x{i}", epoch=1).sample(r.world.t)
        r.receive(s)
        if i % 100 == 0:
            r.cycle(leader.sample(r.world.t))
    r.cycle(leader.sample(r.world.t))
    assert len(r.core._engaged_epochs) <= 16 and len(r.core._last_seen) <= 16
    assert r.core.state.value == "following" and r.core.leader == "L1"
