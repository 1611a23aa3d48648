"""Who may serve a link, and the router path as secure as the direct one (issue 31, items 4 and 5).

Reproduced from outside before: every certificate carried the robot PC's names and server use, so a
leader's or the monitor's, listening, was taken by a real leader as the robot (515 samples sent to
it); and `sher-teleop router` listened on every interface with no access control, through which a
client with no certificate changed the scale, answered status and moved the tip 3.0 mm."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from bench.attacks import servo
from bridge.certs import make_certs
from bridge.session import TransportError, open_session
from sher_teleop.cli import main
from tests.processes import Procs, Watcher, free_port, status, wait_until, zenoh_config
from tests.test_security import session_with

ROBOT = "sher21"


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    directory = tmp_path_factory.mktemp("certs")
    make_certs(directory, ["robot-pc.example"], leaders=["leader", "L2"], operators=["nurse"],
               router_hosts=["router.example"])  # fmt: skip
    return directory


def test_a_router_without_certificates_refuses_a_network_endpoint(capsys):
    for endpoint in ("tcp/0.0.0.0:7447", "tcp/192.168.1.20:7447"):
        assert main(["router", "--listen", endpoint, "--duration", "0.1"]) == 2
        err = capsys.readouterr().err
        assert "refusing to start" in err and endpoint in err and "--insecure" in err


@pytest.mark.network
@pytest.mark.parametrize("server", ["leader", "L2", "monitor", "nurse"])
def test_no_certificate_but_the_followers_and_the_routers_can_pose_as_them(certs, server):
    """A node with a leader's, an operator's or the monitor's certificate listens where the robot PC
    should be: a leader that connects there refuses it (the handshake fails: a client's certificate
    names no host and may not serve), so not one sample reaches it."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with session_with(certs / f"{server}.json5", listen=[endpoint], mode="peer") as fake:
        got = []
        fake.declare_subscriber("sher/**", lambda s: got.append(s))
        with pytest.raises(TransportError, match="no follower or router answers"):
            session_with(certs / "leader.json5", connect=[endpoint], wait_s=2.0)
        assert got == []
    for real in ("follower", "router"):  # control: these two may serve
        endpoint = f"tls/127.0.0.1:{free_port()}"
        with session_with(certs / f"{real}.json5", listen=[endpoint]):
            session_with(certs / "leader.json5", connect=[endpoint], wait_s=5.0).close()


@pytest.mark.network
def test_through_a_router_with_certificates_the_leader_drives_and_no_one_else_does(certs, tmp_path):
    """Follower and leader as clients of a router that holds the rules: the leader drives the robot;
    L2's certificate can neither set the leader's scale nor move the tip on the leader's stream; a
    client without a certificate cannot connect at all."""
    procs = Procs(tmp_path)
    router = f"tls/127.0.0.1:{free_port()}"
    try:
        procs.start("router", "--zenoh", str(certs / "router.json5"), "--listen", router, name="router")
        procs.start("follower", "--zenoh", str(certs / "follower.json5"), "--connect", router,
                    "--mode", "teleoperation", name="follower")  # fmt: skip
        procs.start("leader", "--zenoh", str(certs / "leader.json5"), "--connect", router, "--device", "sim",
                    "--leader-id", "leader", "--set", "sim.operator.task=line",
                    "--set", "sim.operator.line_m=[0.0, 0.0, 0.0]", name="leader")  # fmt: skip
        with session_with(certs / "monitor.json5", connect=[router]) as monitor:
            watch = Watcher(monitor)
            injected: list[dict] = []
            monitor.declare_subscriber(f"sher/{ROBOT}/servo_cr/leader",
                                       lambda m: injected.append(msgpack.unpackb(m.payload.to_bytes())))  # fmt: skip
            following = "the follower following the leader through the router"
            wait_until(lambda: (m := watch.last()) is not None and m["state"] == "following"
                       and m["leader"] == "leader", 60, following)  # fmt: skip
            tip0 = np.array(watch.last()["tip"])
            t_attack, t0 = time.monotonic(), time.monotonic_ns()
            with session_with(certs / "L2.json5", connect=[router]) as l2:
                for k in range(200):
                    l2.put(f"sher/{ROBOT}/leader/scale/leader", msgpack.packb(1.0))
                    l2.put(f"sher/{ROBOT}/servo_cr/leader", servo("leader", 10**12, k + 1, t0))  # a new epoch
                    time.sleep(0.001)
            bare = zenoh_config(connect=[router])
            bare.insert_json5("mode", '"client"')  # (a client opens only with a link: a peer would keep trying)
            with pytest.raises(zenoh.ZError, match="Unable to connect"):  # no certificate: no link
                zenoh.open(bare)
            time.sleep(0.3)

            def both():
                answer = status(monitor)
                return answer if answer["follower"] is not None and len(answer["leaders"]) == 1 else None

            s = wait_until(both, 10, "the follower's and the leader's status through the router")
            assert s["leaders"][0]["scale"] == pytest.approx(0.2)  # L2 could not set it
            # nor did its stream pass the router: no one behind it saw one of its 200 samples (the core's count of
            # conflicting samples may hold a few of the leader's own around a hold on a loaded machine)
            assert injected and [m for m in injected if m.get("epoch") == 10**12] == []  # (the leader's own: seen)
            assert s["follower"]["rejected"].get("conflicting_stream", 0) < 20
            assert {m["leader"] for m in watch.since(t_attack)} <= {"leader", None}
            assert np.linalg.norm(np.array(watch.last()["tip"]) - tip0) < 2e-4
            with session_with(certs / "leader.json5", connect=[router]) as operator:  # control: its own certificate

                def scaled() -> bool:
                    operator.put(f"sher/{ROBOT}/leader/scale/leader", msgpack.packb(0.05))
                    return watch.last("leader")["scale"] == pytest.approx(0.05)

                wait_until(scaled, 10, "the scale put with the leader's certificate to be taken")
    finally:
        procs.cleanup()


