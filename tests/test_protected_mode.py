"""Secure unless asked otherwise: without certificates the follower and the leader refuse
non-loopback endpoints and multicast scouting unless `--insecure`, and then warn in one line."""

from __future__ import annotations

import json

import pytest

from bridge.certs import make_certs
from bridge.session import INSECURE_WARNING, build_config, exposure, guard, is_loopback
from common.errors import SherTeleopError
from tests.processes import Procs, free_port, wait_until


@pytest.mark.parametrize(
    "endpoint, loopback",
    [
        ("tcp/127.0.0.1:7447", True), ("tcp/127.3.2.1:0", True), ("tcp/[::1]:7447", True),
        ("tls/localhost:7447", True), ("unixsock-stream//tmp/sock", True), ("tcp/127.0.0.1:7447#iface=lo", True),
        ("tcp/0.0.0.0:7447", False), ("tcp/[::]:0", False), ("tcp/192.168.1.20:7447", False),
        ("udp/10.0.0.1:7447", False), ("tcp/robot-pc:7447", False),
    ],
)  # fmt: skip
def test_loopback_endpoints_are_told_apart(endpoint, loopback):
    assert is_loopback(endpoint) is loopback


def test_the_default_configuration_stays_on_loopback():
    assert exposure(build_config()) == []
    assert json.loads(build_config().get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize(
    "listen, connect, multicast",
    [(["tcp/0.0.0.0:7447"], [], None), ([], ["tcp/192.168.1.20:7447"], None), ([], [], True)],
)
def test_exposure_without_certificates_is_refused_unless_insecure(listen, connect, multicast, caplog):
    config = build_config(None, listen, connect, multicast=multicast)
    with pytest.raises(SherTeleopError, match="anyone on the network command the robot"):
        guard(config, insecure=False)
    import logging

    log = logging.getLogger("test.protected")
    with caplog.at_level(logging.WARNING, logger="test.protected"):
        guard(config, insecure=True, log=log)
    assert [r.getMessage().startswith(INSECURE_WARNING) for r in caplog.records] == [True]


def test_a_custom_file_without_listen_endpoints_listens_everywhere_and_is_refused(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }')
    assert exposure(build_config(path)) == ["listen tcp/[::]:0"]


def test_mutual_tls_configurations_may_listen_on_the_network(tmp_path):
    make_certs(tmp_path, [])
    config = build_config(tmp_path / "follower.json5", ["tls/0.0.0.0:7447"], ["tls/192.168.1.20:7447"])
    assert exposure(config) == []
    plain = build_config(tmp_path / "follower.json5", ["tcp/0.0.0.0:7447"])  # a plain link beside TLS
    assert exposure(plain) == ["listen tcp/0.0.0.0:7447"]


@pytest.mark.network
def test_the_nodes_refuse_network_endpoints_without_certificates(tmp_path):
    procs = Procs(tmp_path)
    try:
        refused = procs.start("follower", "--listen", f"tcp/0.0.0.0:{free_port()}", "--no-realtime", name="refused")
        assert refused.wait(60) == 2
        assert "refusing to start" in procs.log(refused) and "--insecure" in procs.log(refused)
        leader = procs.start("leader", "--connect", "tcp/192.168.255.254:7447", "--no-realtime", name="leader")
        assert leader.wait(60) == 2 and "refusing to start" in procs.log(leader)
        # --insecure is taken (on loopback there is nothing to warn about; the warning itself is
        # checked above: no test may expose a port or send traffic off the machine)
        p = procs.start("follower", "--listen", f"tcp/127.0.0.1:{free_port()}", "--insecure", "--no-realtime",
                        name="insecure")  # fmt: skip
        wait_until(lambda: "follower sher21 up" in procs.log(p), 60, "the follower up")
        assert "anyone on the network" not in procs.log(p)
    finally:
        procs.cleanup()
