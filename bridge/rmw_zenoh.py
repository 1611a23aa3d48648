"""ROS 2 topics over Zenoh in rmw_zenoh's format, with no ROS installed.

rmw_zenoh (ROS 2's Zenoh middleware; Tier 1 from Kilted, binaries for Jazzy) maps every ROS
entity onto plain Zenoh, so any Zenoh session that writes the same keys, attachments and
liveliness tokens is a ROS 2 node to the rest of the graph. Each fact below was read in
ros2/rmw_zenoh, rmw_zenoh_cpp/src/detail/ (docs/ros2.md says which version):

- data key (liveliness_utils.cpp, ``TopicInfo``): ``<domain>/<topic without its leading and
  trailing '/'>/<type>/<type hash>``; the type is rosidl_typesupport_fastrtps's name,
  ``<pkg>::msg::dds_::<Name>_`` (type_support_common.cpp), the hash
  ``rosidl_stringify_type_hash``'s ``RIHS01_<64 hex>`` (rmw_publisher_data.cpp);
- payload (type_support.cpp, cdr.cpp): CDR with its 4-byte encapsulation header, little-endian
  on the machines ROS 2 runs on (``00 01 00 00``); rosbags' ``serialize_cdr`` writes exactly that;
- attachment (attachment_helpers.cpp, rmw_publisher_data.cpp), mandatory (a sample without one
  is dropped by rmw_subscription_data.cpp): zenoh-cpp's ``ext::Serializer`` of the int64
  sequence number (from 1, per publisher), the int64 source timestamp (system clock, ns) and
  the 16-byte GID as a ``std::array``, which serialises as a sequence: LEB128 length, then the
  bytes (serialization.hxx). 8 + 8 + 1 + 16 = 33 bytes;
- liveliness tokens (liveliness_utils.cpp, ``Entity``): ``@ros2_lv/<domain>/<zid>/<nid>/<id>/
  <NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>`` and, for a publisher or subscription,
  ``/<topic>/<type>/<type hash>/<qos>``; every name with '/' written as '%' (so the root
  namespace and the default enclave are both ``%``); the zid is the Zenoh id's string (zenoh-c's
  ``z_id_to_string``, the Rust ``Display``, which Python's ``str(session.zid())`` also is);
- the GID of an entity is XXH3-128 of its token's key expression, low 64 bits then high, each
  little-endian (liveliness_utils.cpp, simplified_xxhash3.cpp);
- QoS segment (liveliness_utils.cpp ``qos_to_keyexpr``, qos.cpp defaults): ``rel:dur:hist,depth:
  deadline_s,deadline_ns:lifespan_s,lifespan_ns:liveliness,lease_s,lease_ns`` with every value
  equal to rmw_zenoh's default left empty (defaults: reliable, volatile, keep last, depth 42,
  infinite durations, automatic liveliness). Subscriptions match on key alone (graph_cache.cpp:
  "as long as topic name and type match"), so the QoS only informs ``ros2 topic info -v``.
"""

from __future__ import annotations

import itertools
import re
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import xxhash
import zenoh

from common.errors import SherTeleopError

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
ATTACHMENT_SIZE = 33
CDR_LE_HEADER = b"\x00\x01\x00\x00"

# rmw/types.h enum values
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2

_NAME = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")
_NODE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_ROS_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/msg/([A-Za-z][A-Za-z0-9]*)$")


class RosNameError(SherTeleopError):
    """A ROS name (topic, namespace, node, type) that ROS 2 would not accept."""


def check_name(kind: str, name: str) -> str:
    """A fully qualified ROS name: ``/a/b_c``, tokens of letters, digits and '_', none starting with a digit."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise RosNameError(
            f"ROS {kind} {name!r} is not valid: write it /like/this, with letters, digits and '_' "
            "(no token starting with a digit)."
        )
    return name


def check_namespace(namespace: str) -> str:
    """``/`` or a fully qualified name."""
    return namespace if namespace == "/" else check_name("namespace", namespace)


def mangle(name: str) -> str:
    """A ROS name inside one key segment: every '/' becomes '%' (liveliness_utils.cpp ``mangle_name``)."""
    return name.replace("/", "%")


def dds_type_name(ros_type: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_``."""
    match = _ROS_TYPE.match(ros_type)
    if not match:
        raise RosNameError(f"ROS message type {ros_type!r} is not of the form package/msg/Name.")
    return f"{match.group(1)}::msg::dds_::{match.group(2)}_"


