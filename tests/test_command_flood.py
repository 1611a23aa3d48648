"""Floods on the command keys and the status queryable cost the follower's loop a bounded amount.

Reproduced from outside before: ``follower/mode`` and ``follower/reset`` were Python callbacks with a
log line each, and a 50 kHz flood from one leader certificate held the follower at 399-517 Hz with
37-69 % missed deadlines; 3,000 status queries a second held it at 536-771 Hz. Now Zenoh keeps the
newest few of each in a ring of its own, the loop reads a few a cycle, the status queries are answered
a few a period by a thread, and the answers are logged at most once a second per kind.

As in test_flood.py, the quiet slices send the same flood to another robot's keys (the sender's own CPU
use is then the same), and the slices alternate; rates are compared, never times."""

from __future__ import annotations

import subprocess
import sys
import time

import msgpack
import pytest
import zenoh

from tests.processes import ROOT, Procs, Watcher, free_port, status, wait_until, zenoh_config

pytestmark = [pytest.mark.network, pytest.mark.slow]

SLICES, SLICE_S = 2, 2.0


# The status queries come from a process of their own: from a thread of this one they shared its GIL
# with the flood, and a loaded CI machine then asked 50 a second. Each query's replies go to a ring of
# one, not a Python callback: thousands a second beside two CPU hogs, against under two hundred.
ASKER = """
import sys, time, zenoh
DROP = zenoh.CongestionControl.DROP
from bench.procs import bare_zenoh_config
with zenoh.open(bare_zenoh_config(connect=[sys.argv[1]])) as q:
    print("ready", flush=True)
    for line in sys.stdin:
        root, seconds = line.split()
        t0, gets = time.monotonic(), 0
        while time.monotonic() - t0 < float(seconds):
            q.get(root + "/status/**", zenoh.handlers.RingChannel(1), congestion_control=DROP)  # none awaited
            gets += 1
        print(gets, flush=True)
"""


def loop_counts(session) -> tuple[int, int]:
    loop = status(session, timeout_s=5.0)["follower"]["loop"]
    return loop["deadline_misses"], loop["cycles"]


def test_a_flood_of_mode_reset_and_status_requests_leaves_the_follower_at_its_rate(tmp_path):
    procs, asker = Procs(tmp_path), None
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        procs.start("follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation", name="follower")
        procs.start("leader", "--device", "sim", "--leader-id", "L1", "--listen", "tcp/127.0.0.1:0",
                    "--connect", endpoint, "--no-multicast", "--set", "sim.operator.task=line",
                    "--set", "sim.operator.line_speed_m_s=0.0005", name="leader")  # fmt: skip
        asker = subprocess.Popen([sys.executable, "-c", ASKER, endpoint], cwd=ROOT, text=True,
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE)  # fmt: skip
        with zenoh.open(zenoh_config(connect=[endpoint])) as s:
            watch = Watcher(s)
            wait_until(lambda: (m := watch.last()) is not None and m["state"] == "following", 60, "following")
            assert asker.stdout.readline().strip() == "ready"
            time.sleep(0.5)
            mode, reset = msgpack.packb("cooperative"), msgpack.packb("flood")
            totals = {root: [0, 0, 0.0, 0, 0] for root in ("sher/nobody", "sher/sher21")}  # misses cycles s puts gets
            for _ in range(SLICES):
                for root, total in totals.items():
                    # (declared publishers: a put then costs this process an eighth of a session's put, and
                    # the flood stays a flood beside CPU hogs and the rest of the suite)
                    pm, pr = (
                        s.declare_publisher(f"{root}/follower/mode/flooder"),
                        s.declare_publisher(f"{root}/follower/reset/flooder"),
                    )
                    m0, c0 = loop_counts(s)
                    asker.stdin.write(f"{root} {SLICE_S}\n")
                    asker.stdin.flush()
                    t0, puts = time.monotonic(), 0
                    while time.monotonic() - t0 < SLICE_S:
                        for _ in range(50):
                            pm.put(mode)
                            pr.put(reset)
                            puts += 2
                    gets = int(asker.stdout.readline())
                    elapsed = time.monotonic() - t0
                    m1, c1 = loop_counts(s)
                    pm.undeclare()
                    pr.undeclare()
                    for k, v in enumerate((m1 - m0, c1 - c0, elapsed, puts, gets)):
                        total[k] += v
            f = status(s, timeout_s=5.0)["follower"]
        quiet, flood = totals["sher/nobody"], totals["sher/sher21"]
        print(f"quiet {quiet}, flood {flood}")
        rate = lambda t: t[1] / t[2]  # noqa: E731  cycles a second
        assert rate(flood) >= 0.9 * rate(quiet), (quiet, flood)  # was 40-50 % of it
        miss = lambda t: t[0] / max(t[1], 1)  # noqa: E731
        assert miss(flood) <= 2 * miss(quiet) + 0.015, (quiet, flood)  # was 37-69 % of the cycles
        assert f["mode"] == "teleoperation" and f["last_mode_request"]["accepted"] is False  # refused while engaged
        log = next(p for p in tmp_path.iterdir() if p.name.startswith("follower")).read_text()
        lines = sum("mode request" in line or "reset request" in line for line in log.splitlines())
        assert lines <= 4 * SLICES * SLICE_S + 10, f"{lines} log lines for the flood"
        # Was it a flood? Many commands per control cycle (about a hundred on a quiet machine, and the loop
        # takes a few a cycle: its rings drop the rest) and hundreds of status queries a second. A CI machine
        # once gave a Python flooder a fifteenth of a core (0.8 session puts a cycle, 50 queries a second
        # from a thread of this process): the claims above are still asserted, but not taken as shown.
        commands_per_cycle, queries_per_s = flood[3] / max(flood[1], 1), flood[4] / flood[2]
        if commands_per_cycle <= 4 or queries_per_s <= 100:
            pytest.skip(f"this machine gave the flood only {commands_per_cycle:.1f} commands a control cycle and "
                        f"{queries_per_s:.0f} status queries a second: too loaded to show the claim")  # fmt: skip
    finally:
        if asker is not None:
            asker.kill()
            asker.wait()
        procs.cleanup()
