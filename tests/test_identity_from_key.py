"""Who sent a sample is the key it was put on (the ACL decides who may put or answer there), never what
its payload says. Reproduced from outside with the certificates of two leaders: omni-2's answer on its
own status key saying ``role: follower`` showed a fake follower in fault; ``sher-teleop scale`` confirmed
a scale from omni-2's payload; the recorder labelled 2548 of 4260 rows of omni-2's samples as omni-1's."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import pytest

from bridge.monitor import attach
from bridge.recorder import Recorder
from bridge.recording import RowWriter
from bridge.session import query_status
from common.codec import encode_leader_measured, encode_measured, encode_servo
from common.keys import Keys, Sender
from tests.test_codec import LEADER, MEASURED, SERVO
from tests.test_follower_link import Sample

KEYS = Keys("sher21")


class Reply:
    def __init__(self, key: str, doc) -> None:
        self.ok = Sample(key, (doc if isinstance(doc, str) else json.dumps(doc)).encode())


class StatusSession:
    def __init__(self, replies) -> None:
        self.replies = replies

    def get(self, key, timeout):
        assert key == KEYS.status_all
        return iter(self.replies)


FOLLOWER = {"role": "follower", "robot": "sher21", "state": "following", "mode": "teleoperation"}
OMNI1 = {"role": "leader", "leader": "omni-1", "device": "omni", "engaged": True, "scale": 0.2}


def test_status_takes_the_role_and_the_leader_from_the_key():
    fake_follower = dict(FOLLOWER, state="fault", fault="spoofed")
    replies = [
        Reply(KEYS.status_leader_of("omni-2"), fake_follower),  # omni-2 answers as "the follower" on its own key
        Reply(KEYS.status_follower, FOLLOWER),
        Reply(KEYS.status_leader_of("omni-1"), OMNI1),
        Reply(KEYS.status_leader_of("omni-2"), dict(OMNI1)),  # ... and as omni-1
        Reply(KEYS.status_follower, fake_follower),  # a second answer on the follower's key (an open config)
        Reply(KEYS.root + "/status/other", FOLLOWER),
        Reply(KEYS.status_leader_of("omni-3"), "[1, 2]"),
    ]
    found = query_status(StatusSession(replies), KEYS, 1.0)
    assert found["follower"] == FOLLOWER
    assert [leader["leader"] for leader in found["leaders"]] == ["omni-1"]
    why = dict((k.rsplit("/", 1)[-1], w) for k, w in found["refused"][:1])
    assert "role 'follower'" in why["omni-2"] and len(found["refused"]) == 5


def test_the_follower_answering_first_cannot_be_displaced_and_a_follower_answer_is_never_a_leader():
    replies = [Reply(KEYS.status_follower, dict(OMNI1)), Reply(KEYS.status_follower, FOLLOWER)]
    found = query_status(StatusSession(replies), KEYS, 1.0)
    assert found["follower"] == FOLLOWER and found["leaders"] == []  # (the first had a leader's role: refused)


def _recorder(tmp_path):
    return Recorder(RowWriter(tmp_path / "r.csv", fsync_s=0.0))


def test_the_recorder_labels_each_row_with_the_engaged_leaders_own_samples(tmp_path):
    rec = _recorder(tmp_path)
    omni2 = replace(SERVO, leader="omni-2", scale=0.05)
    rec.on_servo(encode_servo(SERVO), "omni-1")
    rec.on_servo(encode_servo(omni2), "omni-2")  # the newest servo_cr is omni-2's
    rec.on_servo(encode_servo(replace(omni2, leader="omni-1")), "omni-2")  # omni-2 as omni-1: refused
    rec.on_leader(encode_leader_measured(LEADER), "omni-1")
    rec.on_leader(encode_leader_measured(replace(LEADER, leader="omni-1", haptic=(0.7, 0, 0))), "omni-2")  # refused
    rec.on_leader(encode_leader_measured(replace(LEADER, leader="omni-2", haptic=(0.5, 0, 0))), "omni-2")
    rec.on_measured(encode_measured(MEASURED))  # the follower follows omni-1
    rec.writer.close()
    with open(tmp_path / "r.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1
    row = rows[0]
    assert row["leader_id"] == "omni-1" and float(row["scale"]) == pytest.approx(0.2)
    assert float(row["haptic_x_N"]) == pytest.approx(LEADER.haptic[0])  # omni-1's, not the newest (omni-2's)
    assert rec.rejections.counts["leader_key"] == 2


def test_the_monitor_drops_a_leader_sample_on_another_leaders_key():
    class Logger:
        def __init__(self):
            self.leaders, self.refused = [], 0

        def on_leader(self, lm):
            self.leaders.append(lm.leader)

        def on_measured(self, m):
            pass

        def on_servo(self, s):
            pass

        def request(self, *a):
            pass

        def rejected(self):
            self.refused += 1

    class Session:
        def declare_subscriber(self, key, callback):
            self.callback = callback
            return self

    logger, session = Logger(), Session()
    attach(session, KEYS, logger)
    session.callback(Sample(KEYS.leader_measured_of("omni-2"), encode_leader_measured(LEADER)))  # "omni-1"
    session.callback(Sample(KEYS.leader_measured_of("omni-1"), encode_leader_measured(LEADER)))
    assert logger.leaders == ["omni-1"] and logger.refused == 1


def test_the_ros_view_drops_a_leader_sample_on_another_leaders_key():
    from bridge.ros_view import RosView

    view = object.__new__(RosView)  # (its decoding alone: no ROS node)
    from bridge.receivers import Rejections

    view.rejections, view._keys = Rejections(__import__("logging").getLogger("test")), KEYS
    view._prefix = {"servo": KEYS.root + "/servo_cr", "leader": KEYS.root + "/leader/measured"}
    from common.codec import decode_leader_measured, decode_servo

    payload = encode_leader_measured(LEADER)
    assert view._decode(decode_leader_measured, (KEYS.leader_measured_of("omni-2"), payload), "leader") is None
    assert view._decode(decode_leader_measured, (KEYS.leader_measured_of("omni-1"), payload), "leader") is not None
    assert view._decode(decode_servo, (KEYS.servo_cr_of("omni-2"), encode_servo(SERVO)), "servo") is None
    assert view.rejections.counts["leader_key"] == 2


def test_scale_is_confirmed_only_by_a_leader_on_its_own_key(monkeypatch, capsys):
    """omni-2 answering with ``leader: omni-1`` and the asked scale on its own key confirmed the scale for
    omni-1, which stayed at 0.2."""
    import argparse

    from sher_teleop import tools

    class Session:
        def __init__(self, answers):
            self.answers, self.callback = answers, None

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def declare_subscriber(self, key, callback):
            self.callback = callback
            return self

        def undeclare(self):
            pass

        def put(self, key, payload):
            for sample in self.answers:
                self.callback(sample)

    spoof = Sample(KEYS.leader_measured_of("omni-2"), encode_leader_measured(replace(LEADER, scale=0.5)))
    args = argparse.Namespace(robot_id="sher21", value=0.5, timeout=0.3, leader="omni-1", config=None)
    monkeypatch.setattr(tools, "session_for", lambda args: Session([spoof]))
    with pytest.raises(tools.CommandFailed, match="leader omni-1 of robot sher21 did not confirm scale 0.5"):
        tools.run_scale(args)
    real = Sample(KEYS.leader_measured_of("omni-1"), encode_leader_measured(replace(LEADER, scale=0.5)))
    monkeypatch.setattr(tools, "session_for", lambda args: Session([spoof, real]))
    assert tools.run_scale(args) == 0 and "(leader omni-1)" in capsys.readouterr().out


class Ring:
    """A Zenoh ring channel holding these samples."""

    def __init__(self, samples):
        self.samples = list(samples)

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


NESTED = b"\x91" * 1000 + b"\xc0"  # a list nested 1000 deep: 1001 bytes, under every size bound


def test_a_deeply_nested_payload_on_a_command_key_is_refused_never_raised():
    """Found by review: the refusal's message was built with repr, which raised RecursionError on a
    list nested 1000 deep; read in the control loops, one put faulted the follower or ended the leader."""
    from bridge.follower_link import ZenohFollowerLink
    from bridge.leader_link import ZenohLeaderLink
    from tests.test_follower_link import FakeSession, _Declared

    link = ZenohFollowerLink(FakeSession(), KEYS, status=dict)
    try:
        link._mode_ring = Ring([Sample(KEYS.follower_mode_of(Sender("leader", "omni-1")), NESTED)])
        link._reset_ring = Ring([Sample(KEYS.follower_reset_of(Sender("operator", "nurse")), NESTED)])
        assert link.mode_requests() == [] and link.reset_requests() == []
        assert link.rejections.counts["follower/mode"] == 1 and link.rejections.counts["follower/reset"] == 1
    finally:
        link.close()

    class Session(FakeSession):
        def declare_subscriber(self, *a, **k):
            return _Declared(try_recv=lambda: None)

        def liveliness(self):
            return _Declared(declare_token=lambda key: _Declared(), declare_subscriber=lambda *a, **k: _Declared())

    leader = ZenohLeaderLink(Session(), KEYS, "omni-1", status=dict)
    try:
        leader._scale_ring = Ring([Sample(KEYS.leader_scale_of("omni-1"), NESTED)])
        assert leader.scale_request.take() is None and leader.rejections.total == 1
    finally:
        leader.close()


def test_a_deeply_nested_status_answer_is_refused_not_raised():
    replies = [Reply(KEYS.status_follower, "[" * 100_000 + "]" * 100_000), Reply(KEYS.status_follower, FOLLOWER)]
    found = query_status(StatusSession(replies), KEYS, 1.0)
    assert found["follower"] == FOLLOWER and found["refused"][0][1] == "not a JSON object"


def test_scale_goes_to_the_leader_whose_certificate_is_used_or_to_the_one_running(tmp_path, monkeypatch):
    """A leader's scale is on its own key, which only its certificate may put on: with certificates the
    scale command takes the leader from the configuration's certificate (refusing another leader's id,
    or a certificate that is no leader's); without, it takes ``--leader``, else the one leader running."""
    import argparse

    from bridge.certs import make_certs
    from sher_teleop import tools

    make_certs(tmp_path, [], leaders=["omni-1", "omni-2"])

    def target(config=None, leader=None, running=()):
        monkeypatch.setattr(tools, "query_status", lambda *a: {"leaders": [{"leader": n} for n in running]})
        args = argparse.Namespace(robot_id="sher21", leader=leader, config=config)
        return tools._scale_target(args, None, KEYS)

    assert target(tmp_path / "omni-2.json5") == "omni-2"
    assert target(tmp_path / "omni-2.json5", leader="omni-2") == "omni-2"
    with pytest.raises(tools.CommandFailed, match="it may set only that leader's scale, not omni-1's"):
        target(tmp_path / "omni-2.json5", leader="omni-1")
    with pytest.raises(tools.CommandFailed, match="certificate is 'monitor''s: only a leader's own certificate"):
        target(tmp_path / "monitor.json5")
    assert target(leader="omni-1", running=("omni-2",)) == "omni-1"
    assert target(running=("omni-2",)) == "omni-2"
    with pytest.raises(tools.CommandFailed, match=r"several leaders are running \(omni-1, omni-2\): say which"):
        target(running=("omni-2", "omni-1"))
    with pytest.raises(tools.CommandFailed, match="no leader of robot sher21 answered"):
        target()


