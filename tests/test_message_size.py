"""Zenoh drops any message above ``max_message_size`` before a callback sees it; that bound
is what the protocol needs, so every message the nodes send must fit well under it.

The largest payloads are the status documents; they are built here with every per-sender
table full of the longest ids and every string at its bound."""

from __future__ import annotations

import json
import logging
import threading
import time

import pytest

from bridge.certs import BATCH_BYTES, CONNECT_RETRY, MAX_MESSAGE_BYTES
from bridge.receivers import REASON_CHARS, Rejections, fitted
from common.codec import MAX_PAYLOAD_BYTES
from common.config import load_config
from common.kinematics import SherModel
from common.modes import Mode

LONGEST_ID = "L" * 64


def _rejections(kinds: int) -> Rejections:
    rejections = Rejections(logging.getLogger("test"))
    for k in range(kinds):  # each reason far over its bound
        rejections.add(f"kind_{k:02d}_with_a_long_name", "x" * 10_000)
    return rejections


def _follower_status(wire_kinds: int, core_kinds: int) -> dict:
    from follower.core import FollowerCore
    from follower.node import FollowerNode
    from sim.live import LiveSimBackend

    cfg = load_config()
    model = SherModel()
    core = FollowerCore(model, cfg, Mode.ADAPTIVE_TELEOPERATION)
    node = FollowerNode(core, LiveSimBackend(cfg.sim, model, t_start=time.monotonic()), cfg.control.rate_hz)
    for k in range(10 * cfg.security.max_senders):  # the tables keep max_senders of them
        node._echo_of[f"{k:04d}" + LONGEST_ID[4:]] = (2**62, 2**62, 2**62)
        node._scale_of[f"{k:04d}" + LONGEST_ID[4:]] = 0.123456789
    for k in range(core_kinds):
        core.rejected[f"rejected_kind_{k:02d}_{'y' * 24}"] = 2**40
    core.fault_reason = "f" * 400  # the longest a fault reason is made (exceptions are cut at 400)
    node._guard_fault = "g" * 400
    node.rejections = _rejections(wire_kinds)
    node.last_mode_request = {"mode": "adaptive-teleoperation", "accepted": False, "reason": "r" * 400}
    node.last_reset_request = {"n": 2**40, "accepted": False, "reason": "r" * 400, "note": "n" * 200}
    return node.status()


def _leader_status(wire_kinds: int, core_kinds: int) -> dict:
    from common.latency import SequenceLoss
    from leader.core import LeaderCore
    from leader.node import LeaderNode
    from sher_teleop.nodes import make_device

    cfg = load_config()
    core = LeaderCore(cfg.leader, LONGEST_ID, epoch_base=2**52, security=cfg.security)
    node = LeaderNode(core, make_device("sim", cfg, {}), cfg.leader.rate_hz, "r" * 64)

    class Link:
        rejections = _rejections(wire_kinds)
        loss = SequenceLoss(2000)
        follower_alive = True

    node.attach(Link())
    for k in range(core_kinds):
        core.rejected[f"rejected_kind_{k:02d}_{'y' * 24}"] = 2**40
    node.follower_fault = "f" * 400
    return node.status()


def test_a_rejection_reason_is_bounded():
    assert max(len(r) for r in _rejections(3).last_reason.values()) == REASON_CHARS


@pytest.mark.parametrize("status", [_follower_status, _leader_status])
def test_a_status_document_fits_in_three_quarters_of_the_largest_payload(status):
    """The code has about 10 kinds of wire rejection and 30 of input rejection: 16 and 40 here,
    every reason at its bound, every per-sender table full of 64-character ids (11 KB)."""
    size = len(json.dumps(status(16, 40), default=str).encode())
    assert size <= MAX_PAYLOAD_BYTES * 3 // 4, size


@pytest.mark.parametrize("status", [_follower_status, _leader_status])
def test_a_status_document_that_grew_too_large_is_cut_to_fit_and_keeps_the_state(status):
    document = status(200, 400)
    assert len(json.dumps(document, default=str).encode()) > MAX_PAYLOAD_BYTES  # the case is real
    body = fitted(document, MAX_PAYLOAD_BYTES)
    assert len(body.encode()) <= MAX_PAYLOAD_BYTES
    got = json.loads(body)
    assert got["role"] == document["role"] and "truncated" in got
    for key in ("state", "fault", "engaged", "follower_state", "follower_fault"):
        if key in document:
            want = document[key]
            if isinstance(want, str) and len(want) > 80:
                want = want[:79] + "\u2026"
            assert got[key] == want, key
    # a moderate excess is cut string by string, keeping the structure
    cut = json.loads(fitted(status(40, 60), MAX_PAYLOAD_BYTES))
    wire = cut["wire_rejected"] if "wire_rejected" in cut else cut["rejected"]
    assert "truncated" not in cut and max(len(r) for r in wire["last_reason"].values()) <= 80


