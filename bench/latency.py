"""``sher-teleop bench latency``: the real nodes' round trip against a bare Zenoh ping-pong.

Ours: follower and leader as two processes on loopback (simulated devices, the leader's
simulated surgeon engaged); the leader measures the round trip leader -> follower -> leader
from the echo in ``measured`` (NTP style, without the follower's holding time), over the
whole run. Baseline: a bare ping-pong between two processes with the same QoS (express,
real-time priority, drop), ping and pong payloads of the size of ``servo_cr`` and
``measured``, at the same 1 kHz, half before and half after ours, and once more beside the
running nodes (same machine load), in the same run. Both run with the nodes' default
SCHED_FIFO scheduling (``--no-realtime``: both on the normal scheduler). Also printed: the
age of the leader's sample when the follower's cycle takes it, and the share of engaged
cycles that got a new one (the follower's phase lock sets both; ``--set
control.phase_lock_lead_ms=0`` runs without it). Last line JSON with ``ratio`` = ours p50 /
baseline-alone p50.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from bench.pingpong import ping
from bench.procs import Children, free_port, start_nodes
from bridge.session import build_config, open_session, query_status
from common import jsonout
from common.clock import REALTIME_PRIORITY
from common.codec import encode_measured, encode_servo
from common.keys import Keys
from common.messages import Echo, FollowerMeasured, ServoCr


def payload_sizes() -> tuple[int, int]:
    """Bytes of a typical servo_cr (with its echo) and measured sample."""
    servo = ServoCr("bench-leader-0000", 1797134791348, 123456, 10**12, 10**12, True, 0.2,
                    (1e-6, 2e-6, 3e-6), (1e-5, 0, 0), (1e-3, 2e-3, 3e-3), (0.01, 0.02, 0.03))  # fmt: skip
    echo = Echo(123456, 10**12, 10**12, 10**12)
    measured = FollowerMeasured(
        123456, 10**12, "adaptive-teleoperation", "following", (0.01,) * 5, (0.001,) * 5, (0.07, 0.02, 0.09),
        (-0.5, 0.1, 0.0), (0.05, 0.01), 0.051, 0.001, 0.028, (0.01,) * 6, (True, False), (0.05, 0.0),
        (0.004, 0.004), echo, "bench-leader-0000", 0, {}, 0, 120.0, 3, ("tip_speed",), None,
    )  # fmt: skip
    return len(encode_servo(servo, echo)), len(encode_measured(measured))


def ours(seconds: float, realtime: bool = True, loaded_baseline: tuple[int, int] | None = None, overrides=()) -> dict:
    """The nodes' round trip over ``seconds``; with ``loaded_baseline`` (ping, pong sizes), a
    bare ping-pong then runs for ``seconds`` more while the nodes keep running."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys("sher21")
    with Children() as kids:
        start_nodes(kids, endpoint, realtime, "--set", "leader.latency_window=100000", follower_overrides=overrides)
        with open_session(build_config(None, [], [endpoint], multicast=False)) as session:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                leaders = query_status(session, keys, 1.0)["leaders"]
                if leaders and leaders[0]["latency"]["received"] > 100:
                    break
                time.sleep(0.2)
            else:
                raise RuntimeError(f"the nodes did not start; logs in {kids.dir}")
            time.sleep(seconds)
            status = query_status(session, keys, 2.0)
            leader, follower = status["leaders"][0], status["follower"]
        loaded = baseline(seconds, *loaded_baseline, realtime=realtime) if loaded_baseline else []
    lat = leader["latency"]
    loop = follower["loop"]
    return {
        "p50_ms": lat["rtt_p50_ms"], "p99_ms": lat["rtt_p99_ms"], "max_ms": lat["rtt_max_ms"], "loaded": loaded,
        "sample_age_us": [loop["leader_sample_age_us_p50"], loop["leader_sample_age_us_p99"]],
        "fresh_sample_pct": loop["fresh_sample_pct"],
    }  # fmt: skip


def baseline(seconds: float, ping_size: int, pong_size: int, realtime: bool = True) -> list[float]:
    """Bare ping-pong RTTs (ns); with ``realtime``, both ends run SCHED_FIFO like the nodes."""
    port = free_port()
    prio = ("--realtime", str(REALTIME_PRIORITY)) if realtime else ()
    with Children() as kids:
        kids.start(
            "pong", "pong", "--connect", f"tcp/127.0.0.1:{port}", "--size", str(pong_size), *prio,
            module="bench.pingpong",
        )  # fmt: skip
        priority = REALTIME_PRIORITY if realtime else None
        return ping(f"tcp/127.0.0.1:{port}", ping_size, 1000.0, seconds, priority=priority)


def main(seconds: float = 20.0, realtime: bool = True, overrides=()) -> dict:
    """Bare ping-pong alone (half before, half after), the nodes, and a bare ping-pong
    running beside the nodes (same machine load): ``ratio`` is against the bare one alone,
    ``ratio_same_load`` against the one beside the nodes."""
    servo_size, measured_size = payload_sizes()
    print(f"payloads: servo_cr {servo_size} B, measured {measured_size} B; {seconds:g} s each", file=sys.stderr)
    first = baseline(seconds / 2, servo_size, measured_size, realtime)
    mine = ours(seconds, realtime, loaded_baseline=(servo_size, measured_size), overrides=overrides)
    second = baseline(seconds / 2, servo_size, measured_size, realtime)
    bare = np.array(first + second) * 1e-6
    loaded = np.array(mine["loaded"]) * 1e-6
    result = {
        "bench": "latency",
        "realtime": realtime,
        "ours_p50_ms": mine["p50_ms"],
        "ours_p99_ms": mine["p99_ms"],
        "baseline_p50_ms": float(np.percentile(bare, 50)),
        "baseline_p99_ms": float(np.percentile(bare, 99)),
        "baseline_same_load_p50_ms": float(np.percentile(loaded, 50)),
        "baseline_same_load_p99_ms": float(np.percentile(loaded, 99)),
        "baseline_samples": int(bare.size),
        "payload_bytes": [servo_size, measured_size],
        "follower_sample_age_us_p50": mine["sample_age_us"][0],
        "follower_sample_age_us_p99": mine["sample_age_us"][1],
        "follower_fresh_sample_pct": mine["fresh_sample_pct"],
    }
    result["ratio"] = result["ours_p50_ms"] / result["baseline_p50_ms"]
    result["ratio_same_load"] = result["ours_p50_ms"] / result["baseline_same_load_p50_ms"]
    r = result
    print(f"leader -> follower -> leader      p50 {r['ours_p50_ms']:.3f} ms   p99 {r['ours_p99_ms']:.3f} ms")
    print(f"bare Zenoh ping-pong, alone       p50 {r['baseline_p50_ms']:.3f} ms   p99 {r['baseline_p99_ms']:.3f} ms")
    print(
        f"bare ping-pong beside the nodes   p50 {r['baseline_same_load_p50_ms']:.3f} ms"
        f"   p99 {r['baseline_same_load_p99_ms']:.3f} ms"
    )
    print(
        f"leader sample age at the follower's cycle  p50 {r['follower_sample_age_us_p50']:.0f} us"
        f"   p99 {r['follower_sample_age_us_p99']:.0f} us"
        f"   cycles with a new sample {r['follower_fresh_sample_pct']:.1f} %"
    )
    print(f"ratio (p50, vs alone)             {r['ratio']:.2f}  (target <= 1.5)")
    print(f"ratio (p50, vs same load)         {r['ratio_same_load']:.2f}")
    print(jsonout.dumps(result))
    return result
