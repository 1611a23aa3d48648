"""ROS 2 over rmw_zenoh with real processes, seen and driven from raw Zenoh sessions that know only
rmw_zenoh's format as its source writes it (keys, CDR, 33-byte attachment, liveliness tokens).
Nothing here imports the project's rmw_zenoh module: the format is spelled out again below."""

from __future__ import annotations

import json
import re
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import xxhash
import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bridge.ros_messages import RowMessages
from tests.processes import Procs, Watcher, free_port, wait_until, zenoh_config

pytestmark = [pytest.mark.network, pytest.mark.slow]

STORE = get_typestore(Stores.ROS2_JAZZY)
STORE.register(
    get_types_from_msg(
        "std_msgs/Header header\nstring state\nbool is_homed\nbool is_busy\n", "crtk_msgs/msg/OperatingState"
    )
)
def _doc_topics() -> dict[str, str]:
    """The view's topics and types as docs/ros2.md's table has them (what a ROS 2 user reads)."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "ros2.md").read_text()
    rows = re.findall(r"^\| `([a-z_/]+)` \| ([a-z_]+/msg/[A-Za-z0-9]+) \|", doc, flags=re.M)
    return {topic: ros_type for topic, ros_type in rows if not topic.startswith("/")}


VIEW_TOPICS = _doc_topics()


def test_the_doc_lists_the_topics_the_view_publishes():
    assert VIEW_TOPICS == RowMessages.topics()


def dds(ros_type: str) -> str:
    pkg, _, name = ros_type.split("/")
    return f"{pkg}::msg::dds_::{name}_"


def key(domain: int, topic: str, ros_type: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds(ros_type)}/{STORE.hash_rihs01(ros_type)}"


def attachment(seq: int, gid: bytes) -> bytes:
    return struct.pack("<qqB", seq, time.time_ns(), 16) + gid


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.cleanup()


class Collector:
    def __init__(self, session: zenoh.Session, selector: str) -> None:
        self.lock = threading.Lock()
        self.samples: dict[str, list] = {}
        self.sub = session.declare_subscriber(selector, self._add)

    def _add(self, s: zenoh.Sample) -> None:
        a = s.attachment.to_bytes() if s.attachment is not None else None
        with self.lock:
            self.samples.setdefault(str(s.key_expr), []).append((time.time_ns(), s.payload.to_bytes(), a))

    def keys(self) -> set[str]:
        with self.lock:
            return set(self.samples)

    def get(self, k: str) -> list:
        with self.lock:
            return list(self.samples.get(k, ()))


def tokens(session: zenoh.Session, prefix: str = "@ros2_lv/0/**") -> list[str]:
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(prefix, timeout=2.0) if r.ok is not None)


def test_the_ros_view_in_rmw_zenoh_format(procs):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs.start("follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation", name="follower")
    procs.start("leader", "--device", "sim", "--leader-id", "L1", "--connect", endpoint, "--listen",
                "tcp/127.0.0.1:0", "--no-multicast", name="leader")  # fmt: skip
    view_endpoint = f"tcp/127.0.0.1:{free_port()}"
    view = procs.start(
        "ros", "--connect", endpoint, "--listen", view_endpoint, "--no-multicast", "--rate", "100", name="ros"
    )
    with zenoh.open(zenoh_config(connect=[endpoint, view_endpoint])) as session:
        watch = Watcher(session)
        col = Collector(session, "0/SHER21/**")
        expected = {key(0, f"/SHER21/{t}", ty): (t, ty) for t, ty in VIEW_TOPICS.items()}
        wait_until(lambda: set(expected) <= col.keys(), 60, "every topic of the view")
        t0 = time.monotonic()
        wait_until(lambda: all(len(col.get(k)) >= 20 for k in expected if "servo_cr" not in k) and
                   time.monotonic() - t0 > 0.5, 30, "20 samples per topic")  # fmt: skip
        assert col.keys() == set(expected)  # nothing else under the namespace
        for k, (topic, ros_type) in expected.items():
            got = col.get(k)
            seqs = []
            for t_rx, payload, att in got:
                assert payload[:4] == b"\x00\x01\x00\x00"
                STORE.deserialize_cdr(payload, ros_type)
                assert att is not None and len(att) == 33 and att[16] == 16
                seq, stamp = struct.unpack_from("<qq", att)
                assert 0 < t_rx - stamp < 5_000_000_000  # the source timestamp is the wall clock, ns
                seqs.append(seq)
            # from one publisher, one by one: increasing, and a gap only where a sample was dropped on the
            # way (the view publishes with CongestionControl.DROP: on a machine with every core busy, a sample may go)
            steps = np.diff(seqs)
            assert (steps >= 1).all() and (steps > 1).sum() <= max(1, len(seqs) // 50), (topic, seqs)
        # values: the pose is the follower's tip, stamped in wall-clock time, in the robot's base frame
        k = key(0, "/SHER21/measured_cp", "geometry_msgs/msg/PoseStamped")
        pose = STORE.deserialize_cdr(col.get(k)[-1][1], "geometry_msgs/msg/PoseStamped")
        assert pose.header.frame_id == "sher21_base"
        assert abs(pose.header.stamp.sec + pose.header.stamp.nanosec * 1e-9 - time.time()) < 5
        p = np.array([pose.pose.position.x, pose.pose.position.y, pose.pose.position.z])

        def seen_by_the_watcher():  # one of the follower's samples, exactly (the watcher may lag behind the view)
            tips = np.array([m["tip"] for m in watch.since(0) if m["tip"] is not None])
            return len(tips) and np.min(np.linalg.norm(tips - p, axis=1)) < 1e-12

        # a liveness wait, not a bound: on a loaded machine this process's subscription lags by seconds
        wait_until(seen_by_the_watcher, 60, "the view's pose among the follower's samples")
        state = STORE.deserialize_cdr(col.get(key(0, "/SHER21/operating_state", VIEW_TOPICS["operating_state"]))[-1][1],
                                      "crtk_msgs/msg/OperatingState")  # fmt: skip
        assert state.state in ("ENABLED", "PAUSED") and state.is_homed

        # the liveliness tokens: one node, one publisher per topic, parsed as rmw_zenoh's Entity::make does
        toks = [t for t in tokens(session) if "sher_teleop" in t]
        node = [t for t in toks if t.split("/")[5] == "NN"]
        assert len(node) == 1
        a, domain, zid, nid, eid, kind, enclave, ns, name = node[0].split("/")
        assert (a, domain, kind, enclave, ns, name) == ("@ros2_lv", "0", "NN", "%", "%SHER21", "sher_teleop")
        assert nid == eid and re.fullmatch(r"[0-9a-f]{1,32}", zid)
        assert zid in procs.log(view)  # the view's own session id, as it logs it
        pubs = {}
        for t in toks:
            parts = t.split("/")
            if parts[5] != "MP":
                continue
            assert len(parts) == 13 and all(parts)
            assert parts[1:4] == ["0", zid, nid] and parts[6:9] == ["%", "%SHER21", "sher_teleop"]
            qos = parts[12].split(":")
            assert len(qos) == 6 and [len(q.split(",")) for q in qos[2:]] == [2, 2, 2, 3]
            pubs[parts[9].replace("%", "/")] = (parts[10], parts[11], t)
        assert set(pubs) == {f"/SHER21/{t}" for t in VIEW_TOPICS}
        for topic, (dds_name, type_hash, token) in pubs.items():
            ros_type = VIEW_TOPICS[topic.removeprefix("/SHER21/")]
            assert (dds_name, type_hash) == (dds(ros_type), STORE.hash_rihs01(ros_type))
            gid = xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")
            att = col.get(key(0, topic, ros_type))[-1][2]
            assert att[17:] == gid  # each publisher's GID is its token's hash
    procs.stop(view)
    assert "follower samples published" in procs.log(view)


class FakeMtm:
    """A CRTK device on ROS 2, as rmw_zenoh would put it: measured_cp, operating_state and the foot pedals."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.lock = threading.Lock()
        self.put_lock = threading.Lock()
        self.p = np.array([0.01, -0.02, 0.03])
        self.seqs: dict[str, int] = {}
        self.publishing = True
        self.stop = threading.Event()
        self.forces: list = []
        self._sub = session.declare_subscriber(
            f"0/MTMR/servo_cf/{dds('geometry_msgs/msg/WrenchStamped')}/*", lambda s: self.forces.append(s)
        )
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def put(self, topic: str, ros_type: str, msg) -> None:
        k = key(0, topic, ros_type)
        gid = xxhash.xxh3_128_intdigest(k.encode()).to_bytes(16, "little")
        with self.put_lock:  # one thread at a time on the session
            self.seqs[k] = self.seqs.get(k, 0) + 1
            self.session.put(k, bytes(STORE.serialize_cdr(msg, ros_type)), attachment=attachment(self.seqs[k], gid))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self._sub.undeclare()

    def header(self):
        T = STORE.types
        sec, ns = divmod(time.time_ns(), 1_000_000_000)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns), frame_id="MTMR")

    def state(self, state: str) -> None:
        T = STORE.types
        msg = T["crtk_msgs/msg/OperatingState"](header=self.header(), state=state, is_homed=True, is_busy=False)
        self.put("/MTMR/operating_state", "crtk_msgs/msg/OperatingState", msg)

    def button(self, topic: str, pressed: bool) -> None:
        T = STORE.types
        msg = T["sensor_msgs/msg/Joy"](header=self.header(), axes=np.zeros(0, np.float32),
                                       buttons=np.array([1 if pressed else 0], np.int32))  # fmt: skip
        self.put(topic, "sensor_msgs/msg/Joy", msg)

    def _run(self) -> None:
        T = STORE.types
        while not self.stop.wait(0.005):  # 200 Hz
            with self.lock:
                if not self.publishing:
                    continue
                p = self.p.copy()
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            )
            self.put("/MTMR/measured_cp", "geometry_msgs/msg/PoseStamped",
                     T["geometry_msgs/msg/PoseStamped"](header=self.header(), pose=pose))  # fmt: skip

    def move(self, dp, seconds: float = 1.0) -> None:
        """Move by ``dp`` (m) in a straight line over ``seconds`` (slow: the follower's tip speed limit)."""
        start = self.p.copy()
        n = int(seconds / 0.01)
        for i in range(1, n + 1):
            with self.lock:
                self.p = start + np.asarray(dp) * i / n
            time.sleep(0.01)


