"""``sher-teleop certs DIR``: a CA, certificates for the follower, each leader, each operator,
the monitor and (``--router HOST``) a router, and Zenoh configurations with mutual TLS and
deny-by-default access control.

Written with the ``cryptography`` package: EC P-256 keys, a self-signed CA, and per node a
certificate whose common name the access control matches on (``follower``, ``monitor``,
``router``, ``leader-<NAME>`` for each ``--leader NAME``, default one leader named ``leader``,
``operator-<NAME>`` for each ``--operator NAME``). Only the follower's (subject alternative names
localhost, 127.0.0.1 and every ``--host``) and the router's (localhost, 127.0.0.1 and every
``--router``) may serve a TLS link; the others are client certificates and name no host. Each
``DIR/<name>.json5`` allows TLS links only and requires the other side's certificate (mutual TLS).
The follower (a peer that listens) and the router carry the per-role rules below and route for
their clients; every other node is a client of one of them and trusts only them (a router
forwards under its own name, so the rules are enforced where a message comes in).

The access control starts from deny. What a certificate may *send* is listed per role on
exact keys of one robot (``--robot-id``); a key expression that is broader than an allowed key
(``**``, ``sher/<robot>/*``, ``$*`` chunks) is not inside it, so it stays denied:

- follower: put ``measured``; subscribe ``servo_cr/*``, ``follower/mode/**`` and
  ``follower/reset/**``; answer ``status/follower``; hold the ``alive/follower`` token;
- leader NAME: put ``servo_cr/NAME`` (its own command stream: the follower takes the id from
  this key), ``leader/measured/NAME``, its own ``leader/scale/NAME`` (``sher-teleop scale`` run
  with this certificate: no other certificate can set this leader's scale), and its own
  ``follower/mode/NAME`` and ``follower/reset/NAME`` (the follower takes the sender from the key:
  in another leader's session it refuses them); subscribe ``measured``, ``leader/scale/NAME``,
  ``leader/measured/*``; answer ``status/leader/NAME``; hold ``alive/leader/NAME``; query
  ``status/**``; watch ``alive/follower``;
- operator NAME: put ``follower/mode/operator/NAME`` and ``follower/reset/operator/NAME`` (taken
  in any leader's session: the person supervising); read as the monitor does;
- monitor: subscribe and query under ``sher/<robot>/**``, watch liveliness; nothing else.

What a certificate may *receive* is everything under ``sher/<robot>/**`` (the monitor reads it
all). A peer without a certificate from this CA cannot complete the TLS handshake.
Keep ``ca.key`` offline: whoever holds it can make certificates the nodes accept.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.errors import SherTeleopError
from common.keys import LEADER, OPERATOR, Keys, Sender, check_id

ROUTER = "router"  # the common name of the router's certificate (``--router HOST``)
HUBS = ("follower", ROUTER)  # the certificates that serve: listen and route, with the per-role rules
RESERVED_NAMES = ("follower", "monitor", "ca", ROUTER)
MAX_COMMON_NAME = 64  # X.509's upper bound on a common name
DEFAULT_LEADER = "leader"
MAX_MESSAGE_BYTES = 17408  # the protocol's largest payload (16 KiB, common.codec.MAX_PAYLOAD_BYTES) + key and headers
BATCH_BYTES = 8192  # a larger message is fragmented, and only fragmented ones are held to MAX_MESSAGE_BYTES
COMMAND_RATE_HZ = 20.0  # a sender's mode, reset and scale puts a hub forwards (the rest dropped where they came in)
STREAM_CEILING_HZ = {"servo_cr": 4000.0, "leader/measured": 1000.0}  # 4x and 10x what a leader sends
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}  # as zenoh.json5's
ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
]  # fmt: skip


def leader_common_name(name: str) -> str:
    """The certificate common name of leader ``name`` (the access control matches it)."""
    return f"leader-{name}"


def operator_common_name(name: str) -> str:
    """The certificate common name of operator ``name`` (``--operator NAME``)."""
    return f"operator-{name}"


def sender_of_common_name(common_name: str) -> Sender | None:
    """The leader or operator a certificate's common name names (the inverse of the two above); None
    for any other certificate (the follower's, the monitor's)."""
    for role, prefix in ((LEADER, leader_common_name("")), (OPERATOR, operator_common_name(""))):
        if common_name.startswith(prefix):
            return Sender(role, common_name[len(prefix) :])
    return None


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "sher-teleop"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _alt_names(hosts: list[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in ["localhost", "127.0.0.1", *hosts]:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return list(dict.fromkeys(names))


def _allow(rule_id: str, messages: list[str], keys: list[str], flow: str = "ingress") -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def access_control(leaders: list[str], robot: str = "sher21", operators: list[str] = (), hub: str = "follower") -> dict:
    """Deny by default; per role, what it may send on exact keys (see the module docstring). At the
    follower (``hub``), a router's messages are taken as they come (it checked them by these rules)."""
    k = Keys(robot)
    rules = [
        _allow("receive", ALL_MESSAGES, [k.everything], flow="egress"),
        _allow("follower-put", ["put"], [k.measured]),
        _allow(
            "follower-subscribe", ["declare_subscriber"], [k.servo_cr_all, k.follower_mode_all, k.follower_reset_all]
        ),
        _allow("follower-status", ["declare_queryable", "reply"], [k.status_follower]),
        _allow("follower-token", ["liveliness_token"], [k.alive_follower]),
        _allow("leader-subscribe", ["declare_subscriber"], [k.measured, k.leader_measured_all]),
        _allow("leader-watch", ["declare_liveliness_subscriber", "liveliness_query"], [k.alive_follower]),
        _allow("query-status", ["query"], [k.status_all]),
        _allow("monitor-read", ["declare_subscriber"], [k.everything]),
        _allow("monitor-watch", ["declare_liveliness_subscriber", "liveliness_query"], [k.alive_all]),
    ]
    subjects = [
        {"id": "follower", "cert_common_names": ["follower"]},
        {"id": "monitor", "cert_common_names": ["monitor"]},
        {
            "id": "every-node",
            "cert_common_names": [
                "follower",
                "monitor",
                *map(leader_common_name, leaders),
                *map(operator_common_name, operators),
            ],
        },
    ]
    policies = [
        {"id": "receive", "rules": ["receive"], "subjects": ["every-node"]},
        {"id": "follower", "rules": ["follower-put", "follower-subscribe", "follower-status", "follower-token"],
         "subjects": ["follower"]},
        {"id": "monitor", "rules": ["monitor-read", "monitor-watch", "query-status"], "subjects": ["monitor"]},
    ]  # fmt: skip
    for name in leaders:
        own = f"leader-{name}"
        rules += [
            _allow(
                f"{own}-put",
                ["put"],
                [
                    k.servo_cr_of(name),
                    k.leader_measured_of(name),
                    k.leader_scale_of(name),
                    k.follower_mode_of(Sender(LEADER, name)),
                    k.follower_reset_of(Sender(LEADER, name)),
                ],
            ),
            _allow(f"{own}-scale", ["declare_subscriber"], [k.leader_scale_of(name)]),
            _allow(f"{own}-status", ["declare_queryable", "reply"], [k.status_leader_of(name)]),
            _allow(f"{own}-token", ["liveliness_token"], [k.alive_leader(name)]),
        ]
        subjects.append({"id": own, "cert_common_names": [leader_common_name(name)]})
        policies.append(
            {"id": own, "subjects": [own], "rules": [
                f"{own}-put", f"{own}-scale", f"{own}-status", f"{own}-token", "leader-subscribe",
                "leader-watch", "query-status",
            ]}
        )  # fmt: skip
    for name in operators:
        own = operator_common_name(name)
        sender = Sender(OPERATOR, name)
        rules.append(_allow(f"{own}-commands", ["put"], [k.follower_mode_of(sender), k.follower_reset_of(sender)]))
        subjects.append({"id": own, "cert_common_names": [own]})
        policies.append({"id": own, "subjects": [own],
                         "rules": [f"{own}-commands", "monitor-read", "monitor-watch", "query-status"]})  # fmt: skip
    if hub == "follower":
        rules.append(_allow("from-the-router", ALL_MESSAGES, ["**"]))
        subjects.append({"id": ROUTER, "cert_common_names": [ROUTER]})
        policies.append({"id": ROUTER, "subjects": [ROUTER], "rules": ["from-the-router", "receive"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def command_downsampling(leaders: list[str], robot: str = "sher21", operators: list[str] = ()) -> list[dict]:
    """Zenoh's downsampling at a hub, on each sender's own command keys: at most ``COMMAND_RATE_HZ``
    of a sender's mode, reset and scale puts go on, the rest are dropped where they came in, before
    they are routed (through a router, a flood of them from one certificate delayed the 1 kHz streams
    it also carries past the follower's watchdog). One rule per key: a sender's flood never takes the
    rate of another's requests."""
    k = Keys(robot)
    senders = [Sender(LEADER, n) for n in leaders] + [Sender(OPERATOR, n) for n in operators]
    keys = [key for s in senders for key in (k.follower_mode_of(s), k.follower_reset_of(s))]
    keys += [k.leader_scale_of(n) for n in leaders]
    streams = [(k.servo_cr_of(n), STREAM_CEILING_HZ["servo_cr"]) for n in leaders]
    streams += [(k.leader_measured_of(n), STREAM_CEILING_HZ["leader/measured"]) for n in leaders]
    return [
        {"id": "commands", "flows": ["ingress"], "messages": ["put"],
         "rules": [{"key_expr": key, "freq": COMMAND_RATE_HZ} for key in keys]},
        # a leader's own streams, far above their rates: through a router, 300,000 puts a second on a
        # leader certificate's own servo_cr key delayed the engaged leader's samples past the watchdog
        {"id": "streams", "flows": ["ingress"], "messages": ["put"],
         "rules": [{"key_expr": key, "freq": hz} for key, hz in streams]},
    ]  # fmt: skip


def trust_the_hubs() -> dict:
    """The access control of a client (a leader, an operator, the monitor): it has links to the follower
    or a router only, which check every message against the per-role rules where it came in (a router
    forwards under its own name: the rules are enforced there); anything else is denied."""
    return {
        "enabled": True, "default_permission": "deny",
        "rules": [_allow("hub", ALL_MESSAGES, ["**"]), _allow("hub-out", ALL_MESSAGES, ["**"], flow="egress")],
        "subjects": [{"id": "hubs", "cert_common_names": list(HUBS)}],
        "policies": [{"id": "hubs", "rules": ["hub", "hub-out"], "subjects": ["hubs"]}],
    }  # fmt: skip


def zenoh_config(
    directory: Path, name: str, leaders: list[str], robot: str = "sher21", operators: list[str] = ()
) -> dict:
    """``name``'s configuration. The follower is a peer that listens and routes for its clients; a
    router (``router``) does the same for PCs that cannot reach each other; both enforce the per-role
    rules. Every other node is a client of one of them and trusts them alone (given ``--listen`` it
    would open the port, but nothing can complete a handshake with it: its certificate is a client's)."""
    d = directory.resolve()
    hub = name in HUBS
    return {
        "mode": {"follower": "peer", ROUTER: "router"}.get(name, "client"),
        "scouting": {"multicast": {"enabled": False}},  # give --connect: TLS peers are configured, not discovered
        "listen": {"endpoints": []},  # give --listen tls/HOST:PORT (the default would be a plain TCP port)
        # a node not up yet is tried again within a second (a client too: it does not give up at its start)
        "connect": {"retry": CONNECT_RETRY, "exit_on_failure": False},
        "transport": {
            "link": {
                "protocols": ["tls"],  # no plain TCP or UDP link can be opened
                "tx": {"batch_size": BATCH_BYTES},
                "rx": {"max_message_size": MAX_MESSAGE_BYTES},
                "tls": {
                    "root_ca_certificate": str(d / "ca.pem"),
                    "listen_private_key": str(d / f"{name}.key"),
                    "listen_certificate": str(d / f"{name}.pem"),
                    "enable_mtls": True,
                    "connect_private_key": str(d / f"{name}.key"),
                    "connect_certificate": str(d / f"{name}.pem"),
                    "verify_name_on_connect": True,
                },
            },
            "shared_memory": {"enabled": False},  # a local process's payloads would skip the size bound
        },
        "access_control": access_control(leaders, robot, operators, hub=name) if hub else trust_the_hubs(),
        **({"downsampling": command_downsampling(leaders, robot, operators)} if hub else {}),
    }


def _check_names(leaders: list[str], operators: list[str]) -> tuple[list[str], list[str]]:
    """The leaders' (default one, ``leader``) and operators' names: valid ids, none reserved, none twice
    (each names its files ``DIR/<name>.*``)."""
    leaders, operators = list(dict.fromkeys(leaders or [DEFAULT_LEADER])), list(dict.fromkeys(operators))
    for option, names, common in (("--leader", leaders, leader_common_name),
                                  ("--operator", operators, operator_common_name)):  # fmt: skip
        for name in names:
            check_id(f"{option[2:]} name", name)
            if len(common(name)) > MAX_COMMON_NAME:  # (checked before any file is written)
                raise SherTeleopError(
                    f"{option} {name!r}: at most {MAX_COMMON_NAME - len(common(''))} characters "
                    f"(its certificate's name, {common('NAME')!r}, is at most {MAX_COMMON_NAME})"
                )
            if name in RESERVED_NAMES:
                raise SherTeleopError(f"{option} {name!r} is reserved (its files would clash); choose another name.")
    both = sorted(set(leaders) & set(operators))
    if both:
        raise SherTeleopError(f"{', '.join(both)}: a name is a leader's or an operator's, not both (files clash).")
    return leaders, operators


def make_certs(
    directory: Path,
    hosts: list[str],
    days: int = 825,
    leaders: list[str] | None = None,
    robot: str = "sher21",
    operators: list[str] | None = None,
    router_hosts: list[str] | None = None,
) -> list[Path]:
    """Write the CA, a certificate, key and configuration for the follower, the monitor, each leader
    (``DIR/<leader name>.*``; the common name is ``leader-<name>``), each operator
    (``DIR/<operator name>.*``, common name ``operator-<name>``) and, with ``router_hosts``, a router.

    Only the follower's certificate (the robot PC's names, ``hosts``) and the router's (its names) may
    serve a TLS link; the others are for clients only and name no host, so none of them can pose as
    the robot PC or the router to a node that connects."""
    if days < 1:
        raise SherTeleopError("--days must be at least 1.")
    leaders, operators = _check_names(leaders or [], operators or [])
    Keys(robot)
    directory.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(_name("sher-teleop CA"))
        .issuer_name(_name("sher-teleop CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )  # fmt: skip
        .sign(ca_key, hashes.SHA256())
    )
    written = [directory / "ca.pem", directory / "ca.key"]
    written[0].write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    _write_key(written[1], ca_key)
    serves = {"follower": _alt_names(hosts)}
    names = [("follower", "follower"), ("monitor", "monitor")]
    if router_hosts:
        names.append((ROUTER, ROUTER))
        serves[ROUTER] = _alt_names(router_hosts)
    names += [(name, leader_common_name(name)) for name in leaders]
    names += [(name, operator_common_name(name)) for name in operators]
    for role, common_name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        )
        if role in serves:  # (a serving certificate authenticates clients too: the follower connects to a router)
            builder = builder.add_extension(x509.SubjectAlternativeName(serves[role]), critical=False)
            usages = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        else:
            usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        cert = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False).sign(ca_key, hashes.SHA256())
        (directory / f"{role}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(directory / f"{role}.key", key)
        config = directory / f"{role}.json5"
        config.write_text(
            f"// Zenoh configuration of {common_name}, written by `sher-teleop certs`: mutual TLS and "
            "deny-by-default access control.\n"
            + json.dumps(zenoh_config(directory, role, leaders, robot, operators), indent=2)
            + "\n"
        )
        written += [directory / f"{role}.pem", directory / f"{role}.key", config]
    return written
