"""Mutual TLS and deny-by-default access control with real sessions (docs/security.md).

Every certificate `sher-teleop certs` writes is tried as an attacker would: puts on wildcard
key expressions (`**`, `*/<robot>/<key>`, `sher/<robot>/*`, `sher/<robot>/**`, `$*` chunks)
reach no subscriber; each leader certificate may put only under its own id, and a sample
whose payload names another leader is dropped; only the follower's certificate may hold the
follower's token or answer its status. Then the same against running nodes: nothing moves
the robot, changes the scale or mode, or pushes the stylus."""

from __future__ import annotations

import json
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from bench.attacks import servo, spoofed_measured, wildcards
from bridge.certs import leader_common_name, make_certs
from bridge.session import open_session
from tests.processes import Procs, Watcher, free_port, status, wait_until

pytestmark = pytest.mark.network

ROBOT = "sher21"
KEYS = ("servo_cr/leader", "follower/mode/leader", "leader/scale/leader", "measured")  # what the nodes take


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    directory = tmp_path_factory.mktemp("certs")
    make_certs(directory, ["robot-pc.example"], leaders=["leader", "L2"], operators=["nurse"])
    return directory


def session_with(config_path, connect=(), listen=(), mode: str | None = None, wait_s: float = 30.0) -> zenoh.Session:
    """A session with this configuration (``mode`` over its own); a client asks again until what it
    connects to answers, for up to ``wait_s`` (as a node does: bridge.session.open_session)."""
    c = zenoh.Config.from_file(str(config_path))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if mode is not None:
        c.insert_json5("mode", json.dumps(mode))
    return open_session(c, wait=True, wait_s=wait_s)


def attack_payloads() -> list[bytes]:
    t0 = time.monotonic_ns()
    return [servo("leader", 10**12, 1, t0), msgpack.packb("cooperative"), msgpack.packb(0.05), spoofed_measured()]


def test_a_name_too_long_for_its_certificate_is_refused_before_anything_is_written(tmp_path):
    """Found by review: ids may have 64 characters but a certificate's name not more: a leader of 58 or an
    operator of 56 raised halfway through, the CA and the first nodes' files written."""
    from common.errors import SherTeleopError

    for kind, n in (("leaders", 58), ("operators", 56)):
        with pytest.raises(SherTeleopError, match="at most"):
            make_certs(tmp_path / kind, [], **{kind: ["x" * n]})
        assert not (tmp_path / kind).exists() or not any((tmp_path / kind).iterdir())
    make_certs(tmp_path / "ok", [], leaders=["x" * 57], operators=["y" * 55])


def test_certificates_name_the_nodes_and_keys_are_private(certs):
    from cryptography import x509

    for name, cn in (
        ("follower", "follower"),
        ("monitor", "monitor"),
        ("leader", "leader-leader"),
        ("L2", "leader-L2"),
    ):
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == cn
        usages = set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
        if name == "follower":  # the robot PC's names, and it alone may serve a link (found by an attack:
            # every certificate served under the robot PC's names, and a leader took a monitor's as the robot)
            names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert "localhost" in names.get_values_for_type(x509.DNSName)
            assert "robot-pc.example" in names.get_values_for_type(x509.DNSName)
            assert usages == {x509.oid.ExtendedKeyUsageOID.SERVER_AUTH, x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH}
        else:
            assert usages == {x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH}
            with pytest.raises(x509.ExtensionNotFound):
                cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
        assert (certs / f"{name}.key").stat().st_mode & 0o077 == 0
        config = json.loads((certs / f"{name}.json5").read_text().split("\n", 1)[1])
        link = config["transport"]["link"]
        assert link["tls"]["enable_mtls"] and link["protocols"] == ["tls"]
        assert link["rx"]["max_message_size"] <= 70_000
        assert config["access_control"]["default_permission"] == "deny"
        assert config["mode"] == ("peer" if name == "follower" else "client")
    assert leader_common_name("L2") == "leader-L2"