# this test process (the device) runs on the normal scheduler: a generous bound here, test_crtk_device checks
# the default one. The nodes run on it too: two SCHED_FIFO nodes saturate a 2-core machine, and a device on the
# normal scheduler then gets no CPU for a second or more (seen in CI); this test is about the protocol. With the
# nodes off real time, a run beside a two-job study still saw a second without a pose reaching the leader.
STALE_MS = 2000


def leader_status(session: zenoh.Session, leader_id: str) -> dict:
    """The leader's status document, or {} without an answer."""
    for reply in session.get(f"sher/sher21/status/leader/{leader_id}", timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return {}


def device_status(session: zenoh.Session, leader_id: str) -> dict:
    """The leader's view of its CRTK device (its status document), or {} without an answer."""
    return leader_status(session, leader_id).get("device_status", {})


def test_a_crtk_device_on_ros2_drives_the_follower_through_the_leader(procs):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # (and a 1.5 s watchdog, a 1 s loop guard and a 1 s clock slack: nodes off real time beside two busy cores
    # stall now and then, up to 0.7 s between two of the leader's samples, and a hold in mid-move would need a
    # new press; an engage sample delivered late, then the burst after it, look 0.6 s ahead of the stream. This
    # test is about the CRTK device: the watchdog, the guard and the stream rules have their own)
    follower = procs.start("follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation",
                           "--no-realtime", "--watchdog-ms", "1500", "--set", "control.loop_guard_ms=1000",
                           "--set", "security.clock_slack_ms=1000", name="follower")  # fmt: skip
    leader_endpoint = f"tcp/127.0.0.1:{free_port()}"
    leader = procs.start(
        "leader", "--device", "crtk", "--ros-topic", "/MTMR", "--leader-id", "mtm", "--scale", "0.5",
        "--connect", endpoint, "--listen", leader_endpoint, "--no-multicast", "--no-realtime",
        "--set", f"ros.crtk_stale_ms={STALE_MS}", name="leader",
    )  # fmt: skip
    with zenoh.open(zenoh_config(connect=[endpoint, leader_endpoint])) as session:
        watch = Watcher(session)
        mtm = FakeMtm(session)
        try:
            # the leader's subscriptions are visible to ROS 2 (and we wait for them before pressing anything)
            wait_until(lambda: any("/MS/" in t and "%MTMR%measured_cp" in t for t in tokens(session)), 30,
                       "the leader's ROS 2 subscriptions")  # fmt: skip
            wait_until(lambda: watch.last() is not None, 30, "the follower")
            wait_until(lambda: device_status(session, "mtm").get("pose_age_ms") is not None, 10,
                       "the leader to receive measured_cp")  # fmt: skip
            tip0 = np.array(watch.last()["tip"])
            mtm.button("/footpedals/operatorpresent", True)
            time.sleep(0.3)
            assert watch.last()["state"] == "idle"  # present, but the device is not ENABLED: nothing moves

            mtm.state("ENABLED")
            # topics are not ordered with each other: the press must not overtake the state
            wait_until(lambda: device_status(session, "mtm").get("operating_state") == "ENABLED", 10,
                       "the leader to see the device ENABLED")  # fmt: skip

            def engaged_after(first, again, what: str) -> None:
                """``first`` starts an epoch; on a loaded machine its first sample can reach the follower
                later than the follower's engage freshness bound, which refuses the epoch (``ignored epoch``):
                then, as an operator would, start another with ``again`` (at most three epochs)."""
                for attempt in range(3):
                    refused = procs.log(follower).count("ignored epoch")
                    (first if attempt == 0 else again)()
                    deadline = time.monotonic() + 10
                    while time.monotonic() < deadline:
                        if watch.last()["state"] == "following" and watch.last()["leader"] == "mtm":
                            return
                        if procs.log(follower).count("ignored epoch") > refused:
                            break  # refused as stale: again
                        time.sleep(0.02)
                    else:
                        raise AssertionError(f"timed out after 10 s waiting for {what}")
                raise AssertionError(f"{what}: the follower refused three epochs as stale")

            def toggle(topic: str, key: str, first: bool) -> None:
                """``first``, then back: the second message only once the leader's loop has read the first
                (it takes the newest button state each cycle, and a loaded leader can get both in one
                cycle, a press faster than a foot can make it)."""
                mtm.button(topic, first)
                wait_until(lambda: leader_status(session, "mtm").get(key) is first, 10, f"the leader to read {topic}")
                mtm.button(topic, not first)

            def press() -> None:
                toggle("/footpedals/operatorpresent", "operator_present", False)

            engaged_after(press, press, "the follower to follow the CRTK leader")
            mtm.move((0.004, 0.0, 0.0), 1.0)
            wait_until(lambda: abs(watch.last()["tip"][0] - tip0[0] - 0.002) < 5e-5, 10, "the tip 2 mm along x")

            mtm.button("/footpedals/clutch", True)  # clutch: move back, the tip stays
            wait_until(lambda: watch.last()["state"] == "hold", 5, "the follower to hold while clutched")
            mtm.move((-0.006, 0.0, 0.0), 0.5)
            time.sleep(0.2)
            assert abs(watch.last()["tip"][0] - tip0[0] - 0.002) < 5e-5

            def clutch_again() -> None:
                toggle("/footpedals/clutch", "clutch", True)

            # releasing the clutch starts a new epoch from where the tip is
            engaged_after(lambda: mtm.button("/footpedals/clutch", False), clutch_again, "following after the clutch")
            mtm.move((0.0, 0.002, 0.0), 0.5)
            wait_until(lambda: abs(watch.last()["tip"][1] - tip0[1] - 0.001) < 5e-5, 10, "the tip 1 mm along y")
            assert abs(watch.last()["tip"][0] - tip0[0] - 0.002) < 5e-5

            assert mtm.forces, "no servo_cf from the leader"
            f = mtm.forces[-1]
            assert f.attachment is not None and len(f.attachment.to_bytes()) == 33
            # the force the leader renders (the sclera's reaction after the lateral moves), not a zero wrench
            felt = [STORE.deserialize_cdr(s.payload.to_bytes(), "geometry_msgs/msg/WrenchStamped").wrench
                    for s in list(mtm.forces)]  # fmt: skip
            felt_N = max(np.linalg.norm([w.force.x, w.force.y, w.force.z]) for w in felt)
            rendered_N = max(np.linalg.norm(m["haptic"]) for m in watch.since(0.0, "leader"))
            assert 1e-3 < felt_N <= 0.88 and felt_N == pytest.approx(rendered_N, rel=0.2), (felt_N, rendered_N)
            assert all(w.torque.x == w.torque.y == w.torque.z == 0.0 for w in felt)  # a force at the stylus tip

            with mtm.lock:  # the device goes quiet: the leader disengages, the follower holds
                mtm.publishing = False
            wait_until(lambda: "measured_cp stale" in procs.log(leader), 5 + STALE_MS / 1e3,
                       "the leader to see the device stale")  # fmt: skip
            wait_until(lambda: watch.last()["state"] == "hold", 5, "the follower to hold on a stale device")
            with mtm.lock:
                mtm.publishing = True
            time.sleep(2 * STALE_MS / 1e3)
            assert watch.last()["state"] == "hold"  # fresh again, but no new press: still holding
        except AssertionError as exc:
            crtk = [line for line in procs.log(leader).splitlines() if "CRTK" in line or "engage" in line]
            states = [line for line in procs.log(follower).splitlines() if " -> " in line or "ERROR" in line]
            device = device_status(session, "mtm")  # what the leader refused, and when it last took a pose
            raise AssertionError(f"{exc}; the leader said: {crtk[-10:]}; the follower: {states[-6:]}; "
                                 f"its device: {device}") from exc  # fmt: skip
        finally:
            mtm.close()
    procs.stop(leader)
