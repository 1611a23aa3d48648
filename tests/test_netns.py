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
NS_F, NS_L, NS_R = f"sherf{os.getpid()}", f"sherl{os.getpid()}", f"sherr{os.getpid()}"
ADDR_F, ADDR_L = f"10.231.{ID}.1", f"10.231.{ID}.2"
# through a router: two links, follower-router and leader-router, and no route between the two PCs
ADDR_FR, ADDR_RF, ADDR_LR, ADDR_RL = f"10.232.{ID}.1", f"10.232.{ID}.2", f"10.233.{ID}.1", f"10.233.{ID}.2"


def sh(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=20)


def _hosts(names: list[str], links: list[tuple[str, str, str, str]]):
    """Network namespaces ``names`` joined by veth pairs, each link ``(ns_a, addr_a, ns_b, addr_b)``
    a /30 of its own; removed afterwards. Skips, with the reason, where they cannot be made."""
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    made = sh("ip", "netns", "add", names[0])
    if made.returncode != 0:
        pytest.skip(f"cannot create network namespaces here: {made.stderr.strip()}")
    try:
        steps = [("ip", "netns", "add", name) for name in names[1:]]
        for k, (ns_a, addr_a, ns_b, addr_b) in enumerate(links):
            a, b = f"va{ID}x{k}", f"vb{ID}x{k}"
            steps += [
                ("ip", "link", "add", a, "type", "veth", "peer", "name", b),
                ("ip", "link", "set", a, "netns", ns_a),
                ("ip", "link", "set", b, "netns", ns_b),
                ("ip", "-n", ns_a, "addr", "add", f"{addr_a}/30", "dev", a),
                ("ip", "-n", ns_b, "addr", "add", f"{addr_b}/30", "dev", b),
                ("ip", "-n", ns_a, "link", "set", a, "up"),
                ("ip", "-n", ns_b, "link", "set", b, "up"),
            ]
        steps += [("ip", "-n", name, "link", "set", "lo", "up") for name in names]
        for step in steps:
            result = sh(*step)
            if result.returncode != 0:
                pytest.skip(f"cannot set up the veth pairs ({' '.join(step)}): {result.stderr.strip()}")
        yield
    finally:
        for name in names:
            sh("ip", "netns", "del", name)


@pytest.fixture
def two_hosts():
    yield from _hosts([NS_F, NS_L], [(NS_F, ADDR_F, NS_L, ADDR_L)])


@pytest.fixture
def three_hosts():
    """The robot PC, the Omni PC and a router both reach; the two PCs cannot reach each other."""
    yield from _hosts([NS_F, NS_L, NS_R], [(NS_F, ADDR_FR, NS_R, ADDR_RF), (NS_L, ADDR_LR, NS_R, ADDR_RL)])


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


# A client session in a namespace, with a certificate's configuration (or none: "-"), doing one thing and
# printing one JSON line: watch ``measured`` for a while, put on a key many times, or try to connect.
CLIENT = """
import json, sys, time
import msgpack, numpy as np, zenoh
from bench.attacks import servo
from bridge.session import open_session
config_file, endpoint, action = sys.argv[1:4]
if config_file.endswith("ca.pem"):  # no certificate of its own, but it trusts the CA: only mutual TLS refuses it
    c = zenoh.Config()
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(config_file))
else:
    c = zenoh.Config() if config_file == "-" else zenoh.Config.from_file(config_file)
c.insert_json5("connect/endpoints", json.dumps([endpoint]))
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("mode", '"client"')
c.insert_json5("scouting/multicast/enabled", "false")
if action == "connect":
    try:
        zenoh.open(c).close()
        print(json.dumps({"connected": True}))
    except zenoh.ZError as exc:
        print(json.dumps({"connected": False, "error": str(exc)}))
    sys.exit()
with open_session(c, wait=True, wait_s=30.0) as s:
    if action == "watch":
        got = []
        s.declare_subscriber("sher/sher21/measured", lambda m: got.append(msgpack.unpackb(m.payload.to_bytes())))
        print("watching", flush=True)
        time.sleep(float(sys.argv[4]))
        tips = np.array([m["tip"] for m in got])
        print(json.dumps({"samples": len(got), "leaders": sorted({str(m["leader"]) for m in got}),
                          "states": sorted({m["state"] for m in got}),
                          "moved_um": 1e6 * float(np.max(np.linalg.norm(tips - tips[0], axis=1)))}))
    else:  # attack: the leader's scale and a hijacking stream under its id (a new epoch, 4 mm ahead)
        t0 = time.monotonic_ns()
        for k in range(200):
            s.put("sher/sher21/leader/scale/omni-1", msgpack.packb(1.0))
            s.put("sher/sher21/servo_cr/omni-1", servo("omni-1", 10**12, k + 1, t0, (0.0, 0.004, 0.0)))
            time.sleep(0.001)
        print(json.dumps({"put": 400}))
"""


