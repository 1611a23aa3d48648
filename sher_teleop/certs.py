"""``sher-teleop certs DIR``: a CA, certificates for follower, leader and monitor, and Zenoh
configurations with mutual TLS and access control.

Written with the ``cryptography`` package: EC P-256 keys, a self-signed CA, and per role a
certificate whose common name is the role (the access control matches on it) and whose
subject alternative names are localhost, 127.0.0.1 and every ``--host``. Each
``DIR/<role>.json5`` allows TLS links only, requires the peer's certificate (mutual TLS) and
carries the same access control on every node, so a message is filtered at the first node
it reaches:

- ``servo_cr``, ``leader/scale``, ``follower/mode`` and ``follower/reset`` may be put only by the leader;
- the monitor may only subscribe and query (no put, delete, queryable or token);
- a peer without a certificate from this CA cannot complete the TLS handshake.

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

ROLES = ("follower", "leader", "monitor")
COMMAND_KEYS = ["sher/*/servo_cr", "sher/*/leader/scale", "sher/*/follower/mode", "sher/*/follower/reset"]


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


def access_control() -> dict:
    """The same rules on every node: commands from the leader only, a read-only monitor."""
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {
                "id": "commands",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": COMMAND_KEYS,
            },
            {
                "id": "read-only",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete", "declare_queryable", "liveliness_token"],
                "key_exprs": ["sher/**"],
            },
        ],
        "subjects": [
            {"id": "not-leader", "cert_common_names": ["follower", "monitor"]},
            {"id": "monitor", "cert_common_names": ["monitor"]},
        ],
        "policies": [
            {"rules": ["commands"], "subjects": ["not-leader"]},
            {"rules": ["read-only"], "subjects": ["monitor"]},
        ],
    }


def zenoh_config(directory: Path, role: str) -> dict:
    d = directory.resolve()
    return {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}},  # give --connect: TLS peers are configured, not discovered
        "listen": {"endpoints": []},  # give --listen tls/HOST:PORT (the default would be a plain TCP port)
        "transport": {
            "link": {
                "protocols": ["tls"],  # no plain TCP or UDP link can be opened
                "tls": {
                    "root_ca_certificate": str(d / "ca.pem"),
                    "listen_private_key": str(d / f"{role}.key"),
                    "listen_certificate": str(d / f"{role}.pem"),
                    "enable_mtls": True,
                    "connect_private_key": str(d / f"{role}.key"),
                    "connect_certificate": str(d / f"{role}.pem"),
                    "verify_name_on_connect": True,
                },
            }
        },
        "access_control": access_control(),
    }


def make_certs(directory: Path, hosts: list[str], days: int = 825) -> list[Path]:
    """Write the CA, the three role certificates and keys, and the three configurations."""
    if days < 1:
        raise SherTeleopError("--days must be at least 1.")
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
    for role in ROLES:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(role))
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
            f"// Zenoh configuration of the {role}, written by `sher-teleop certs`: mutual TLS and access control.\n"
            + json.dumps(zenoh_config(directory, role), indent=2)
            + "\n"
        )
        written += [directory / f"{role}.pem", directory / f"{role}.key", config]
    return written
