"""``sher-teleop demo`` stopped with SIGTERM stops its follower and leader too (they run in
sessions of their own, so a terminal's Ctrl-C reaches only the demo, which stops them in order;
SIGTERM's default action ended the demo without that, and left both running)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers import alive

pytestmark = pytest.mark.network  # starts the demo's processes


def _children_of(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (FileNotFoundError, ProcessLookupError, ValueError):
                pass
    return out


def test_a_demo_stopped_with_sigterm_stops_its_nodes():
    demo = subprocess.Popen([sys.executable, "-m", "sher_teleop", "demo", "--duration", "120", "--no-rrd"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    children: list[int] = []
    try:
        deadline = time.monotonic() + 60  # a loaded machine takes long to import
        while len(children) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
            children = _children_of(demo.pid)
        assert len(children) == 2, "the demo did not start its follower and leader"
        demo.send_signal(signal.SIGTERM)
        assert demo.wait(30) != 0
        deadline = time.monotonic() + 15  # stop_children: SIGTERM, then SIGKILL after 5 s
        while any(alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(alive(c) for c in children), "a node outlived the demo"
    finally:
        demo.kill()
        for c in children:
            if alive(c):
                os.kill(c, signal.SIGKILL)