def test_through_a_router_on_a_third_host_with_certificates(three_hosts, tmp_path):
    """The robot PC and the Omni PC reach only a router, with the certificates of ``sher-teleop certs
    --leader omni-1 --leader omni-2 --router ...``: omni-1 drives the robot through it; omni-2's
    certificate can neither change omni-1's scale nor move the tip on omni-1's stream; a client
    without a certificate cannot connect, over TLS though it trusts the CA (the router asks for a
    client certificate) nor over TCP, so it moves nothing."""
    from bridge.certs import make_certs

    certs = tmp_path / "certs"
    make_certs(certs, [ADDR_FR], leaders=["omni-1", "omni-2"], router_hosts=[ADDR_RF, ADDR_RL])
    router_f, router_l = f"tls/{ADDR_RF}:7447", f"tls/{ADDR_RL}:7447"
    procs = Procs(tmp_path)

    def client(ns: str, config: str, *args: str) -> subprocess.Popen:
        file = config if config in ("-", "ca.pem") else f"{config}.json5"
        file = file if file == "-" else str(certs / file)
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-c", CLIENT, file, *args], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip

    def status() -> dict | None:
        result = subprocess.run(
            ["ip", "netns", "exec", NS_L, sys.executable, "-m", "sher_teleop", "status", "--json",
             "--zenoh", str(certs / "monitor.json5"), "--connect", router_l, "--timeout", "1"],
            cwd=ROOT, capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        return json.loads(result.stdout) if result.returncode == 0 else None

    try:
        procs.start("router", "--zenoh", str(certs / "router.json5"), "--listen", router_f, "--listen", router_l,
                    name="router", prefix=("ip", "netns", "exec", NS_R))  # fmt: skip
        procs.start("follower", "--zenoh", str(certs / "follower.json5"), "--connect", router_f,
                    "--mode", "teleoperation", name="follower", prefix=("ip", "netns", "exec", NS_F))  # fmt: skip
        procs.start("leader", "--zenoh", str(certs / "omni-1.json5"), "--connect", router_l, "--device", "sim",
                    "--leader-id", "omni-1", "--set", "sim.operator.task=line",
                    "--set", "sim.operator.line_m=[0.0, 0.0, 0.0]", name="leader",
                    prefix=("ip", "netns", "exec", NS_L))  # fmt: skip

        def following():
            doc = status()
            f = (doc or {}).get("follower") or {}
            ok = f.get("leader") == "omni-1" and f.get("state") == "following" and len(doc["leaders"]) == 1
            return doc if ok else None

        before = wait_until(following, 90, "the follower to follow omni-1 through the router", 0.5)
        scale = before["leaders"][0]["scale"]
        watch = client(NS_L, "monitor", router_l, "watch", "4")
        assert watch.stdout.readline().strip() == "watching", watch.stderr.read()
        attack = client(NS_L, "omni-2", router_l, "attack")
        bare = [client(NS_L, "ca.pem", router_l, "connect"), client(NS_L, "-", f"tcp/{ADDR_RL}:7447", "connect")]
        assert json.loads(attack.communicate(timeout=60)[0]) == {"put": 400}
        for p in bare:
            assert json.loads(p.communicate(timeout=60)[0])["connected"] is False
        seen = json.loads(watch.communicate(timeout=60)[0])
        assert seen["samples"] > 1000 and seen["leaders"] == ["omni-1"] and seen["states"] == ["following"], seen
        assert seen["moved_um"] < 200, seen  # the hijack asked 4 mm; holding still, tracking noise is tens of um
        after = wait_until(following, 30, "the follower still following omni-1", 0.5)
        assert after["leaders"][0]["scale"] == scale  # omni-2 could not set it
        assert after["follower"]["latency"]["received"] > before["follower"]["latency"]["received"]
        control = client(NS_L, "omni-1", router_l, "attack")  # its own certificate: the scale put is taken
        control.communicate(timeout=60)
        changed = wait_until(lambda: (d := status()) and d["leaders"] and d["leaders"][0]["scale"] == 1.0 and d, 30,
                             "omni-1's own certificate to set its scale")  # fmt: skip
        assert changed["follower"]["leader"] == "omni-1"
    finally:
        procs.cleanup()