def test_mode_and_reset_speak_as_the_certificate_of_their_configuration(tmp_path):
    """``sher-teleop mode`` and ``reset`` put on the sender's own key: a leader's or an operator's, from the
    configuration's certificate (no other may put there); a certificate that is neither is refused
    before anything is sent; without certificates the command is the operator ``cli``."""
    import argparse

    from bridge.certs import make_certs
    from sher_teleop import tools

    make_certs(tmp_path, [], leaders=["omni-1"], operators=["nurse"])

    def sender(config=None):
        return tools.command_sender(argparse.Namespace(config=config))

    assert sender(tmp_path / "omni-1.json5") == Sender("leader", "omni-1")
    assert sender(tmp_path / "nurse.json5") == Sender("operator", "nurse")
    assert sender() == tools.DEFAULT_OPERATOR == Sender("operator", "cli")
    assert KEYS.follower_mode_of(sender(tmp_path / "nurse.json5")) == "sher/sher21/follower/mode/operator/nurse"
    for other in ("monitor", "follower"):
        with pytest.raises(tools.CommandFailed, match="only a leader's or an operator's may change the mode"):
            sender(tmp_path / f"{other}.json5")
    assert KEYS.sender_of("sher/sher21/follower/reset/omni-1", "reset") == Sender("leader", "omni-1")
    assert KEYS.sender_of("sher/sher21/follower/reset/operator/nurse", "reset") == Sender("operator", "nurse")
    for key in ("sher/sher21/follower/reset", "sher/sher21/follower/reset/*", "sher/sher21/follower/reset/a/b",
                "sher/sher21/follower/reset/operator/**", "sher/sher21/follower/mode/omni-1"):  # fmt: skip
        assert KEYS.sender_of(key, "reset") is None, key


