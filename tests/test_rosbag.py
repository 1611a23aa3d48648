"""rosbag2 MCAP recordings, read back by third-party readers (rosbags' AnyReader, and mcap's
reader with mcap_ros2's decoder): topics, types, counts, encodings, type hashes, and values
equal to the CSV of the same samples."""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import time

import numpy as np
import pinocchio as pin
import pytest
import yaml
import zenoh
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from bridge.recording import RowWriter, load, row
from bridge.rosbag import BagWriter, typestore
from common.codec import encode_leader_measured, encode_measured, encode_servo
from common.errors import SherTeleopError
from tests.processes import Procs, free_port, wait_until, zenoh_config
from tests.test_codec import LEADER, MEASURED, SERVO

N = 40


def samples():
    """N follower samples 1 ms apart, the tip moving and turning, a new servo every other one,
    the state going to fault at the end (and a reading missing there, as on the wire)."""
    out = []
    for i in range(N):
        m = dataclasses.replace(
            MEASURED, seq=i + 1, t=5_000_000_000 + i * 1_000_000,
            tip=(MEASURED.tip[0] + 1e-6 * i, MEASURED.tip[1], MEASURED.tip[2] - 2e-6 * i),
            rot=(0.01 * i, -0.02, 0.3), fs=(0.001 * i, -0.002 * i), fs_norm=math.hypot(0.001 * i, 0.002 * i),
            state="fault" if i >= N - 3 else "following", fault="encoder frozen" if i >= N - 3 else None,
        )  # fmt: skip
        s = dataclasses.replace(SERVO, seq=SERVO.seq + i // 2, cp=(1e-4 * (i // 2), 0.0, 0.0))
        out.append((m, s, LEADER))
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("bag")
    with RowWriter(d / "r.csv") as csv_writer, BagWriter(d / "bag", namespace="SHER21") as bag:
        for m, s, lm in samples():
            cells = row(m, s, lm, "1")
            csv_writer.write(cells)
            bag.write(cells)
    return d / "bag", load(d / "r.csv")


def read_all(bag):
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        msgs: dict[str, list] = {}
        for connection, t_ns, raw in reader.messages():
            msgs.setdefault(connection.topic, []).append((t_ns, reader.deserialize(raw, connection.msgtype)))
    return topics, msgs


def test_the_bag_has_the_crtk_topics_types_and_counts(recorded):
    bag, cols = recorded
    topics, msgs = read_all(bag)
    assert topics == {f"/SHER21/{k}": v for k, v in BagWriter.topics().items()}
    for name in ("measured_js", "measured_cp", "sclera/measured_cf", "handle/measured_cf", "operating_state"):
        assert len(msgs[f"/SHER21/{name}"]) == N
    assert len(msgs["/SHER21/servo_cr"]) == N // 2  # once per new leader sample
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    store = typestore()
    for entry in meta["topics_with_message_count"]:
        t = entry["topic_metadata"]
        assert t["serialization_format"] == "cdr"
        assert t["type_description_hash"] == store.hash_rihs01(t["type"])


def test_the_bag_holds_the_values_of_the_csv(recorded):
    bag, cols = recorded
    _, msgs = read_all(bag)
    stamps = [t for t, _ in msgs["/SHER21/measured_cp"]]
    assert stamps == [round(t * 1e9) for t in cols["t_s"]]
    js = [m for _, m in msgs["/SHER21/measured_js"]]
    q = np.column_stack([cols[c] for c in cols if c.startswith("q_")])
    assert np.array_equal(np.array([m.position for m in js]), q)
    for k, (_, pose) in enumerate(msgs["/SHER21/measured_cp"]):
        p = pose.pose.position
        assert (p.x, p.y, p.z) == (cols["tip_x_m"][k], cols["tip_y_m"][k], cols["tip_z_m"][k])
        q = pose.pose.orientation
        R = pin.Quaternion(np.array([q.x, q.y, q.z, q.w])).toRotationMatrix()
        assert np.allclose(pin.log3(R), [cols["rot_x_rad"][k], cols["rot_y_rad"][k], cols["rot_z_rad"][k]], atol=1e-12)
    fs = np.array([[m.wrench.force.x, m.wrench.force.y] for _, m in msgs["/SHER21/sclera/measured_cf"]])
    assert np.array_equal(fs, np.column_stack([cols["fs_x_N"], cols["fs_y_N"]]))
    states = [m.state for _, m in msgs["/SHER21/operating_state"]]
    assert states == ["ENABLED"] * (N - 3) + ["FAULT"] * 3
    cp = [m.transform.translation.x for _, m in msgs["/SHER21/servo_cr"]]
    assert cp == sorted(set(cols["cp_x_m"].tolist()))
    diag = msgs["/SHER21/diagnostics"][-1][1].status[0]
    assert diag.level == 2 and dict((v.key, v.value) for v in diag.values)["fault"] == "encoder frozen"


def test_measured_cv_is_the_rate_of_the_measured_pose(recorded):
    bag, cols = recorded
    _, msgs = read_all(bag)
    cv = [m.twist for _, m in msgs["/SHER21/measured_cv"]]
    assert math.isnan(cv[0].linear.x)  # no previous pose
    assert cv[5].linear.x == pytest.approx(1e-6 / 1e-3) and cv[5].linear.z == pytest.approx(-2e-6 / 1e-3)
    R = [pin.exp3(np.array([cols["rot_x_rad"][k], cols["rot_y_rad"][k], cols["rot_z_rad"][k]])) for k in (4, 5)]
    w = pin.log3(R[1] @ R[0].T) / 1e-3
    assert [cv[5].angular.x, cv[5].angular.y, cv[5].angular.z] == pytest.approx(w.tolist())


def test_mcap_readers_decode_the_bag_with_ros2msg_schemas(recorded):
    bag, cols = recorded
    with open(bag / "bag.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        seen: dict[str, int] = {}
        for schema, channel, _, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == "/SHER21/sclera/measured_cf":
                k = seen[channel.topic] - 1
                assert decoded.wrench.force.y == cols["fs_y_N"][k]
    assert seen["/SHER21/measured_js"] == N and seen["/SHER21/operating_state"] == N


def test_a_bag_is_never_written_over_and_a_bad_namespace_is_refused(tmp_path):
    (tmp_path / "old").mkdir()
    with pytest.raises(SherTeleopError, match="exists"):
        BagWriter(tmp_path / "old")
    with pytest.raises(SherTeleopError, match="namespace"):
        BagWriter(tmp_path / "new", namespace="9lives/x")
    with pytest.raises(SherTeleopError, match="does not exist"):
        BagWriter(tmp_path / "no" / "bag")


@pytest.mark.network
def test_record_mcap_and_csv_of_the_same_run_hold_the_same_values(tmp_path):
    procs = Procs(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    csv_path = tmp_path / "r.csv"
    try:
        bag_rec = procs.start(
            "record", "--format", "mcap", "--out", str(tmp_path / "bag"), "--listen", endpoint, "--no-multicast",
            "--json", "--ros-namespace", "LAB/SHER", name="record-mcap",
        )  # fmt: skip
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            pubs = {
                k: session.declare_publisher(f"sher/sher21/{k}{suffix}", congestion_control=zenoh.CongestionControl.BLOCK)
                for k, suffix in (("measured", ""), ("servo_cr", f"/{SERVO.leader}"),
                                  ("leader/measured", f"/{LEADER.leader}"))
            }
            # the bag recorder is the only subscriber yet: matching means it is subscribed
            wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 30, "the bag recorder")
            csv_rec = procs.start("record", "--out", str(csv_path), "--connect", endpoint, "--no-multicast", "--json",
                                  name="record-csv")  # fmt: skip
            warm_up = iter(range(10**6, 2 * 10**6))

            def csv_recorder_has_rows() -> bool:  # warm-up samples until the CSV recorder writes them
                seq = next(warm_up)
                pubs["measured"].put(encode_measured(dataclasses.replace(MEASURED, seq=seq, t=seq * 1_000)))
                return csv_path.exists() and csv_path.read_text().count("\n") > 1

            wait_until(csv_recorder_has_rows, 30, "the CSV recorder")
            pubs["leader/measured"].put(encode_leader_measured(LEADER))
            for m, s, _ in samples():
                pubs["servo_cr"].put(encode_servo(s))
                pubs["measured"].put(encode_measured(m))
            last_t = samples()[-1][0].t / 1e9
            wait_until(lambda: f"{last_t!r}," in csv_path.read_text(), 20, "the last sample in the CSV")
        for p in (csv_rec, bag_rec):
            assert procs.stop(p, signal.SIGINT) == 0, procs.log(p)
    finally:
        procs.cleanup()
    summary = json.loads(procs.log(bag_rec).strip().splitlines()[-1])
    cols = load(csv_path)
    _, msgs = read_all(tmp_path / "bag")
    assert summary["rows"] == len(msgs["/LAB/SHER/measured_cp"]) > N
    meta = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    offset = int(meta["custom_data"]["sher_teleop.clock_offset_ns"])
    assert abs(offset - (time.time_ns() - time.monotonic_ns())) < 60e9  # stamps in wall-clock time
    stamp = lambda h: h.stamp.sec * 10**9 + h.stamp.nanosec - offset  # noqa: E731  (back to the follower's clock)
    bag = {stamp(m.header): m.wrench.force for _, m in msgs["/LAB/SHER/sclera/measured_cf"]}
    csv = {round(t * 1e9): (x, y) for t, x, y in zip(cols["t_s"], cols["fs_x_N"], cols["fs_y_N"])}
    ours = [m.t for m, _, _ in samples()]
    assert all(t in bag and t in csv for t in ours)  # BLOCK congestion control on loopback: nothing lost
    assert all((bag[t].x, bag[t].y) == csv[t] for t in ours)


@pytest.mark.slow
def test_bench_record_times_both_writers_on_the_same_rows(capsys):
    from bench import record

    result = record.main(rows=300)
    assert result["rows"] == 300 and result["csv_us_per_row"] > 0 and result["mcap_us_per_row"] > 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["ratio"] == result["ratio"]
