"""Opening Zenoh sessions the way every sher-teleop process does.

A node's configuration is a Zenoh JSON5 file (default: the project's ``zenoh.json5``) plus
the ``--listen``/``--connect`` endpoints of the command line, which are added to the
file's own. Control streams use ``CONTROL_QOS`` (DESIGN.md): express, real-time priority,
dropped rather than queued on congestion.
"""

from __future__ import annotations

import ipaddress
import json
import math
import re
import socket
import time
from collections.abc import Iterable
from pathlib import Path

import zenoh

from common.errors import SherTeleopError
from common.keys import Keys

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "zenoh.json5"
CONTROL_QOS = {
    "congestion_control": zenoh.CongestionControl.DROP,
    "priority": zenoh.Priority.REAL_TIME,
    "express": True,
}
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")


class TransportError(SherTeleopError):
    """A Zenoh configuration or session problem, with what to do about it."""


def check_endpoint(endpoint: str) -> str:
    if not _ENDPOINT.match(endpoint):
        raise TransportError(
            f"endpoint {endpoint!r} is not a Zenoh locator; write it as tcp/HOST:PORT "
            "(or tls/HOST:PORT, udp/HOST:PORT)."
        )
    return endpoint


def _endpoints(config: zenoh.Config, key: str) -> list[str]:
    try:
        value = json.loads(config.get_json(key))
    except Exception:
        return []
    return list(value) if isinstance(value, list) else []


