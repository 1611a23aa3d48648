"""``sher-teleop certs DIR``: a CA, certificates for the follower, each leader, each operator and
the monitor, and Zenoh configurations with mutual TLS and deny-by-default access control.

Written with the ``cryptography`` package: EC P-256 keys, a self-signed CA, and per node a
certificate whose common name the access control matches on (``follower``, ``monitor``,
``leader-<NAME>`` for each ``--leader NAME``, default one leader named ``leader``,
``operator-<NAME>`` for each ``--operator NAME``) and whose
subject alternative names are localhost, 127.0.0.1 and every ``--host``. Each
``DIR/<name>.json5`` allows TLS links only, requires the peer's certificate (mutual TLS) and
carries the same access control, so a message is filtered at the first node it reaches.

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

RESERVED_NAMES = ("follower", "monitor", "ca")
MAX_COMMON_NAME = 64  # X.509's upper bound on a common name
DEFAULT_LEADER = "leader"
MAX_MESSAGE_BYTES = 17408  # the protocol's largest payload (16 KiB, common.codec.MAX_PAYLOAD_BYTES) + key and headers
BATCH_BYTES = 8192  # a larger message is fragmented, and only fragmented ones are held to MAX_MESSAGE_BYTES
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
            return Sender(role, common_name[len(prefix):])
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


def access_control(leaders: list[str], robot: str = "sher21", operators: list[str] = ()) -> dict:
    """Deny by default; per role, what it may send on exact keys (see the module docstring)."""
    k = Keys(robot)
    rules = [
        _allow("receive", ALL_MESSAGES, [k.everything], flow="egress"),
        _allow("follower-put", ["put"], [k.measured]),
        _allow("follower-subscribe", ["declare_subscriber"],
               [k.servo_cr_all, k.follower_mode_all, k.follower_reset_all]),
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
        {"id": "every-node", "cert_common_names": ["follower", "monitor", *map(leader_common_name, leaders),
                                                   *map(operator_common_name, operators)]},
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
            _allow(f"{own}-put", ["put"], [k.servo_cr_of(name), k.leader_measured_of(name), k.leader_scale_of(name),
                                           k.follower_mode_of(Sender(LEADER, name)),
                                           k.follower_reset_of(Sender(LEADER, name))]),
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
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def zenoh_config(
    directory: Path, name: str, leaders: list[str], robot: str = "sher21", operators: list[str] = ()
) -> dict:
    d = directory.resolve()
    return {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}},  # give --connect: TLS peers are configured, not discovered
        "listen": {"endpoints": []},  # give --listen tls/HOST:PORT (the default would be a plain TCP port)
        "connect": {"retry": CONNECT_RETRY},  # a peer not up yet is tried again within a second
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
        "access_control": access_control(leaders, robot, operators),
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
                raise SherTeleopError(f"{option} {name!r}: at most {MAX_COMMON_NAME - len(common(''))} characters "
                                      f"(its certificate's name, {common('NAME')!r}, is at most {MAX_COMMON_NAME})")
            if name in RESERVED_NAMES:
                raise SherTeleopError(f"{option} {name!r} is reserved (its files would clash); choose another name.")
    both = sorted(set(leaders) & set(operators))
    if both:
        raise SherTeleopError(f"{', '.join(both)}: a name is a leader's or an operator's, not both (files clash).")
    return leaders, operators


def make_certs(
    directory: Path, hosts: list[str], days: int = 825, leaders: list[str] | None = None, robot: str = "sher21",
    operators: list[str] | None = None,
) -> list[Path]:
    """Write the CA, a certificate, key and configuration for the follower, the monitor, each leader
    (``DIR/<leader name>.*``; the common name is ``leader-<name>``) and each operator
    (``DIR/<operator name>.*``, common name ``operator-<name>``)."""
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
    alt = x509.SubjectAlternativeName(_alt_names(hosts))
    names = [("follower", "follower"), ("monitor", "monitor")]
    names += [(name, leader_common_name(name)) for name in leaders]
    names += [(name, operator_common_name(name)) for name in operators]
    for role, common_name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(alt, critical=False)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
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