@pytest.mark.network
def test_a_client_node_waits_for_its_hub_no_longer_than_it_was_asked_to_run():
    """Found by review: ``record --duration 2`` with nothing at its endpoint waited for ever."""
    c = zenoh_config(connect=[f"tcp/127.0.0.1:{free_port()}"])
    c.insert_json5("mode", '"client"')
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="no follower or router answers"):
        open_session(c, wait=True, wait_s=0.6)
    assert 0.5 <= time.monotonic() - t0 < 10
    assert main(["record", "--client", "--connect", f"tcp/127.0.0.1:{free_port()}", "--out", "/dev/null",
                 "--duration", "0.6"]) == 2  # fmt: skip


@pytest.mark.network
@pytest.mark.parametrize("hub", ["router", "follower"])
def test_a_flood_of_one_senders_commands_is_dropped_where_it_comes_in_and_takes_no_others_rate(certs, hub):
    """Through a router, a flood of mode requests from the second leader's certificate (60,000 a
    second, its own key, which the rules allow) delayed the 1 kHz streams it carries past the
    follower's watchdog (a hold). Every hub now forwards at most ``COMMAND_RATE_HZ`` of each
    sender's command puts, per sender: the real leader's requests still pass during the flood."""
    from bridge.certs import COMMAND_RATE_HZ

    endpoint = f"tls/127.0.0.1:{free_port()}"
    got = {"L2": 0, "leader": 0}
    lock = threading.Lock()

    def count(sample):
        with lock:
            got[str(sample.key_expr).rsplit("/", 1)[1]] += 1

    with session_with(certs / f"{hub}.json5", listen=[endpoint]) as served:
        # (the follower's certificate subscribes to the command keys, here through the hub or as it)
        watcher = served if hub == "follower" else session_with(certs / "follower.json5", connect=[endpoint])
        watcher.declare_subscriber(f"sher/{ROBOT}/follower/mode/*", count)
        with session_with(certs / "L2.json5", connect=[endpoint]) as flood, \
                session_with(certs / "leader.json5", connect=[endpoint]) as real:  # fmt: skip
            time.sleep(0.5)  # routes established
            t0, sent = time.monotonic(), 0
            while time.monotonic() - t0 < 1.0:
                flood.put(f"sher/{ROBOT}/follower/mode/L2", msgpack.packb("cooperative"))
                sent += 1
                if sent % 500 == 0:
                    real.put(f"sher/{ROBOT}/follower/mode/leader", msgpack.packb("teleoperation"))
            elapsed = time.monotonic() - t0
            time.sleep(0.3)
        if watcher is not served:
            watcher.close()
    assert sent > 20 * COMMAND_RATE_HZ, sent  # (a flood: else nothing is shown)
    assert 1 <= got["L2"] <= COMMAND_RATE_HZ * elapsed + 3, (got, sent)
    assert got["leader"] >= min(sent // 500, COMMAND_RATE_HZ * elapsed) * 0.5, (got, sent)


@pytest.mark.network
def test_a_flood_on_a_leaders_own_stream_key_is_cut_to_a_ceiling_far_above_its_rate(certs):
    """Through a router, 300,000-430,000 puts a second on the second leader's own ``servo_cr`` key
    (which the rules allow) delayed the engaged leader's samples 160-190 ms (a hold): the hubs now
    forward at most ``STREAM_CEILING_HZ`` of each leader's stream (4x the 1 kHz a leader sends)."""
    from bridge.certs import STREAM_CEILING_HZ

    endpoint = f"tls/127.0.0.1:{free_port()}"
    got = [0]
    with session_with(certs / "router.json5", listen=[endpoint]):
        with session_with(certs / "follower.json5", connect=[endpoint]) as watcher:
            watcher.declare_subscriber(f"sher/{ROBOT}/servo_cr/L2", lambda s: got.__setitem__(0, got[0] + 1))
            with session_with(certs / "L2.json5", connect=[endpoint]) as flood:
                pub = flood.declare_publisher(f"sher/{ROBOT}/servo_cr/L2")
                time.sleep(0.5)
                t0, sent = time.monotonic(), 0
                while time.monotonic() - t0 < 1.0:
                    pub.put(b"\x00" * 100)
                    sent += 1
                elapsed = time.monotonic() - t0
                time.sleep(0.3)
    assert sent > 4 * STREAM_CEILING_HZ["servo_cr"], sent  # (a flood: else nothing is shown)
    assert 1 <= got[0] <= STREAM_CEILING_HZ["servo_cr"] * elapsed * 1.1 + 10, (got, sent)