def build_config(
    path: str | Path | None = None,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    multicast: bool | None = None,
    mode: str | None = None,
    replace_listen: bool = False,
) -> zenoh.Config:
    """The Zenoh configuration of a node: the file, plus command-line endpoints (``replace_listen``:
    ``listen`` instead of the file's listen endpoints)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.is_file():
        raise TransportError(f"Zenoh configuration {path} does not exist; pass --zenoh FILE with a JSON5 file.")
    try:
        config = zenoh.Config.from_file(str(path))
    except Exception as exc:
        raise TransportError(f"Zenoh configuration {path} is not valid: {exc}") from exc
    listen, connect = [check_endpoint(e) for e in listen], [check_endpoint(e) for e in connect]
    try:
        if mode is not None:
            config.insert_json5("mode", json.dumps(mode))
        if listen:
            kept = [] if replace_listen else _endpoints(config, "listen/endpoints")
            config.insert_json5("listen/endpoints", json.dumps(kept + listen))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(_endpoints(config, "connect/endpoints") + connect))
        if multicast is not None:
            config.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    except Exception as exc:
        raise TransportError(f"could not apply the endpoints to the Zenoh configuration: {exc}") from exc
    return config


INSECURE_WARNING = (
    "INSECURE: no certificates, and the node is reachable from the network: anyone on the network can "
    "command the robot (sher-teleop certs makes mutual-TLS configurations; see docs/security.md)"
)


def _host(endpoint: str) -> str | None:
    """The host of ``proto/host:port[#...|?...]`` (None for a local socket such as unixsock-stream)."""
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unixsock") or proto == "unixpipe":
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        return rest[1:].split("]", 1)[0]
    return rest.rsplit(":", 1)[0]


def is_loopback(endpoint: str) -> bool:
    host = _host(endpoint)
    if host is None:
        return True
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


def _all_endpoints(config: zenoh.Config, key: str) -> list[str]:
    try:
        value = json.loads(config.get_json(key))
    except Exception:
        return []
    if isinstance(value, dict):  # per mode: {"router": [...], "peer": [...], "client": [...]}
        value = value.get(_mode(config), [])
    return [e for e in value if isinstance(e, str)] if isinstance(value, list) else []


def _mutual_tls(config: zenoh.Config) -> bool:
    def get(key: str):
        try:
            return json.loads(config.get_json(key))
        except Exception:
            return None

    return bool(
        get("transport/link/tls/enable_mtls")
        and get("transport/link/tls/connect_certificate")
        and get("transport/link/tls/root_ca_certificate")
        and (get("access_control/enabled") is True)
    )


def exposure(config: zenoh.Config) -> list[str]:
    """What makes a node reachable from the network without authentication: non-loopback
    endpoints that are not mutual TLS with access control, and multicast scouting."""
    found = []
    tls = _mutual_tls(config)
    for key in ("listen/endpoints", "connect/endpoints"):
        for e in _all_endpoints(config, key):
            if not is_loopback(e) and not (tls and e.startswith("tls/")):
                found.append(f"{key.split('/')[0]} {e}")
    try:
        multicast = json.loads(config.get_json("scouting/multicast/enabled"))
    except Exception:
        multicast = True
    if multicast and not tls:
        found.append("multicast scouting")
    return found


def guard(config: zenoh.Config, insecure: bool, log=None) -> None:
    """Protected mode: refuse to expose a node without certificates unless ``insecure``, and
    then say so in one line."""
    exposed = exposure(config)
    if not exposed:
        return
    if not insecure:
        raise TransportError(
            f"refusing to start: {', '.join(exposed)} would let anyone on the network command the robot "
            "without authentication. Make certificates with `sher-teleop certs DIR` and pass "
            "--zenoh DIR/<node>.json5 with tls/ endpoints, or stay on loopback (127.0.0.1); --insecure "
            "overrides this."
        )
    if log is not None:
        log.warning("%s (%s)", INSECURE_WARNING, ", ".join(exposed))


CLIENT_RETRY_S = 0.5  # a client node asks again for its follower or router this often until one answers


def open_session(config: zenoh.Config, wait: bool = False, log=None, wait_s: float = math.inf) -> zenoh.Session:
    """``zenoh.open`` with an error that says what to check. Close it (``with`` or ``finally``).
    A Zenoh client opens only once a router or peer it connects to answers: with ``wait`` (a node,
    not a one-shot tool) it asks again every ``CLIENT_RETRY_S`` until then, or ``wait_s`` (saying so
    once; Ctrl-C stops it). Zenoh's own log goes to stderr at the level of ``RUST_LOG`` if it is set."""
    zenoh.try_init_log_from_env()
    client = _mode(config) == "client"
    said, deadline = False, time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(config)
        except Exception as exc:
            unreachable = client and "Unable to connect" in str(exc)
            if unreachable and wait and time.monotonic() < deadline:
                if not said and log is not None:
                    log.warning("waiting for the follower or router at %s (a client connects only to them; if it "
                                "runs, the TLS handshake fails: check this certificate's CA; Ctrl-C to stop)",
                                ", ".join(_endpoints(config, "connect/endpoints")))  # fmt: skip
                said = True
                time.sleep(CLIENT_RETRY_S)
                continue
            if unreachable:
                raise TransportError(
                    f"no follower or router answers at {', '.join(_endpoints(config, 'connect/endpoints'))}: is it "
                    "running, and are this --connect endpoint and this certificate (its CA) the right ones?"
                ) from exc
            raise TransportError(
                f"could not open the Zenoh session ({exc}); check that the listen endpoints are free "
                "and the certificates of a TLS configuration exist."
            ) from exc


def _mode(config: zenoh.Config) -> str:
    try:
        return json.loads(config.get_json("mode")) or "peer"
    except Exception:
        return "peer"


def free_port() -> int:
    """A TCP port free on loopback now (bound and released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


NOT_AN_OBJECT = "not a JSON object"


def query_status(session: zenoh.Session, keys: Keys, timeout_s: float) -> dict:
    """{"follower": {...} or None, "leaders": [...], "refused": [...]} from the status queryables.

    The role and the leader id come from the key a reply was put on (``status/follower``,
    ``status/leader/<id>``: the ACL decides who may answer there), never from the payload: a
    document whose ``role`` or ``leader`` disagrees with its key, one on any other key, a second
    answer for the same key and one that is not a JSON object are refused (``refused``: key and why)."""
    found: dict = {"follower": None, "leaders": [], "refused": []}
    seen: set[str] = set()
    for reply in session.get(keys.status_all, timeout=timeout_s):
        if reply.ok is None:
            continue
        key, doc, leader, why = status_document(reply.ok, keys)
        if key in seen and why != NOT_AN_OBJECT:
            why = "a second answer on this key"
        if why is not None:
            found["refused"].append((key, why))
            continue
        seen.add(key)
        if leader is None:
            found["follower"] = doc
        else:
            found["leaders"].append(doc)
    return found


def status_document(sample: zenoh.Sample, keys: Keys) -> tuple[str, dict | None, str | None, str | None]:
    """One status answer: (its key, its document, the leader id of a leader's key (None: the follower's),
    why it is refused (None: taken)). The role and the leader come from the key; a document that is not
    a JSON object, or whose ``role`` or ``leader`` disagrees with its key, or on another key, is refused."""
    key = str(sample.key_expr)
    try:
        doc = json.loads(sample.payload.to_string())
    except Exception:  # noqa: BLE001 - not JSON, or JSON nested too deep to parse (RecursionError)
        doc = None
    leader = keys.leader_of(key, keys.root + "/status/leader")
    if not isinstance(doc, dict):
        why = NOT_AN_OBJECT
    elif key == keys.status_follower:
        why = None if doc.get("role") == "follower" else f"role {doc.get('role')!r} on the follower's key"
    elif leader is not None:
        why = None if doc.get("role") == "leader" and doc.get("leader") == leader else (
            f"role {doc.get('role')!r}, leader {doc.get('leader')!r} on leader {leader!r}'s key")  # fmt: skip
    else:
        why = "not a status key"
    return key, doc if why is None else None, leader, why
