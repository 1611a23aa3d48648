"""Floods on the command keys and the status queryable cost the follower's loop a bounded amount.

Reproduced from outside before: ``follower/mode`` and ``follower/reset`` were Python callbacks with a
log line each, and a 50 kHz flood from one leader certificate held the follower at 399-517 Hz with
37-69 % missed deadlines; 3,000 status queries a second held it at 536-771 Hz. Now Zenoh keeps the
newest few of each in a ring of its own, the loop reads a few a cycle, the status queries are answered
a few a period by a thread, and the answers are logged at most once a second per kind.

As in test_flood.py, the quiet slices send the same flood to another robot's keys (the sender's own CPU
use is then the same), and the slices alternate; rates are compared, never times."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest
import zenoh

from tests.processes import Procs, Watcher, free_port, status, wait_until, zenoh_config

pytestmark = [pytest.mark.network, pytest.mark.slow]

SLICES, SLICE_S = 2, 2.0


def loop_counts(session) -> tuple[int, int]:
    loop = status(session, timeout_s=5.0)["follower"]["loop"]
    return loop["deadline_misses"], loop["cycles"]


def test_a_flood_of_mode_reset_and_status_requests_leaves_the_follower_at_its_rate(tmp_path):
    procs = Procs(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        procs.start("follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation", name="follower")
        procs.start("leader", "--device", "sim", "--leader-id", "L1", "--listen", "tcp/127.0.0.1:0",
                    "--connect", endpoint, "--no-multicast", "--set", "sim.operator.task=line",
                    "--set", "sim.operator.line_speed_m_s=0.0005", name="leader")  # fmt: skip
        with zenoh.open(zenoh_config(connect=[endpoint])) as s, zenoh.open(zenoh_config(connect=[endpoint])) as q:
            watch = Watcher(s)
            wait_until(lambda: (m := watch.last()) is not None and m["state"] == "following", 60, "following")
            time.sleep(0.5)
            mode, reset = msgpack.packb("cooperative"), msgpack.packb("flood")
            totals = {root: [0, 0, 0.0, 0, 0] for root in ("sher/nobody", "sher/sher21")}  # misses cycles s puts gets
            for _ in range(SLICES):
                for root, total in totals.items():
                    m0, c0 = loop_counts(s)
                    t0, puts, gets = time.monotonic(), 0, [0]

                    def queries(root=root, t0=t0, gets=gets):  # none awaited
                        while time.monotonic() - t0 < SLICE_S:
                            q.get(f"{root}/status/**", lambda reply: None)
                            gets[0] += 1

                    asking = threading.Thread(target=queries, daemon=True)
                    asking.start()
                    while time.monotonic() - t0 < SLICE_S:
                        for _ in range(50):
                            s.put(f"{root}/follower/mode/flooder", mode)
                            s.put(f"{root}/follower/reset/flooder", reset)
                            puts += 2
                    asking.join()
                    gets = gets[0]
                    elapsed = time.monotonic() - t0
                    m1, c1 = loop_counts(s)
                    for k, v in enumerate((m1 - m0, c1 - c0, elapsed, puts, gets)):
                        total[k] += v
            f = status(s, timeout_s=5.0)["follower"]
        quiet, flood = totals["sher/nobody"], totals["sher/sher21"]
        print(f"quiet {quiet}, flood {flood}")
        # a flood: several commands per control cycle (tens of kHz on a quiet machine; 9.8 kHz from this test's
        # own process under two CPU hogs and the rest of the suite, when the follower's subscription makes Zenoh
        # send each one: the loop takes a few a cycle and its rings drop the rest either way), and hundreds to
        # thousands of status queries a second
        assert flood[3] / flood[2] > 5_000 and flood[4] / flood[2] > 100
        rate = lambda t: t[1] / t[2]  # noqa: E731  cycles a second
        assert rate(flood) >= 0.9 * rate(quiet), (quiet, flood)  # was 40-50 % of it
        miss = lambda t: t[0] / max(t[1], 1)  # noqa: E731
        assert miss(flood) <= 2 * miss(quiet) + 0.015, (quiet, flood)  # was 37-69 % of the cycles
        assert f["mode"] == "teleoperation" and f["last_mode_request"]["accepted"] is False  # refused while engaged
        log = next(p for p in tmp_path.iterdir() if p.name.startswith("follower")).read_text()
        lines = sum("mode request" in line or "reset request" in line for line in log.splitlines())
        assert lines <= 4 * SLICES * SLICE_S + 10, f"{lines} log lines for the flood"
    finally:
        procs.cleanup()
