"""The follower's threads on SCHED_FIFO: the control loop above Zenoh's threads, so that a flood
keeping those busy cannot hold a core the loop waits for. Skipped, with the reason, where the
process may not get real-time scheduling."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from tests.processes import Procs, free_port, wait_until

pytestmark = pytest.mark.network

ZENOH_THREAD = re.compile(r"(acc|net|rx|tx|app)-\d+")


def threads(pid: int) -> dict[int, tuple[str, int, int]]:
    """tid -> (name, policy, real-time priority), from /proc (proc(5): fields 40 and 41 of stat)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        out[int(task.name)] = (name, int(fields[38]), int(fields[37]))
    return out


def test_the_loop_runs_one_fifo_priority_above_zenohs_threads(tmp_path):
    procs = Procs(tmp_path)
    try:
        follower = procs.start("follower", "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-multicast",
                               "--duration", "20", name="follower")  # fmt: skip
        log = wait_until(lambda: (text := procs.log(follower)) and " up: " in text and text, 30, "the follower up")
        if "could not get real-time scheduling" in log:
            pytest.skip("this process may not use SCHED_FIFO here (no rtprio limit or CAP_SYS_NICE)")
        seen = wait_until(lambda: (t := threads(follower.pid)) and t[follower.pid][2] == 20 and t, 10,
                          "the loop at priority 20")  # fmt: skip
        zenoh_threads = [v for v in seen.values() if ZENOH_THREAD.fullmatch(v[0])]
        assert zenoh_threads, seen
        assert all(policy == os.SCHED_FIFO and prio == 19 for _, policy, prio in zenoh_threads), zenoh_threads
        assert seen[follower.pid][1] == os.SCHED_FIFO
    finally:
        procs.cleanup()


def test_a_router_on_a_pc_of_its_own_may_run_its_threads_as_the_nodes_zenoh_threads(tmp_path):
    """Through a router every sample between the nodes passes a third process: at the normal priority,
    a stall of it past the watchdog holds the robot (docs/performance.md, bench attacks). On the
    robot PC it stays on the normal scheduler by default: there its real-time threads made Linux's
    real-time throttling stall the follower's loop into a fault."""
    procs = Procs(tmp_path)
    try:
        router = procs.start("router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-multicast",
                             "--realtime", "20", "--duration", "20", name="router")  # fmt: skip
        log = wait_until(lambda: (text := procs.log(router)) and "router up" in text and text, 30, "the router up")
        if "could not get real-time scheduling" in log:
            pytest.skip("this process may not use SCHED_FIFO here (no rtprio limit or CAP_SYS_NICE)")
        seen = threads(router.pid)
        zenoh_threads = [v for v in seen.values() if ZENOH_THREAD.fullmatch(v[0])]
        assert zenoh_threads, seen
        assert all(policy == os.SCHED_FIFO and prio == 19 for _, policy, prio in seen.values()), seen
        plain = procs.start("router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-multicast",
                            "--duration", "20", name="plain-router")  # fmt: skip
        wait_until(lambda: "router up" in procs.log(plain), 30, "the plain router up")
        assert all(policy == os.SCHED_OTHER for _, policy, _ in threads(plain.pid).values())
    finally:
        procs.cleanup()
