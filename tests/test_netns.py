"""Follower and leader on two hosts: network namespaces joined by a veth pair, talking over
those addresses only. Skipped, with the reason, where namespaces cannot be made."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from tests.processes import ROOT, Procs, wait_until

pytestmark = pytest.mark.network

ID = os.getpid() % 200 + 20
NS_F, NS_L = f"sherf{os.getpid()}", f"sherl{os.getpid()}"
ADDR_F, ADDR_L = f"10.231.{ID}.1", f"10.231.{ID}.2"


def sh(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=20)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    made = sh("ip", "netns", "add", NS_F)
    if made.returncode != 0:
        pytest.skip(f"cannot create network namespaces here: {made.stderr.strip()}")
    try:
        steps = [
            ("ip", "netns", "add", NS_L),
            ("ip", "link", "add", f"vf{ID}", "type", "veth", "peer", "name", f"vl{ID}"),
            ("ip", "link", "set", f"vf{ID}", "netns", NS_F),
            ("ip", "link", "set", f"vl{ID}", "netns", NS_L),
            ("ip", "-n", NS_F, "addr", "add", f"{ADDR_F}/30", "dev", f"vf{ID}"),
            ("ip", "-n", NS_L, "addr", "add", f"{ADDR_L}/30", "dev", f"vl{ID}"),
            ("ip", "-n", NS_F, "link", "set", f"vf{ID}", "up"),
            ("ip", "-n", NS_L, "link", "set", f"vl{ID}", "up"),
            ("ip", "-n", NS_F, "link", "set", "lo", "up"),
            ("ip", "-n", NS_L, "link", "set", "lo", "up"),
        ]
        for step in steps:
            result = sh(*step)
            if result.returncode != 0:
                pytest.skip(f"cannot set up the veth pair ({' '.join(step)}): {result.stderr.strip()}")
        yield
    finally:
        sh("ip", "netns", "del", NS_F)
        sh("ip", "netns", "del", NS_L)


def test_follower_and_leader_in_two_namespaces_over_a_veth_pair(two_hosts, tmp_path):
    procs = Procs(tmp_path)
    try:
        procs.start(
            "follower", "--listen", f"tcp/{ADDR_F}:7447", "--no-multicast", "--mode", "teleoperation", "--insecure",
            name="follower", prefix=("ip", "netns", "exec", NS_F),
        )  # fmt: skip
        procs.start(
            "leader", "--device", "sim", "--leader-id", "far", "--listen", f"tcp/{ADDR_L}:0",
            "--connect", f"tcp/{ADDR_F}:7447", "--no-multicast", "--set", "sim.operator.task=line", "--insecure",
            name="leader", prefix=("ip", "netns", "exec", NS_L),
        )  # fmt: skip

        def engaged():
            result = subprocess.run(
                ["ip", "netns", "exec", NS_L, sys.executable, "-m", "sher_teleop", "status", "--json",
                 "--connect", f"tcp/{ADDR_F}:7447", "--no-multicast", "--timeout", "1"],
                cwd=ROOT, capture_output=True, text=True, timeout=30,
            )  # fmt: skip
            if result.returncode != 0:
                return None
            doc = json.loads(result.stdout)
            f = doc["follower"] or {}
            return doc if f.get("leader") == "far" and f.get("state") == "following" else None

        doc = wait_until(engaged, 60, "the follower in one namespace to follow the leader in the other", 0.5)
        assert doc["leaders"][0]["follower_state"] == "following"
        assert doc["follower"]["latency"]["received"] > 100
    finally:
        procs.cleanup()
