"""Arbitrary bytes on every key the running nodes listen on: nothing crashes, nothing
moves the robot, each kind is counted in status and logged once."""

from __future__ import annotations

import math
import time

import msgpack
import numpy as np
import pytest
import zenoh

from tests.processes import Procs, Watcher, free_port, status, wait_until, zenoh_config

pytestmark = pytest.mark.network

GARBAGE = [
    b"",
    b"\xc1\xc1",
    b"\x93\x01\x02",  # truncated array
    msgpack.packb({"v": 3, "leader": "L1"})[:-3],  # truncated map
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"v": 99, "leader": "L1", "epoch": 1}),  # wrong schema version
    msgpack.packb({"v": 3, "leader": "L1", "epoch": "x", "seq": 1, "t": 1, "engaged": True, "scale": 0.2,
                   "dp": [0, 0], "dr": [0, 0, 0], "cp": [0, 0, 0], "cr": [0, 0, 0]}),  # wrong types and shapes
    msgpack.packb({"v": 3, "leader": "L1", "epoch": 1, "seq": 1, "t": 1, "engaged": True, "scale": 0.2,
                   "dp": [math.nan, 0, 0], "dr": [0, 0, 0], "cp": [math.inf, 0, 0], "cr": [0, 0, 0]}),
    msgpack.packb({"v": 3, "leader": "L1", "epoch": 1, "seq": 1, "t": 1, "engaged": True, "scale": 0.2,
                   "dp": [0, 0, 0], "dr": [0, 0, 0], "cp": [1e300, 0, 0], "cr": [0, 0, 0]}),  # huge
    bytes(range(256)) * 60,  # 15,360 B: too large for the decoder (MAX_PAYLOAD_BYTES), small enough for Zenoh
]  # fmt: skip
OVERSIZED = bytes(range(256)) * 250  # 64,000 B: over the nodes' max_message_size, dropped inside Zenoh, never counted


@pytest.fixture
def nodes(tmp_path):
    procs = Procs(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    f = procs.start("follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation", name="follower")
    leader = procs.start(
        "leader", "--device", "sim", "--leader-id", "L1", "--listen", "tcp/127.0.0.1:0", "--connect", endpoint,
        "--no-multicast", "--set", "sim.operator.task=line", "--set", "sim.operator.line_speed_m_s=0.002",
        name="leader",
    )  # fmt: skip
    try:
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            yield procs, f, leader, session
    finally:
        procs.cleanup()


def test_garbage_on_every_key_is_counted_logged_once_and_moves_nothing(nodes):
    procs, follower, leader, session = nodes
    watch = Watcher(session)
    seen: list[bytes] = []  # the engaged leader's samples, one to replay
    session.declare_subscriber("sher/sher21/servo_cr/L1", lambda smp: seen.append(smp.payload.to_bytes()))
    wait_until(lambda: (m := watch.last()) is not None and m["state"] == "following", 30, "following")
    wait_until(lambda: seen and msgpack.unpackb(seen[-1])["engaged"], 5, "an engaged sample of the leader")
    old = msgpack.unpackb(seen[-1])
    # BLOCK: a put this session's own queue drops (Zenoh's default when congested, as it is behind
    # the fragments of OVERSIZED on a loaded machine) would be missing from the exact counts below
    block = zenoh.CongestionControl.BLOCK
    for key in ("sher/sher21/servo_cr/L1", "sher/sher21/follower/mode/L1", "sher/sher21/leader/scale/L1"):
        for _ in range(3):
            for payload in (*GARBAGE, OVERSIZED):
                session.put(key, payload, congestion_control=block)
    for payload in GARBAGE[:4]:
        list(session.get("sher/sher21/status/*", payload=payload, timeout=1.0))
    # valid samples in the engaged leader's name (without TLS anyone may speak for any leader id:
    # docs/security.md): an old sample replayed with another cp, and the same with an older epoch. One
    # sender never sends a seq twice with other content nor goes back an epoch: the follower holds
    replays = [msgpack.packb({**old, "epoch": epoch, "cp": [0.01, 0, 0]}) for epoch in (old["epoch"], old["epoch"] - 1)]

    def replay() -> None:  # the follower reads the newest sample per leader: the real one may displace a replay
        for payload in replays:
            session.put("sher/sher21/servo_cr/L1", payload)
            time.sleep(0.0005)

    replay()

    def counted():
        s = status(session)
        counts = (s["follower"] or {}).get("wire_rejected", {}).get("counts", {})
        scale = [d.get("rejected", {}).get("counts", {}).get("leader/scale", 0) for d in s["leaders"]]
        n = 3 * len(GARBAGE)
        enough = counts.get("servo_cr", 0) >= n and counts.get("follower/mode", 0) >= n and scale and scale[0] >= n
        return s if enough else None

    s = wait_until(counted, 30, "the rejections to be counted")  # generous: status queries are slow on a loaded machine
    f, (leader_status,) = s["follower"], s["leaders"]
    assert follower.poll() is None and leader.poll() is None  # nothing crashed
    assert f["state"] == "following" and f["leader"] == "L1"

    def core(kind):
        return (status(session)["follower"] or {}).get("rejected", {}).get(kind, 0)  # None: a reply lost to load

    wait_until(lambda: replay() or core("conflicting_stream") >= 1, 30, "the replays taken for a second stream")
    assert "two streams claim leader 'L1'" in procs.log(follower)
    # every item counted once, and OVERSIZED never reached a callback (it would count 3 more)
    wire = status(session)["follower"]["wire_rejected"]["counts"]
    assert (wire["servo_cr"], wire["follower/mode"]) == (3 * len(GARBAGE), 3 * len(GARBAGE))
    assert leader_status["rejected"]["counts"].get("leader/scale", 0) == 3 * len(GARBAGE)
    assert all(isinstance(r, str) and r for r in f["wire_rejected"]["last_reason"].values())
    # the robot kept following its leader only: no jump, no motion along y
    samples = [m for m in watch.since(0.0) if m["state"] == "following"]
    tips = np.array([m["tip"] for m in samples])
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    dts = np.diff([m["t"] for m in samples]) * 1e-9
    assert (steps <= 0.005 * dts + 1e-6).all()
    assert np.ptp(tips[:, 1]) < 2e-4  # tracking wobble only; a hijack would move millimetres
    # logged once per kind, however many arrived
    log = procs.log(follower)
    kinds = status(session)["follower"]["wire_rejected"]["counts"]
    assert set(kinds) >= {"servo_cr", "follower/mode"}
    assert log.count("further rejections of this kind are only counted") == len(kinds)
