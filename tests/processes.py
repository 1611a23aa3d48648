"""Real processes on loopback for the network tests: free ports, multicast off, cleanup.

No sleeps as synchronisation: every wait polls for a condition with a deadline.
"""

from __future__ import annotations

import atexit
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import zenoh

from bench.procs import bare_zenoh_config as zenoh_config  # noqa: F401  (raw sessions of the tests)
from bench.procs import free_port  # noqa: F401

ROOT = Path(__file__).resolve().parent.parent
_STARTED: list[subprocess.Popen] = []  # every node a test started: none may outlive the test run


def _kill(p: subprocess.Popen) -> None:
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(5)


@atexit.register
def _kill_leftovers() -> None:
    """Backstop for a fixture whose setup failed after starting nodes (its teardown never runs):
    a leftover node would keep running at real-time priority and starve every later test."""
    for p in _STARTED:
        _kill(p)


def wait_until(predicate, timeout_s: float, what: str, interval_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Procs:
    """Starts sher-teleop processes and makes sure none outlives the test."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, *args: str, name: str = "node", prefix: tuple[str, ...] = ()) -> subprocess.Popen:
        log = self.tmp / f"{name}-{len(self.procs)}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen(
            [*prefix, sys.executable, "-m", "sher_teleop", *args],
            cwd=ROOT,
            stdout=open(log, "w"),
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        self.procs.append((p, log))
        _STARTED.append(p)
        return p

    def log(self, p: subprocess.Popen) -> str:
        return next(path for q, path in self.procs if q is p).read_text()

    def stop(self, p: subprocess.Popen, sig=signal.SIGTERM, timeout_s: float = 10.0) -> int:
        if p.poll() is None:
            p.send_signal(sig)
        return p.wait(timeout_s)

    def cleanup(self) -> None:
        for p, _ in self.procs:
            _kill(p)


class Watcher:
    """A raw Zenoh session that records the follower's and the leader's streams.

    The callbacks only keep the raw payloads (decoded when read): beside two SCHED_FIFO nodes
    a 2-core machine leaves this process little CPU, and 2 kHz of decoding in the callbacks made
    the session's receive fall seconds behind, and with it every status reply on the session."""

    def __init__(self, session: zenoh.Session, robot: str = "sher21") -> None:
        self.session = session
        self.lock = threading.Lock()
        self._raw: dict[str, list[tuple[float, bytes]]] = {"measured": [], "leader": []}
        self._decoded: dict[str, list[tuple[float, dict]]] = {"measured": [], "leader": []}
        self._subs = [
            session.declare_subscriber(f"sher/{robot}/measured", lambda s: self._add("measured", s)),
            session.declare_subscriber(f"sher/{robot}/leader/measured/*", lambda s: self._add("leader", s)),
        ]

    def _add(self, which: str, sample) -> None:
        item = (time.monotonic(), sample.payload.to_bytes())
        with self.lock:
            self._raw[which].append(item)

    def _stream(self, which: str) -> list[tuple[float, dict]]:
        """Decode what came since the last read (call with the lock held)."""
        raw, decoded = self._raw[which], self._decoded[which]
        if raw:
            decoded.extend((t, msgpack.unpackb(b, raw=False)) for t, b in raw)
            raw.clear()
        return decoded

    def last(self, which: str = "measured") -> dict | None:
        with self.lock:
            stream = self._stream("measured" if which == "measured" else "leader")
            return stream[-1][1] if stream else None

    def since(self, t: float, which: str = "measured") -> list[dict]:
        with self.lock:
            stream = self._stream("measured" if which == "measured" else "leader")
            return [d for tt, d in stream if tt >= t]


def status(session: zenoh.Session, robot: str = "sher21", timeout_s: float = 2.0) -> dict:
    out = {"follower": None, "leaders": []}
    for reply in session.get(f"sher/{robot}/status/**", timeout=timeout_s):
        if reply.ok is None:
            continue
        doc = json.loads(reply.ok.payload.to_string())
        if doc.get("role") == "follower":
            out["follower"] = doc
        else:
            out["leaders"].append(doc)
    return out
