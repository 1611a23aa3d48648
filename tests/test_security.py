"""Mutual TLS and access control with real sessions: the leader drives the follower; an
intruder without a certificate cannot connect; one with the monitor's certificate is read-
only: its servo_cr samples never move the tip."""

from __future__ import annotations

import json
import time

import msgpack
import numpy as np
import pytest
import zenoh

from sher_teleop.certs import make_certs
from tests.processes import Procs, Watcher, free_port, status, wait_until

pytestmark = pytest.mark.network


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    directory = tmp_path_factory.mktemp("certs")
    make_certs(directory, ["robot-pc.example"])
    return directory


def session_with(config_path, endpoint: str) -> zenoh.Session:
    c = zenoh.Config.from_file(str(config_path))
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(c)


def intruder_samples(k0: int, count: int = 400):
    """servo_cr samples that would move the tip 2 mm along y if anyone took them."""
    t0, epoch = time.monotonic_ns(), int(time.time() * 1000) + 10**9
    for k in range(k0, k0 + count):
        yield msgpack.packb({
            "v": 2, "leader": "intruder", "epoch": epoch, "seq": k, "t": time.monotonic_ns(), "t0": t0,
            "engaged": True, "scale": 1.0, "dp": [0, 0, 0], "dr": [0, 0, 0], "cp": [0, 0.002, 0], "cr": [0, 0, 0],
        })  # fmt: skip


def test_certificates_name_the_roles_and_keys_are_private(certs):
    from cryptography import x509

    for role in ("follower", "leader", "monitor"):
        cert = x509.load_pem_x509_certificate((certs / f"{role}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == role
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in names.get_values_for_type(x509.DNSName)
        assert "robot-pc.example" in names.get_values_for_type(x509.DNSName)
        assert (certs / f"{role}.key").stat().st_mode & 0o077 == 0
        config = (certs / f"{role}.json5").read_text()
        assert '"enable_mtls": true' in config and '"protocols": [\n        "tls"' in config


def test_only_the_leader_certificate_moves_the_robot(certs, tmp_path):
    procs = Procs(tmp_path)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    try:
        procs.start("follower", "--config", str(certs / "follower.json5"), "--listen", endpoint,
                    "--mode", "teleoperation", name="follower")  # fmt: skip
        with session_with(certs / "monitor.json5", endpoint) as monitor:
            watch = Watcher(monitor)
            wait_until(lambda: watch.last() is not None, 30, "the monitor to see the follower over mTLS")
            start = np.array(watch.last()["tip"])
            # 1. an intruder with the monitor's certificate: connected, read-only
            pub = monitor.declare_publisher("sher/sher21/servo_cr")
            for payload in intruder_samples(1):
                pub.put(payload)
                time.sleep(0.001)
            monitor.put("sher/sher21/follower/mode", msgpack.packb("cooperative"))
            time.sleep(0.3)
            follower_status = status(monitor)["follower"]  # it can query ...
            assert follower_status["state"] == "idle"
            assert np.linalg.norm(np.array(watch.last()["tip"]) - start) < 1e-6  # ... but not command
            assert "intruder" not in follower_status["leaders_seen"]
            assert follower_status["mode"] == "teleoperation" and follower_status["last_mode_request"] is None
            # 2. an intruder with no certificate from the CA cannot even connect
            bare = zenoh.Config()
            bare.insert_json5("scouting/multicast/enabled", "false")
            bare.insert_json5("connect/endpoints", json.dumps([endpoint]))
            bare.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
            bare.insert_json5("connect/timeout_ms", "2000")
            try:
                with zenoh.open(bare) as stranger:
                    got = []
                    stranger.declare_subscriber("sher/sher21/measured", lambda s: got.append(1))
                    spub = stranger.declare_publisher("sher/sher21/servo_cr")
                    for payload in intruder_samples(1000):
                        spub.put(payload)
                    time.sleep(0.5)
                    assert got == [], "a peer without a certificate received samples"
            except zenoh.ZError:
                pass  # refused outright: also fine
            assert np.linalg.norm(np.array(watch.last()["tip"]) - start) < 1e-6
            # control: the very same samples sent with the leader's certificate are taken
            with session_with(certs / "leader.json5", endpoint) as trusted:
                tpub = trusted.declare_publisher("sher/sher21/servo_cr")
                # the epoch begins at the first sample: only once the route to the follower exists
                wait_until(lambda: tpub.matching_status.matching, 10, "the follower's subscription over mTLS")
                samples = intruder_samples(5000, count=2000)

                def taken() -> bool:
                    tpub.put(next(samples))
                    return watch.last()["leader"] == "intruder"

                wait_until(taken, 10, "the same samples to be taken with the leader's certificate")
            # 3. the leader's certificate drives the follower
            procs.start("leader", "--config", str(certs / "leader.json5"), "--connect", endpoint,
                        "--listen", "tls/127.0.0.1:0", "--device", "sim", "--leader-id", "L1",
                        "--set", "sim.operator.task=line", name="leader")  # fmt: skip
            wait_until(lambda: watch.last()["state"] == "following" and watch.last()["leader"] == "L1", 30, "following")
            wait_until(lambda: np.linalg.norm(np.array(watch.last()["tip"]) - start) > 5e-4, 20, "the tip moving")
            # the monitor cannot change the leader's scale either
            for _ in range(20):
                monitor.put("sher/sher21/leader/scale", msgpack.packb(0.05))
                time.sleep(0.02)
            time.sleep(0.3)
            assert watch.last("leader")["scale"] == pytest.approx(0.2)
            # control: the same put with the leader's certificate is taken
            with session_with(certs / "leader.json5", endpoint) as trusted:

                def scaled() -> bool:
                    trusted.put("sher/sher21/leader/scale", msgpack.packb(0.05))
                    return watch.last("leader")["scale"] == pytest.approx(0.05)

                wait_until(scaled, 10, "the scale put with the leader's certificate to be taken")
    finally:
        procs.cleanup()
