"""A bare Zenoh ping-pong with the control QoS: the baseline of ``bench latency``.

``python -m bench.pingpong pong --connect EP --size N``: answers every ping on
``bench/ping`` with a payload of N bytes on ``bench/pong``, from the subscriber callback.
``ping(...)`` (used in-process by the benchmark) sends pings of a given size at a given rate
and returns the round-trip times.
"""

from __future__ import annotations

import argparse
import os
import signal
import struct
import threading
import time

import zenoh

from bench.procs import bare_zenoh_config
from bridge.session import CONTROL_QOS


def _fifo(priority: int | None) -> None:
    if priority is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def pong(connect: str, size: int, priority: int | None = None) -> None:
    _fifo(priority)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with zenoh.open(bare_zenoh_config(connect=[connect])) as session:
        pub = session.declare_publisher("bench/pong", **CONTROL_QOS)
        filler = b"\0" * max(size - 8, 0)

        def answer(sample: zenoh.Sample) -> None:
            pub.put(sample.payload.to_bytes()[:8] + filler)

        session.declare_subscriber("bench/ping", answer)
        stop.wait()


def ping(
    listen: str, size: int, rate_hz: float, seconds: float, ready_timeout_s: float = 20.0, priority: int | None = None
) -> list[float]:
    """RTTs (ns) of pings of ``size`` bytes sent at ``rate_hz`` for ``seconds``; with ``priority``,
    in a thread of its own at that SCHED_FIFO priority (like the nodes)."""
    if priority is not None:
        result: list[list[float]] = []

        def run() -> None:
            _fifo(priority)
            result.append(ping(listen, size, rate_hz, seconds, ready_timeout_s))

        thread = threading.Thread(target=run)
        thread.start()
        thread.join()
        return result[0] if result else []
    rtts: list[float] = []
    filler = b"\0" * max(size - 8, 0)
    with zenoh.open(bare_zenoh_config(listen=[listen])) as session:
        pub = session.declare_publisher("bench/ping", **CONTROL_QOS)

        def back(sample: zenoh.Sample) -> None:
            (t,) = struct.unpack("<q", sample.payload.to_bytes()[:8])
            rtts.append(time.monotonic_ns() - t)

        session.declare_subscriber("bench/pong", back)
        deadline = time.monotonic() + ready_timeout_s
        while not rtts and time.monotonic() < deadline:  # wait for the ponger
            pub.put(struct.pack("<q", time.monotonic_ns()) + filler)
            time.sleep(0.05)
        rtts.clear()
        period = 1.0 / rate_hz
        t_next = time.monotonic()
        end = t_next + seconds
        while time.monotonic() < end:
            pub.put(struct.pack("<q", time.monotonic_ns()) + filler)
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        time.sleep(0.05)
    return list(rtts)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("role", choices=["pong"])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--size", type=int, default=700)
    parser.add_argument("--realtime", type=int, default=None, metavar="PRIO")
    args = parser.parse_args()
    pong(args.connect, args.size, args.realtime)
