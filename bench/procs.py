"""Child processes for the benchmarks: started on loopback, always stopped."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from bridge.session import free_port  # noqa: F401  (the benches' and tests' loopback ports)
from common.signals import sigterm_exits


def bare_zenoh_config(connect=(), listen=()) -> zenoh.Config:
    """A plain Zenoh configuration (not the project's file): these endpoints, multicast scouting off,
    and a node started at the same time as this session reached within 0.1-0.5 s of its listening."""
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    retry = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
    c.insert_json5("connect/retry", json.dumps(retry))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return c


def start_nodes(kids: Children, endpoint: str, realtime: bool, *leader_extra: str, follower_overrides=()) -> None:
    """Follower (adaptive teleoperation, listening on ``endpoint``, with ``--set`` for each of
    ``follower_overrides``) and a simulated leader."""
    rt = () if realtime else ("--no-realtime",)
    sets = [arg for override in follower_overrides for arg in ("--set", override)]
    kids.start(
        "follower", "follower", "--listen", endpoint, "--no-multicast", "--mode", "adaptive-teleoperation", *rt, *sets,
    )  # fmt: skip
    kids.start(
        "leader", "leader", "--device", "sim", "--leader-id", "bench", "--listen", "tcp/127.0.0.1:0",
        "--connect", endpoint, "--no-multicast", *rt, *leader_extra,
    )  # fmt: skip


class Children:
    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="sher-bench-"))
        self.procs: list[subprocess.Popen] = []
        self._logs: list = []  # closed by stop(), once the children are gone

    def start(self, name: str, *args: str, module: str = "sher_teleop", pipes: bool = False) -> subprocess.Popen:
        """``python -m module args`` logging to ``<dir>/<name>.log``; with ``pipes``, its stdin and
        stdout are text pipes to this process (its stderr still goes to the log)."""
        log = open(self.dir / f"{name}.log", "w")
        self._logs.append(log)
        command = [sys.executable, "-m", module, *args]
        if pipes:
            pipe = subprocess.PIPE
            p = subprocess.Popen(command, stdin=pipe, stdout=pipe, stderr=log, text=True, bufsize=1)
        else:
            p = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def stop(self, timeout_s: float = 10.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + timeout_s
        for p in self.procs:
            try:
                p.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for p in self.procs:
            for pipe in (p.stdin, p.stdout):
                if pipe is not None:
                    pipe.close()
        self.procs.clear()
        for log in self._logs:
            log.close()
        self._logs.clear()

    def __enter__(self) -> Children:
        # SIGTERM (a timeout, a kill) ends the bench through __exit__, which stops the children
        self._sigterm = sigterm_exits()
        self._sigterm.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            self._sigterm.__exit__(None, None, None)
