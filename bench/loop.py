"""``sher-teleop bench loop``: deadline misses of the follower's 1 kHz loop, with the
leader running, against a bare sleep loop of the same period run at the same time.

A deadline miss is a cycle starting more than one period late (both loops count the same
way and resynchronise after a stall). The three processes (follower, leader, bare loop)
share this machine's cores for the same ``--duration``, under the same scheduling policy
(the nodes' default: all three SCHED_FIFO at priority 20; ``--no-realtime``: all three on
the normal scheduler); last line JSON with ``ratio`` = our
miss rate / the bare loop's miss rate.
"""

from __future__ import annotations

import json
import os
import sys
import time

from bench.procs import Children, free_port, start_nodes
from bridge.session import build_config, open_session, query_status
from common.clock import PeriodicLoop
from common.keys import Keys


def bare_loop(seconds: float, rate_hz: float = 1000.0) -> tuple[int, int]:
    """(cycles, misses) of the nodes' own loop with nothing to do in its cycles."""
    loop = PeriodicLoop(rate_hz)
    loop.run(lambda now: None, duration_s=seconds)
    return loop.cycles, loop.misses


if __name__ == "__main__" and len(sys.argv) >= 3 and sys.argv[1] == "bare":
    if len(sys.argv) == 4:  # same scheduling as the nodes under test
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[3])))
    print(json.dumps(dict(zip(("cycles", "misses"), bare_loop(float(sys.argv[2]))))))
    sys.exit(0)


def main(seconds: float = 30.0, realtime: bool = True, overrides=()) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("sher21")
    with Children() as kids:
        start_nodes(kids, endpoint, realtime, follower_overrides=overrides)
        with open_session(build_config(None, [], [endpoint], multicast=False)) as session:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                f = query_status(session, keys, 1.0)["follower"]
                if f and f["state"] == "following":
                    break
                time.sleep(0.2)
            else:
                raise RuntimeError(f"the nodes did not start; logs in {kids.dir}")
            start = f["loop"]
            bare = kids.start("bare", "bare", str(seconds), *(("20",) if realtime else ()), module="bench.loop")
            time.sleep(seconds)
            end = query_status(session, keys, 2.0)["follower"]["loop"]
            bare.wait(30)
        bare_result = json.loads((kids.dir / "bare.log").read_text().strip().splitlines()[-1])
    cycles = end["cycles"] - start["cycles"]
    misses = end["deadline_misses"] - start["deadline_misses"]
    result = {
        "bench": "loop",
        "realtime": realtime,
        "seconds": seconds,
        "ours_cycles": cycles,
        "ours_misses": misses,
        "ours_miss_pct": 100.0 * misses / max(cycles, 1),
        "baseline_cycles": bare_result["cycles"],
        "baseline_misses": bare_result["misses"],
        "baseline_miss_pct": 100.0 * bare_result["misses"] / max(bare_result["cycles"], 1),
    }
    result["ratio"] = (
        result["ours_miss_pct"] / result["baseline_miss_pct"] if result["baseline_misses"] else float("inf")
    )
    print(f"follower loop   {misses} misses in {cycles} cycles ({result['ours_miss_pct']:.3f} %)")
    bare_misses, bare_cycles = bare_result["misses"], bare_result["cycles"]
    print(f"bare sleep loop {bare_misses} misses in {bare_cycles} cycles ({result['baseline_miss_pct']:.3f} %)")
    print(f"ratio           {result['ratio']:.2f}  (target <= 2)")
    print(json.dumps(result))
    return result