def test_every_shipped_configuration_bounds_messages_to_the_payload_bound_plus_headers(tmp_path):
    """zenoh.json5 and every configuration ``sher-teleop certs`` writes."""
    import zenoh

    from bridge.certs import make_certs
    from bridge.session import DEFAULT_CONFIG

    make_certs(tmp_path, ["robot-pc.example"], leaders=["leader"])
    paths = [DEFAULT_CONFIG, *sorted(tmp_path.glob("*.json5"))]
    assert len(paths) >= 4
    for path in paths:
        config = zenoh.Config.from_file(str(path))
        setting = {key: json.loads(config.get_json(f"transport/{key}")) for key in
                   ("link/rx/max_message_size", "link/tx/batch_size", "shared_memory/enabled")}  # fmt: skip
        assert setting == {"link/rx/max_message_size": MAX_MESSAGE_BYTES, "link/tx/batch_size": BATCH_BYTES,
                           "shared_memory/enabled": False}, (path, setting)  # fmt: skip
        assert json.loads(config.get_json("connect/retry")) == CONNECT_RETRY, path  # a peer not up yet: retried soon
    assert MAX_PAYLOAD_BYTES < MAX_MESSAGE_BYTES <= MAX_PAYLOAD_BYTES + 1024


@pytest.mark.network
def test_zenoh_drops_a_message_above_the_bound_before_any_callback_and_keeps_the_link():
    """The flood of 60 KiB payloads of issue 12 never reaches Python; the link survives it. The
    sender is a plain Zenoh session with Zenoh's defaults (64 KiB batches, shared memory on):
    the receiver's configuration alone must hold the bound."""
    import zenoh

    from bridge.session import build_config, free_port, open_session

    port = free_port()
    receiver = open_session(build_config(listen=[f"tcp/127.0.0.1:{port}"]))
    plain = zenoh.Config()
    plain.insert_json5("scouting/multicast/enabled", "false")
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    sender = zenoh.open(plain)
    got, lock = [], threading.Lock()

    def on_sample(sample):
        with lock:
            got.append(len(sample.payload))

    sub = receiver.declare_subscriber("t/**", on_sample)
    try:
        deadline = time.monotonic() + 10
        while not got:
            sender.put("t/probe", b"p")
            assert time.monotonic() < deadline, "the sessions never connected"
            time.sleep(0.05)
        block = zenoh.CongestionControl.BLOCK  # every put leaves the sender: any drop is the receiver's
        for _ in range(200):
            sender.put("t/big", b"y" * 61_440, congestion_control=block)
        sender.put("t/over", b"o" * (MAX_MESSAGE_BYTES + 1), congestion_control=block)
        sender.put("t/fits", b"z" * MAX_PAYLOAD_BYTES, congestion_control=block)
        sender.put("t/after", b"after", congestion_control=block)  # 5 bytes: not a probe's 1
        deadline = time.monotonic() + 10
        while 5 not in got or MAX_PAYLOAD_BYTES not in got:
            assert time.monotonic() < deadline, got[-5:]
            time.sleep(0.01)
        time.sleep(0.2)
        with lock:
            assert max(got) == MAX_PAYLOAD_BYTES, sorted(set(got))
    finally:
        sub.undeclare()
        sender.close()
        receiver.close()


def test_fitted_holds_its_bound_whatever_the_document():
    """Found by a review: wide characters kept a cut document over the bound, and the error
    document of a status build that raised was not cut at all."""
    from bridge.receivers import CachedDocument

    wide = {"role": "follower", **{f"k{i}": "\U0001f600" * 80 for i in range(40)}}
    assert len(fitted(wide, MAX_PAYLOAD_BYTES).encode()) <= MAX_PAYLOAD_BYTES
    assert json.loads(fitted(wide, 2000))["role"] == "follower"

    def failing():
        raise KeyError("k" * 30_000)

    body = CachedDocument(failing, 0.1).get("follower")
    assert len(body.encode()) <= MAX_PAYLOAD_BYTES and json.loads(body)["role"] == "follower"