def topic_key(domain: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The Zenoh key of a topic's samples; ``type_hash`` may be ``*`` to match any."""
    return f"{domain}/{check_name('topic', topic).strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


@dataclass(frozen=True)
class QoS:
    """The QoS a ROS 2 endpoint advertises (rmw/types.h values); durations in (s, ns), 0 = infinite."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = (0, 0)
    lifespan: tuple[int, int] = (0, 0)
    liveliness: int = 1  # automatic
    lease: tuple[int, int] = (0, 0)

    def keyexpr(self) -> str:
        """The token's QoS segment, rmw_zenoh's defaults left empty (``qos_to_keyexpr``)."""
        d = QoS()

        def v(name: str, index: int | None = None) -> str:
            value, default = getattr(self, name), getattr(d, name)
            if index is not None:
                value, default = value[index], default[index]
            return "" if value == default else str(value)

        return (
            f"{v('reliability')}:{v('durability')}:{v('history')},{v('depth')}:"
            f"{v('deadline', 0)},{v('deadline', 1)}:{v('lifespan', 0)},{v('lifespan', 1)}:"
            f"{v('liveliness')},{v('lease', 0)},{v('lease', 1)}"
        )


SENSOR_DATA = QoS(reliability=BEST_EFFORT, depth=5)  # rclcpp's SensorDataQoS: best effort, keep last 5


def liveliness_key(
    domain: int, zid: str, nid: int, eid: int, kind: str, namespace: str, node: str, enclave: str = "/",
    topic: str | None = None, ros_type: str | None = None, type_hash: str | None = None, qos: QoS | None = None,
) -> str:  # fmt: skip
    """The liveliness token of a node (``kind`` NN) or of a publisher / subscription (MP / MS)."""
    if not _NODE.match(node):
        raise RosNameError(f"ROS node name {node!r} is not valid: letters, digits and '_', not starting with a digit.")
    parts = [ADMIN_SPACE, str(domain), zid, str(nid), str(eid), kind, mangle(enclave),
             mangle(check_namespace(namespace)), node]  # fmt: skip
    if kind != NODE:
        if topic is None or ros_type is None or type_hash is None or qos is None:
            raise ValueError("a publisher or subscription token needs its topic, type, type hash and QoS")
        parts += [mangle(check_name("topic", topic)), mangle(dds_type_name(ros_type)), mangle(type_hash), qos.keyexpr()]
    return "/".join(parts)


def gid(token_key: str) -> bytes:
    """The 16-byte GID of the entity whose liveliness token is ``token_key``."""
    return xxhash.xxh3_128_intdigest(token_key.encode()).to_bytes(16, "little")


def attachment(seq: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    """The 33-byte attachment of a sample (``AttachmentData::serialize_to_zbytes``)."""
    if len(source_gid) != 16:
        raise ValueError(f"a GID has 16 bytes, got {len(source_gid)}")
    return struct.pack("<qqB", seq, source_timestamp_ns, 16) + source_gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment; ValueError if it is not one."""
    if len(data) != ATTACHMENT_SIZE or data[16] != 16:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes; 33 expected, GID length byte 16)")
    seq, stamp = struct.unpack_from("<qq", data)
    return seq, stamp, bytes(data[17:])


class RosPublisher:
    """One ROS 2 publisher: its liveliness token, and samples with rmw_zenoh's attachment."""

    def __init__(self, node: RosNode, topic: str, ros_type: str, type_hash: str, qos: QoS) -> None:
        self.topic, self.ros_type, self.type_hash, self.qos = topic, ros_type, type_hash, qos
        self.key = topic_key(node.domain, topic, ros_type, type_hash)
        self.token_key = node.entity_key(PUBLISHER, topic, ros_type, type_hash, qos)
        self.gid = gid(self.token_key)
        reliability = zenoh.Reliability.RELIABLE if qos.reliability == RELIABLE else zenoh.Reliability.BEST_EFFORT
        self._publisher = node.session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP, reliability=reliability
        )
        self._token = node.session.liveliness().declare_token(self.token_key)  # keep a reference: GC withdraws it
        self._seq = itertools.count(1)
        self.published = 0

    def publish(self, cdr: bytes | memoryview) -> None:
        """Put one CDR-serialised message (with its encapsulation header)."""
        self._publisher.put(bytes(cdr), attachment=attachment(next(self._seq), time.time_ns(), self.gid))
        self.published += 1

    def close(self) -> None:
        for thing in (self._token, self._publisher):
            try:
                thing.undeclare()
            except Exception:  # the session may be closed already
                pass


