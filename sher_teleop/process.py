"""What every sher-teleop process needs, and nothing heavier: its log, its stop signal and its
Zenoh session. The small clients (``scale``, ``mode``, ``status``, ...) import only this, not the
nodes' control code (numpy, scipy, Pinocchio): on a robot PC whose cores the real-time nodes
fill, a client's start-up time is mostly its imports."""

from __future__ import annotations

import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from bridge.session import build_config, guard, open_session
from common.errors import SherTeleopError

log = logging.getLogger("sher")


def setup_realtime(priority: int | None, loop: bool = True) -> None:
    """A node process: let Zenoh's receive threads take the GIL within 0.2 ms (default 5 ms)
    so that a sample is not held back by the control loop's computation; with ``priority``,
    ask for SCHED_FIFO at one below it before any thread exists: Zenoh's threads inherit that,
    so they are served before every ordinary process but never delay the control loop (a flood
    of samples keeps them busy), which ``raise_loop_priority`` then lifts to ``priority`` with
    the devices' reader threads it starts. The loops sleep between cycles, so a real-time policy
    cannot starve the machine. What each choice does to the round trip: docs/performance.md.
    ``loop=False``: a process without a control loop (the router), all of whose threads are Zenoh's."""
    sys.setswitchinterval(2e-4)
    if priority is None:
        return
    rest = max(1, priority - 1)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rest))
        if loop:
            log.info("real-time scheduling: SCHED_FIFO %d for the control loop, %d for the rest", priority, rest)
        else:
            log.info("real-time scheduling: SCHED_FIFO priority %d for the Zenoh threads", rest)
    except (AttributeError, PermissionError, OSError) as exc:
        log.warning(
            "could not get real-time scheduling (%s); running with the normal scheduler. On Linux, give "
            "the user an rtprio limit (/etc/security/limits.conf) or run with CAP_SYS_NICE.",
            exc,
        )


def raise_loop_priority(priority: int | None) -> None:
    """The calling thread (the control loop), and the threads it starts from then on (the loop
    guard, the devices' readers), to SCHED_FIFO ``priority``, if ``setup_realtime`` got
    real-time scheduling."""
    if priority is None or os.sched_getscheduler(0) != os.SCHED_FIFO:
        return
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM (the previous handlers come back afterwards)."""
    stop = threading.Event()
    previous = {}

    def handler(signum, frame):
        log.info("%s received: stopping", signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def session_for(args, mode: str | None = None, protected: bool = False, wait: bool = False):
    """The node's Zenoh session; ``protected`` (follower, leader): refuse endpoints reachable
    from the network without certificates unless ``--insecure`` (bridge.session.guard). A node
    (``protected`` or ``wait``) that is a client waits for its follower or router; a one-shot tool
    does not."""
    if mode is None and getattr(args, "client", False):
        if not args.connect:
            raise SherTeleopError("--client needs --connect with the router's (or a peer's) endpoint.")
        mode = "client"
    config = build_config(
        args.config, args.listen, args.connect, multicast=False if args.no_multicast else None, mode=mode,
        replace_listen=getattr(args, "replace_listen", False),
    )  # fmt: skip
    if protected:
        guard(config, getattr(args, "insecure", False), log)
    duration = getattr(args, "duration", None)  # (a node asked to run S seconds waits no longer for its hub)
    return open_session(config, wait=protected or wait, log=log, wait_s=math.inf if duration is None else duration)