def test_the_follower_link_takes_who_asks_from_the_key_and_refuses_any_other_key():
    """A mode or reset request reaches the core with its sender, from the key it was put on; one on the
    old shared key, a wildcard or a longer key is refused and counted, never taken."""
    import msgpack

    from bridge.follower_link import ZenohFollowerLink
    from common.modes import Mode
    from tests.test_follower_link import FakeSession

    link = ZenohFollowerLink(FakeSession(), KEYS, status=dict)
    try:
        mode = msgpack.packb("cooperative")
        keys = ("", "/*", "/omni-1/x", "/operator/**", "/omni-1", "/operator/nurse")
        link._mode_ring = Ring([Sample(f"sher/sher21/follower/mode{k}", mode) for k in keys])
        link._reset_ring = Ring([Sample("sher/sher21/follower/reset", msgpack.packb("x")),
                                 Sample("sher/sher21/follower/reset/omni-2", msgpack.packb("checked"))])  # fmt: skip
        modes = link.mode_requests() + link.mode_requests()
        cooperative = Mode.COOPERATIVE
        assert modes == [(cooperative, Sender("leader", "omni-1")), (cooperative, Sender("operator", "nurse"))]
        assert link.reset_requests() == [("checked", Sender("leader", "omni-2"))]
        assert link.rejections.counts["follower/mode_key"] == 4 and link.rejections.counts["follower/reset_key"] == 1
    finally:
        link.close()
