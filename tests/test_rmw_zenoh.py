"""rmw_zenoh's format, checked against what its source says (ros2/rmw_zenoh, rmw_zenoh_cpp/src/detail)
and against zenoh's own serializer; no session opened here."""

from __future__ import annotations

import struct

import pytest
import zenoh
import zenoh.ext as zext
from hypothesis import given
from hypothesis import strategies as st

from bridge.rmw_zenoh import (
    ATTACHMENT_SIZE,
    BEST_EFFORT,
    KEEP_ALL,
    SENSOR_DATA,
    TRANSIENT_LOCAL,
    QoS,
    RosNameError,
    attachment,
    dds_type_name,
    gid,
    liveliness_key,
    parse_attachment,
    topic_key,
)
from bridge.ros_messages import RowMessages, typestore

POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"


def test_the_data_key_is_domain_topic_dds_type_and_rihs01_hash():
    assert typestore().hash_rihs01("geometry_msgs/msg/PoseStamped") == POSE_HASH
    key = topic_key(0, "/SHER21/measured_cp", "geometry_msgs/msg/PoseStamped", POSE_HASH)
    assert key == f"0/SHER21/measured_cp/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
    assert (
        topic_key(7, "/a/b/c", "crtk_msgs/msg/OperatingState", "*") == "7/a/b/c/crtk_msgs::msg::dds_::OperatingState_/*"
    )
    assert dds_type_name("sensor_msgs/msg/Joy") == "sensor_msgs::msg::dds_::Joy_"


@pytest.mark.parametrize("bad", ["SHER21/measured_cp", "/SHER21//x", "/1abc", "/a b", "/a/", ""])
def test_names_ros_would_refuse_are_refused(bad):
    with pytest.raises(RosNameError):
        topic_key(0, bad, "geometry_msgs/msg/PoseStamped", POSE_HASH)


@given(seq=st.integers(1, 2**63 - 1), stamp=st.integers(-(2**63), 2**63 - 1), g=st.binary(min_size=16, max_size=16))
def test_the_attachment_is_zenohs_serialization_of_the_tuple(seq, stamp, g):
    ours = attachment(seq, stamp, g)
    theirs = zext.z_serialize((zext.Int64(seq), zext.Int64(stamp), g)).to_bytes()
    assert ours == theirs and len(ours) == ATTACHMENT_SIZE == 33
    assert parse_attachment(ours) == (seq, stamp, g)
    assert zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(ours)) == (seq, stamp, g)


@pytest.mark.parametrize("data", [b"", b"\x00" * 32, b"\x00" * 34, b"\x00" * 16 + b"\x0f" + b"\x00" * 16])
def test_what_is_not_an_attachment_is_refused(data):
    with pytest.raises(ValueError):
        parse_attachment(data)


def test_qos_segment_leaves_rmw_zenoh_defaults_empty():
    # qos.cpp defaults: reliable, volatile, keep last 42, infinite deadline/lifespan/lease, automatic liveliness
    assert QoS().keyexpr() == "::,:,:,:,,"
    assert SENSOR_DATA.keyexpr() == "2::,5:,:,:,,"
    assert QoS(reliability=BEST_EFFORT, durability=TRANSIENT_LOCAL, history=KEEP_ALL, depth=10).keyexpr() == (
        "2:1:2,10:,:,:,,"
    )
    # keyexpr_to_qos needs 6 ':' parts, 2, 2, 2 and 3 ',' parts
    parts = SENSOR_DATA.keyexpr().split(":")
    assert len(parts) == 6 and [len(p.split(",")) for p in parts[2:]] == [2, 2, 2, 3]


def test_liveliness_tokens_of_a_node_and_a_publisher():
    node = liveliness_key(0, "7f92fda0ad3e420ae8e4f9a1d5fb45de", 0, 0, "NN", "/SHER21", "sher_teleop")
    assert node == "@ros2_lv/0/7f92fda0ad3e420ae8e4f9a1d5fb45de/0/0/NN/%/%SHER21/sher_teleop"
    pub = liveliness_key(0, "ab", 0, 3, "MP", "/", "view", "/", "/SHER21/sclera/measured_cf",
                         "geometry_msgs/msg/WrenchStamped", "RIHS01_x", SENSOR_DATA)  # fmt: skip
    assert pub == (
        "@ros2_lv/0/ab/0/3/MP/%/%/view/%SHER21%sclera%measured_cf/geometry_msgs::msg::dds_::WrenchStamped_/"
        "RIHS01_x/2::,5:,:,:,,"
    )
    parts = pub.split("/")
    assert len(parts) == 13 and all(parts)  # Entity::make: KEYEXPR_INDEX_MAX + 1 parts, none empty
    with pytest.raises(ValueError):
        liveliness_key(0, "ab", 0, 3, "MP", "/", "view")


def test_gid_is_xxh3_128_of_the_token_low_then_high_little_endian():
    # XXH3_128bits("") = 0x99aa06d3014798d86001c324468d497f (xxHash's test vector)
    value = 0x99AA06D3014798D86001C324468D497F
    low, high = value & (2**64 - 1), value >> 64
    assert gid("") == struct.pack("<QQ", low, high)
    assert gid("@ros2_lv/0/a/0/1/MP") != gid("@ros2_lv/0/a/0/2/MP")


def test_every_view_topic_has_a_hash_and_a_dds_name():
    store = typestore()
    for topic, ros_type in RowMessages.topics().items():
        h = store.hash_rihs01(ros_type)
        assert h.startswith("RIHS01_") and len(h) == 7 + 64
        assert topic_key(0, f"/SHER21/{topic}", ros_type, h).count("/") == 4 + topic.count("/")
