"""Bounded under flood: while a leader is engaged, 24,000 sender ids and 1000 puts/s of
60 KiB are sent to the follower (Zenoh drops the 60 KiB ones, above the shipped
``max_message_size``, before any callback). Its per-sender tables stay at their bound, its memory does not grow
with the ids, it keeps following, and its deadline-miss rate stays within twice that of a run
without the flood reaching it, plus an allowance of 1.5 % of the cycles (see the assertion).
Found before the fix: 781 misses in 6547 cycles against 14 in 7968 without the flood (every foreign sample was
decoded on a Zenoh thread, taking the interpreter lock from the loop).

The flood comes from this test's process, which shares the 2 cores with two real-time nodes and
whatever else runs: the slices without it send the very same flood to another robot's keys, which
no one subscribes to, so that the sender's own CPU use is the same in both. ``SLICES`` of each
alternate, each for at least ``SLICE_S`` and until its share of the ``IDS`` ids is sent; the
rates of all are compared."""

from __future__ import annotations

import contextlib
import threading
import time

import msgpack
import pytest
import zenoh

from tests.processes import Procs, Watcher, free_port, status, wait_until, zenoh_config

pytestmark = [pytest.mark.network, pytest.mark.slow]

SLICES = 4  # each of quiet and flood, alternating
SLICE_S = 2.0  # at least, and until the slice's ids are sent
IDS = 24_000  # sender ids in the flood (the tables' bound is 16; tests/test_identity.py fills one with 100,000)
BIG_SESSIONS = 4


def rss_kib(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def misses_and_cycles(session) -> tuple[int, int]:
    loop = status(session, timeout_s=5.0)["follower"]["loop"]
    return loop["deadline_misses"], loop["cycles"]


def test_a_flood_of_ids_and_large_payloads_leaves_the_follower_bounded_and_following(tmp_path):
    procs = Procs(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        follower = procs.start("follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation",
                               name="follower")  # fmt: skip
        procs.start("leader", "--device", "sim", "--leader-id", "L1", "--listen", "tcp/127.0.0.1:0",
                    "--connect", endpoint, "--no-multicast", "--set", "sim.operator.task=line",
                    "--set", "sim.operator.line_speed_m_s=0.0005", name="leader")  # fmt: skip
        # several sessions, as an attacker may: a fragmented 60 KiB put waits for room in its session's queue
        # (about 300 a second get out of one), which would also hold back the ids' puts behind it
        with contextlib.ExitStack() as stack:
            s = stack.enter_context(zenoh.open(zenoh_config(connect=[endpoint])))
            bigs = [stack.enter_context(zenoh.open(zenoh_config(connect=[endpoint]))) for _ in range(BIG_SESSIONS)]
            watch = Watcher(s)
            wait_until(lambda: (m := watch.last()) is not None and m["state"] == "following", 60, "following")
            time.sleep(1.0)
            small = [None]

            def window(root: str, first: int, ids: int) -> dict:
                m0, c0 = misses_and_cycles(s)
                t_start = time.monotonic()
                sent, big_sent, done = 0, [0] * BIG_SESSIONS, threading.Event()

                def large(k: int) -> None:  # 1000 puts/s of 60 KiB in all, or as many as Zenoh lets out
                    big = b"\x00" * (60 * 1024)
                    next_big = time.monotonic()
                    while not done.is_set():
                        if time.monotonic() >= next_big:
                            bigs[k].put(f"{root}/servo_cr/big", big)
                            big_sent[k] += 1
                            next_big += 0.001 * BIG_SESSIONS
                        else:
                            time.sleep(0.0002)

                senders = [threading.Thread(target=large, args=(k,), daemon=True) for k in range(BIG_SESSIONS)]
                for sender in senders:
                    sender.start()
                try:
                    while time.monotonic() - t_start < SLICE_S or sent < ids:
                        assert time.monotonic() - t_start < 120, f"only {sent} ids sent in 120 s"
                        if sent < ids:  # sender ids with valid samples
                            s.put(f"{root}/servo_cr/x{first + sent}", small[0](first + sent))
                            sent += 1
                        else:
                            time.sleep(0.001)
                finally:  # also when the slice fails: senders left spinning slowed every later test of the run
                    done.set()
                    for sender in senders:
                        sender.join(5)
                elapsed = time.monotonic() - t_start
                m1, c1 = misses_and_cycles(s)
                states = {m["state"] for m in watch.since(t_start)}
                return {"misses": m1 - m0, "cycles": c1 - c0, "ids": sent, "big": sum(big_sent), "s": elapsed,
                        "states": states}  # fmt: skip

            def sample(i: int) -> bytes:
                t = time.monotonic_ns()
                return msgpack.packb({"v": 3, "leader": f"x{i}", "epoch": 1, "seq": 1, "t": t, "t0": t,
                                      "engaged": True, "scale": 1.0, "dp": [0, 0, 0], "dr": [0, 0, 0],
                                      "cp": [0, 0, 0], "cr": [0, 0, 0]})  # fmt: skip

            small[0] = sample
            rss0 = rss_kib(follower.pid)
            # alternating slices (the same flood to keys nobody takes, then to the follower's), so that a slow
            # change of the machine's load falls on both alike
            quiet = {"misses": 0, "cycles": 0, "ids": 0, "big": 0, "s": 0.0, "states": set()}
            flooded = {**quiet, "states": set()}
            for k in range(SLICES):
                for root, total in (("sher/nobody", quiet), ("sher/sher21", flooded)):
                    w = window(root, k * (IDS // SLICES), IDS // SLICES)
                    for name in ("misses", "cycles", "ids", "big", "s"):
                        total[name] += w[name]
                    total["states"] |= w["states"]
            rss1 = rss_kib(follower.pid)
            f = status(s, timeout_s=5.0)["follower"]
        print(f"quiet {quiet}, flood {flooded}, RSS {rss0} -> {rss1} KiB")
        assert flooded["ids"] == IDS and flooded["big"] >= 0.5 * 1000 * flooded["s"]
        assert len(f["leaders_seen"]) <= 16  # the per-sender tables stayed at their bound
        wire = f["wire_rejected"]["counts"]
        assert wire.get("foreign_unread", 0) > 0  # dropped by key, unread
        assert wire.get("servo_cr", 0) == 0  # no 60 KiB payload reached a callback: Zenoh drops them (max_message_size)
        assert f["rejected"].get("foreign_leader", 0) > 0  # the ones looked at reached the core and were refused
        # it kept following L1 (a watchdog hold of a starved moment is re-engaged by the surgeon)
        assert "following" in flooded["states"] and f["leader"] in ("L1", None)
        assert "fault" not in flooded["states"], f["fault"]  # a flood is not a fault of the robot (KeyError, once)
        assert rss1 - rss0 < 64 * 1024, "memory grew with the flood"
        rate = lambda w: w["misses"] / max(w["cycles"], 1)  # noqa: E731
        # within twice the rate without the flood, plus 1.5 % of the cycles for a loaded machine's noise (about
        # 12 % before the first fix; 2.7 % against 0.37 % on CI before the flood stopped reaching Python; with
        # the ring, 1.7 % against 0.26 % once on this machine under a full suite, 0.7-3.0 % quiet slices seen)
        assert rate(flooded) <= 2 * rate(quiet) + 0.015, (quiet, flooded)
    finally:
        procs.cleanup()