class RosSubscription:
    """One ROS 2 subscription: its liveliness token and a Zenoh subscriber on the topic's key.

    Matches any type hash (``*``): a Humble or Iron peer writes none or another one for the same
    layout. Samples without a valid rmw_zenoh attachment are dropped, as rmw_zenoh drops them.
    """

    def __init__(self, node: RosNode, topic: str, ros_type: str, type_hash: str, qos: QoS,
                 callback: Callable[[bytes, int, int], None]) -> None:  # fmt: skip
        self.topic, self.ros_type = topic, ros_type
        self.key = topic_key(node.domain, topic, ros_type, "*")
        self.token_key = node.entity_key(SUBSCRIPTION, topic, ros_type, type_hash, qos)
        self.dropped = 0

        def on_sample(sample: zenoh.Sample) -> None:
            raw = sample.attachment
            try:
                seq, stamp, _ = parse_attachment(raw.to_bytes() if raw is not None else b"")
            except ValueError:
                self.dropped += 1
                return
            callback(sample.payload.to_bytes(), seq, stamp)

        self._subscriber = node.session.declare_subscriber(self.key, on_sample)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def close(self) -> None:
        for thing in (self._token, self._subscriber):
            try:
                thing.undeclare()
            except Exception:
                pass


class RosNode:
    """A ROS 2 node on a Zenoh session: its liveliness token, and the entities it declares.

    Entity ids count from 0 per node object, the node first (rmw_zenoh counts per context);
    two RosNode objects on one session are two nodes and get distinct ``nid`` only if the
    caller gives distinct ``first_id`` values.
    """

    def __init__(self, session: zenoh.Session, name: str, namespace: str = "/", domain: int = 0,
                 enclave: str = "/", first_id: int = 0) -> None:  # fmt: skip
        if not isinstance(domain, int) or not 0 <= domain <= 232:
            raise RosNameError(f"ROS domain id {domain!r} must be an integer in [0, 232].")
        self.session = session
        self.name, self.namespace, self.domain, self.enclave = name, check_namespace(namespace), domain, enclave
        self.zid = str(session.zid())
        self._ids = itertools.count(first_id)
        self._lock = threading.Lock()
        self.nid = next(self._ids)
        self.token_key = liveliness_key(domain, self.zid, self.nid, self.nid, NODE, self.namespace, name, enclave)
        self._token = session.liveliness().declare_token(self.token_key)
        self._entities: list = []

    @property
    def fully_qualified_name(self) -> str:
        return f"{self.namespace.rstrip('/')}/{self.name}"

    def entity_key(self, kind: str, topic: str, ros_type: str, type_hash: str, qos: QoS) -> str:
        with self._lock:
            eid = next(self._ids)
        return liveliness_key(self.domain, self.zid, self.nid, eid, kind, self.namespace, self.name, self.enclave,
                              topic, ros_type, type_hash, qos)  # fmt: skip

    def publisher(self, topic: str, ros_type: str, type_hash: str, qos: QoS = SENSOR_DATA) -> RosPublisher:
        pub = RosPublisher(self, topic, ros_type, type_hash, qos)
        self._entities.append(pub)
        return pub

    def subscription(self, topic: str, ros_type: str, type_hash: str, callback, qos: QoS = SENSOR_DATA):
        sub = RosSubscription(self, topic, ros_type, type_hash, qos, callback)
        self._entities.append(sub)
        return sub

    def close(self) -> None:
        for entity in reversed(self._entities):
            entity.close()
        self._entities.clear()
        try:
            self._token.undeclare()
        except Exception:
            pass
