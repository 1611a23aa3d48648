"""``sher-teleop bench loop``: deadline misses of the follower's 1 kHz loop, with the
leader running, against a bare sleep loop of the same period run at the same time.

A deadline miss is a cycle starting more than one period late (both loops count the same
way and resynchronise after a stall). The three processes (follower, leader, bare loop)
share this machine's cores for the same ``--duration``, under the same scheduling policy
(the nodes' default: all three SCHED_FIFO at priority 20; ``--no-realtime``: all three on
the normal scheduler); last line JSON with ``ratio`` = our
miss rate / the bare loop's miss rate. ``--ros-view HZ`` alternates runs without and with
``sher-teleop ros`` publishing at HZ beside the nodes (``--rounds`` pairs) and reports the
follower's miss rate with the view on over off.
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


def measure(seconds: float, realtime: bool, overrides=(), ros_view_hz: float | None = None) -> dict:
    """One run: the nodes (and, with ``ros_view_hz``, ``sher-teleop ros`` beside them) and the bare loop."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("sher21")
    with Children() as kids:
        start_nodes(kids, endpoint, realtime, follower_overrides=overrides)
        if ros_view_hz is not None:
            kids.start("ros", "ros", "--connect", endpoint, "--listen", "tcp/127.0.0.1:0", "--no-multicast",
                       "--rate", str(ros_view_hz))  # fmt: skip
        with open_session(build_config(None, [], [endpoint], multicast=False)) as session:
            deadline = time.monotonic() + 90  # a loaded machine takes long to import and connect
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
    return result


def _print(result: dict, label: str = "") -> None:
    print(f"{label}follower loop   {result['ours_misses']} misses in {result['ours_cycles']} cycles "
          f"({result['ours_miss_pct']:.3f} %)")  # fmt: skip
    print(f"{label}bare sleep loop {result['baseline_misses']} misses in {result['baseline_cycles']} cycles "
          f"({result['baseline_miss_pct']:.3f} %)")  # fmt: skip
    print(f"{label}ratio           {result['ratio']:.2f}  (target <= 2)")


def main(seconds: float = 30.0, realtime: bool = True, overrides=(), ros_view_hz: float | None = None,
         rounds: int = 2) -> dict:  # fmt: skip
    """The follower's deadline misses against the bare loop; with ``ros_view_hz``, ``rounds`` runs
    without and with the ROS 2 view beside the nodes, alternating, and the ratio of their miss rates."""
    if ros_view_hz is None:
        result = measure(seconds, realtime, overrides)
        _print(result)
        print(json.dumps(result))
        return result
    runs = {"off": [], "on": []}
    for i in range(rounds):
        for which in ("off", "on"):
            r = measure(seconds, realtime, overrides, ros_view_hz if which == "on" else None)
            runs[which].append(r)
            _print(r, f"round {i + 1} ROS view {which:3} ")

    def pct(rs, kind):
        return 100.0 * sum(r[f"{kind}_misses"] for r in rs) / max(sum(r[f"{kind}_cycles"] for r in rs), 1)

    result = {"bench": "loop", "realtime": realtime, "seconds": seconds, "rounds": rounds, "ros_view_hz": ros_view_hz}
    for which, rs in runs.items():
        result[f"{which}_miss_pct"] = pct(rs, "ours")
        result[f"{which}_baseline_miss_pct"] = pct(rs, "baseline")
    off = result["off_miss_pct"]
    result["ros_view_ratio"] = result["on_miss_pct"] / off if off > 0 else float("inf")
    # the same, each against the bare loop of its own runs (the machine's load changes between runs)
    rel = {w: result[f"{w}_miss_pct"] / result[f"{w}_baseline_miss_pct"] if result[f"{w}_baseline_miss_pct"] else
           float("inf") for w in ("off", "on")}  # fmt: skip
    result["ros_view_ratio_vs_bare"] = rel["on"] / rel["off"] if rel["off"] > 0 else float("inf")
    on, bare_off, bare_on = result["on_miss_pct"], result["off_baseline_miss_pct"], result["on_baseline_miss_pct"]
    print(f"follower misses, ROS view off {off:.3f} % (bare loop {bare_off:.3f} %), "
          f"on at {ros_view_hz:g} Hz {on:.3f} % (bare loop {bare_on:.3f} %)")  # fmt: skip
    print(f"ratio on / off  {result['ros_view_ratio']:.2f}  (target <= 1.2); each against its bare loop "
          f"{result['ros_view_ratio_vs_bare']:.2f}")  # fmt: skip
    print(json.dumps(result))
    return result