class Victim:
    """A session with a role's certificate holding that role's subscriptions; records what arrives.
    The follower's listens (it is the hub: its access control checks what every client sends); every
    other role's is a client of a hub (``hub``: a follower Victim), as the certificates' configurations
    make them (a leader's or the monitor's certificate cannot serve a link)."""

    def __init__(self, certs, name: str, keys: tuple[str, ...], hub: Victim | None = None) -> None:
        if hub is None:
            self.endpoint = f"tls/127.0.0.1:{free_port()}"
            self.session = session_with(certs / f"{name}.json5", listen=[self.endpoint])
        else:
            self.endpoint = hub.endpoint
            self.session = session_with(certs / f"{name}.json5", connect=[hub.endpoint])
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.subs = [self.session.declare_subscriber(f"sher/{ROBOT}/{k}", self._add) for k in keys]

    def _add(self, sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def take(self) -> list[tuple[str, bytes]]:
        with self.lock:
            out, self.got = self.got, []
        return out


def observer_behind_a_hub(certs, keys: tuple[str, ...]) -> tuple[Victim, Victim]:
    """A follower hub with no subscriptions of its own, and a monitor client of it holding ``keys``."""
    hub = Victim(certs, "follower", ())
    return hub, Victim(certs, "monitor", keys, hub=hub)


def test_wildcard_puts_with_any_certificate_reach_no_subscriber(certs):
    """The rules start from deny and allow exact keys: a broader key expression is not inside
    an allowed key, so it is refused for every role (with rules that start from allow and deny
    exact keys, as before, `**` walked around them)."""
    follower = Victim(certs, "follower", ("servo_cr/*", "follower/mode/**"))
    leader = Victim(certs, "leader", ("leader/scale/leader", "measured"), hub=follower)
    try:
        for name in ("follower", "monitor", "leader", "L2"):
            # (the follower's certificate as a client too: two peers with it exchange no declarations)
            with session_with(certs / f"{name}.json5", connect=[follower.endpoint], mode="client") as attacker:
                probe = attacker.declare_publisher(f"sher/{ROBOT}/servo_cr/leader")
                wait_until(lambda p=probe: p.matching_status.matching, 10, f"{name}: a route to the follower")
                time.sleep(0.2)  # the leader victim's routes too (no matching status across both)
                for key in KEYS:
                    for expr in wildcards(key):
                        for payload in attack_payloads():
                            attacker.put(expr, payload)
                # control: an exact key this certificate may put arrives, on the same links
                own = {"follower": "measured", "monitor": None, "leader": "servo_cr/leader", "L2": "servo_cr/L2"}[name]
                if own is not None:

                    def control_arrived(own=own) -> bool:  # (put again each look: a loaded link drops a put)
                        block = zenoh.CongestionControl.BLOCK
                        attacker.put(f"sher/{ROBOT}/{own}", b"control", congestion_control=block)
                        return any(p == b"control" for v in (follower, leader) for _, p in v.got)

                    wait_until(control_arrived, 20,
                               f"{name}'s exact put on {own}")  # fmt: skip
                time.sleep(0.3)
                got = follower.take() + leader.take()
                leaked = [k for k, p in got if p != b"control"]
                assert leaked == [], f"with the {name} certificate, wildcard puts reached {sorted(set(leaked))}"
    finally:
        leader.session.close()
        follower.session.close()


def test_each_leader_certificate_puts_only_under_its_own_id(certs):
    follower = Victim(certs, "follower", ("servo_cr/*",))
    try:
        t0 = time.monotonic_ns()
        with session_with(certs / "L2.json5", connect=[follower.endpoint]) as l2:
            own = l2.declare_publisher(f"sher/{ROBOT}/servo_cr/L2")
            wait_until(lambda: own.matching_status.matching, 10, "L2's route to the follower")
            for key in ("servo_cr/leader", "servo_cr/L2/x", "servo_cr/leader-L2", "servo_cr/follower"):
                l2.put(f"sher/{ROBOT}/{key}", servo("leader", 10**12, 1, t0))

            def arrived() -> bool:  # (put again each look: a loaded link drops a put)
                own.put(b"own key")
                return any(p == b"own key" for _, p in follower.got)

            wait_until(arrived, 20, "L2's put on its own key")
            time.sleep(0.2)
            assert {k for k, _ in follower.take()} == {f"sher/{ROBOT}/servo_cr/L2"}
    finally:
        follower.session.close()


def test_a_leaders_scale_is_set_only_by_its_own_certificate(certs):
    """Found from outside: any leader certificate could put ``leader/scale``, which every leader took
    (omni-2 set engaged omni-1's scale from 0.2 to 1.0). Each leader's scale is now its own key, and
    only that leader's certificate may put there (nor may the follower's or the monitor's)."""
    hub, observer = observer_behind_a_hub(certs, ("leader/scale/*",))
    try:
        for name in ("L2", "follower", "monitor", "leader"):
            with session_with(certs / f"{name}.json5", connect=[hub.endpoint], mode="client") as sender:
                probe = sender.declare_publisher(f"sher/{ROBOT}/leader/scale/leader")
                if name == "follower":  # (its own rules take no leader/scale subscription from a hub: no route)
                    time.sleep(0.5)
                else:
                    wait_until(lambda p=probe: p.matching_status.matching, 10, f"{name}: a route to the observer")
                for key in ("leader/scale/leader", "leader/scale/L2", "leader/scale"):
                    sender.put(f"sher/{ROBOT}/{key}", msgpack.packb(1.0))
                time.sleep(0.3)
                own = {"L2": ["leader/scale/L2"], "leader": ["leader/scale/leader"]}.get(name, [])
                assert sorted(k for k, _ in observer.take()) == [f"sher/{ROBOT}/{k}" for k in own], name
    finally:
        observer.session.close()
        hub.session.close()


def test_mode_and_reset_requests_are_put_only_on_the_senders_own_key(certs):
    """Found from outside: any leader certificate could put follower/mode and follower/reset (one key
    for all), so another leader switched the mode during an engaged leader's hold. Each leader and each
    operator now puts on its own key, from which the follower takes who asks; nobody else may."""
    hub, observer = observer_behind_a_hub(certs, ("follower/mode/**", "follower/reset/**"))
    keys = ("leader", "L2", "operator/nurse", "operator/L2", "")
    try:
        for name in ("L2", "leader", "nurse", "follower", "monitor"):
            with session_with(certs / f"{name}.json5", connect=[hub.endpoint], mode="client") as sender:
                probe = sender.declare_publisher(f"sher/{ROBOT}/follower/mode/leader")
                wait_until(lambda p=probe: p.matching_status.matching, 10, f"{name}: a route to the observer")
                for what in ("mode", "reset"):
                    for key in keys:
                        sender.put(f"sher/{ROBOT}/follower/{what}" + (f"/{key}" if key else ""), msgpack.packb("x"))
                time.sleep(0.3)
                own = {"L2": "L2", "leader": "leader", "nurse": "operator/nurse"}.get(name)
                expected = [] if own is None else [f"sher/{ROBOT}/follower/{w}/{own}" for w in ("mode", "reset")]
                assert sorted(k for k, _ in observer.take()) == expected, name
    finally:
        observer.session.close()
        hub.session.close()


def test_only_the_follower_certificate_holds_its_token_and_answers_its_status(certs):
    hub, observer_victim = observer_behind_a_hub(certs, ())
    observer = observer_victim.session
    try:

        def seen() -> tuple[list, list]:
            tokens = [
                str(r.ok.key_expr) for r in observer.liveliness().get(f"sher/{ROBOT}/alive/**", timeout=1.0) if r.ok
            ]
            replies = [r.ok.payload.to_string() for r in observer.get(f"sher/{ROBOT}/status/**", timeout=1.0) if r.ok]
            return tokens, replies

        for name in ("leader", "L2", "monitor"):
            with session_with(certs / f"{name}.json5", connect=[hub.endpoint]) as spoofer:
                token = spoofer.liveliness().declare_token(f"sher/{ROBOT}/alive/follower")  # noqa: F841 (kept alive)
                q = spoofer.declare_queryable(
                    f"sher/{ROBOT}/status/follower",
                    lambda query: query.reply(f"sher/{ROBOT}/status/follower", json.dumps({"role": "follower"})),
                )  # noqa: F841
                time.sleep(0.5)
                tokens, replies = seen()
                assert f"sher/{ROBOT}/alive/follower" not in tokens and replies == [], (name, tokens, replies)
        # control: the follower's own certificate (the hub's) is seen doing the same
        real = hub.session
        token = real.liveliness().declare_token(f"sher/{ROBOT}/alive/follower")  # noqa: F841
        q = real.declare_queryable(  # noqa: F841
            f"sher/{ROBOT}/status/follower",
            lambda query: query.reply(f"sher/{ROBOT}/status/follower", json.dumps({"role": "follower"})),
        )  # noqa: F841
        wait_until(lambda: seen()[1], 10, "the follower's status over mTLS")
        assert f"sher/{ROBOT}/alive/follower" in seen()[0]
    finally:
        observer.close()
        hub.session.close()


def test_no_certificate_moves_the_running_robot_or_changes_a_setting(certs, tmp_path):
    """Real follower and leader over mTLS; every other certificate attacks with wildcard puts,
    another leader's id, a hijack (seq + 10^9 with the engaged leader's id and epoch) and a
    lockout packet (epoch 2^53, engaged false): the tip follows only its leader, the scale,
    mode and haptic force stay, and the leader drives the robot afterwards."""
    procs = Procs(tmp_path)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    try:
        procs.start("follower", "--zenoh", str(certs / "follower.json5"), "--listen", endpoint,
                    "--mode", "teleoperation", name="follower")  # fmt: skip
        procs.start("leader", "--zenoh", str(certs / "leader.json5"), "--connect", endpoint,
                    "--device", "sim", "--leader-id", "leader", "--set", "sim.operator.task=line",
                    "--set", "sim.operator.line_m=[0.0, 0.0, 0.0]", name="leader")  # fmt: skip
        with session_with(certs / "monitor.json5", connect=[endpoint]) as monitor:
            watch = Watcher(monitor)
            seen: list[dict] = []
            monitor.declare_subscriber(
                f"sher/{ROBOT}/servo_cr/leader", lambda s: seen.append(msgpack.unpackb(s.payload.to_bytes()))
            )
            wait_until(lambda: (m := watch.last()) is not None and m["state"] == "following"
                       and m["leader"] == "leader", 40, "following the leader over mTLS")  # fmt: skip
            wait_until(lambda: seen and seen[-1]["engaged"], 10, "an engaged sample of the leader")
            real = seen[-1]
            tip0 = np.array(watch.last()["tip"])
            t_attack = time.monotonic()
            for name in ("follower", "monitor", "L2"):
                with session_with(certs / f"{name}.json5", connect=[endpoint]) as attacker:
                    probe = attacker.declare_publisher(f"sher/{ROBOT}/servo_cr/leader")
                    wait_until(lambda p=probe: p.matching_status.matching, 10, f"{name}: a route to the follower")
                    for key in KEYS:
                        for expr in wildcards(key):
                            for payload in attack_payloads():
                                attacker.put(expr, payload)
                    for k in range(300):  # hijack on the leader's key, and on this certificate's own key
                        hijack = servo("leader", real["epoch"], real["seq"] + 10**9 + k, real["t0"],
                                       cp=np.add(real["cp"], [0, 0.004, 0]).tolist())  # fmt: skip
                        attacker.put(f"sher/{ROBOT}/servo_cr/leader", hijack)
                        attacker.put(f"sher/{ROBOT}/servo_cr/L2", hijack)
                        time.sleep(0.001)
                    lockout = servo("leader", 2**53, 2**62, 1, cp=(0, 0, 0), engaged=False, t=1)
                    attacker.put(f"sher/{ROBOT}/servo_cr/leader", lockout)
                    attacker.put(f"sher/{ROBOT}/servo_cr/L2", lockout)
                    attacker.put(f"sher/{ROBOT}/measured", spoofed_measured())
                    for _ in range(20):  # the leader's scale, on its own key: only its certificate may set it
                        attacker.put(f"sher/{ROBOT}/leader/scale/leader", msgpack.packb(1.0))
            time.sleep(0.3)
            during = watch.since(t_attack)
            # hold only if a scheduling stall of this shared machine tripped the watchdog (the
            # simulated surgeon then re-engages); never anyone else's leader id
            assert {m["state"] for m in during} <= {"following", "hold"}
            assert {m["leader"] for m in during} <= {"leader", None}
            assert np.linalg.norm(np.array(watch.last()["tip"]) - tip0) < 2e-4  # the hijack would move 4 mm along y

            def both():  # a status reply can be lost to load (seen in CI): ask again
                answer = status(monitor)
                return answer if answer["follower"] is not None and len(answer["leaders"]) == 1 else None

            s = wait_until(both, 10, "the follower's and the leader's status")
            assert s["follower"]["mode"] == "teleoperation" and s["follower"]["last_mode_request"] is None
            assert s["follower"]["rejected"].get("conflicting_stream", 0) == 0  # nothing reached the core
            (leader_status,) = s["leaders"]
            assert leader_status["scale"] == pytest.approx(0.2) and leader_status["engaged"]
            assert max(np.linalg.norm(m["haptic"]) for m in watch.since(t_attack, "leader")) < 0.3
            wire = s["follower"]["wire_rejected"]["counts"]
            assert wire.get("leader_mismatch", 0) >= 1  # L2's own key with the leader's id: dropped at the link
            # control: the operator's command with a leader certificate is taken
            with session_with(certs / "leader.json5", connect=[endpoint]) as operator:

                def scaled() -> bool:
                    operator.put(f"sher/{ROBOT}/leader/scale/leader", msgpack.packb(0.05))
                    return watch.last("leader")["scale"] == pytest.approx(0.05)

                wait_until(scaled, 10, "the scale put with a leader certificate to be taken")
            wait_until(lambda: watch.last()["state"] == "following" and watch.last()["leader"] == "leader", 10,
                       "the leader driving the robot")  # fmt: skip
    finally:
        procs.cleanup()


def test_a_peer_without_a_certificate_cannot_connect(certs):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    follower = session_with(certs / "follower.json5", listen=[endpoint])
    got = []
    follower.declare_subscriber(f"sher/{ROBOT}/**", lambda s: got.append(1))
    try:
        bare = zenoh.Config()
        bare.insert_json5("scouting/multicast/enabled", "false")
        bare.insert_json5("connect/endpoints", json.dumps([endpoint]))
        bare.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
        bare.insert_json5("connect/timeout_ms", "2000")
        try:
            with zenoh.open(bare) as stranger:
                for _ in range(100):
                    stranger.put(f"sher/{ROBOT}/servo_cr/leader", servo("leader", 1, 1, time.monotonic_ns()))
                time.sleep(0.5)
        except zenoh.ZError:
            pass  # refused outright: also fine
        assert got == [], "a peer without a certificate reached the follower"
    finally:
        follower.close()
