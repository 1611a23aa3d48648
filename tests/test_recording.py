"""The recorder: CSV round trip, gap counting on the wire, crash safety (SIGKILL)."""

from __future__ import annotations

import csv
import dataclasses
import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bridge.recorder import GapCounter
from bridge.recording import COLUMNS, RowWriter, load, row
from common.codec import encode_leader_measured, encode_measured, encode_servo
from tests.processes import Procs, free_port, wait_until, zenoh_config
from tests.test_codec import LEADER, MEASURED, SERVO


def measured(seq: int, **changes):
    return dataclasses.replace(MEASURED, seq=seq, t=1_000_000 * seq, **changes)


def test_row_round_trip_is_exact(tmp_path):
    path = tmp_path / "r.csv"
    with RowWriter(path) as w:
        w.write(row(MEASURED, SERVO, LEADER, trial="7"))
        w.write(row(measured(4, fault="fbg stale"), None, None, trial="7"))
    cols = load(path)
    assert list(cols) == list(COLUMNS)
    assert cols["t_s"][0] == MEASURED.t / 1e9 and cols["seq"].tolist() == [3, 4]
    assert cols["trial"][0] == "7" and cols["mode"][0] == "adaptive-teleoperation"
    assert [cols[f"q_{j}"][0] for j in ("x_m", "y_m", "z_m", "rot_rad", "tilt_rad")] == list(MEASURED.q)
    assert [cols[f"tip_{a}_m"][0] for a in "xyz"] == list(MEASURED.tip)
    assert (cols["fs_x_N"][0], cols["fs_y_N"][0], cols["fs_norm_N"][0]) == (*MEASURED.fs, MEASURED.fs_norm)
    assert cols["adaptive_x"][0] == 1 and cols["adaptive_y"][0] == 0
    assert cols["cycle_time_s"][0] == MEASURED.cycle_us / 1e6
    assert cols["leader_id"][0] == "omni-1" and cols["leader_epoch"][0] == SERVO.epoch
    assert [cols[f"cp_{a}_m"][0] for a in "xyz"] == list(SERVO.cp)
    assert cols["rtt_p50_s"][0] == LEADER.latency.rtt_p50 / 1e3
    assert [cols[f"haptic_{a}_N"][0] for a in "xyz"] == list(LEADER.haptic)
    # no leader yet: empty cells, read back as NaN; text stays text
    assert cols["leader_id"][1] == "" and cols["scale"][1] != cols["scale"][1]
    assert cols["fault"][1] == "fbg stale"


def test_rows_reach_the_os_within_the_flush_period(tmp_path):
    """Whole rows only, and none older than flush_s left in the process (a SIGKILL loses no more)."""
    now = [0.0]
    path = tmp_path / "r.csv"
    w = RowWriter(path, flush_s=0.05, clock=lambda: now[0])
    on_disk = lambda: path.read_text().splitlines()  # noqa: E731  read through another handle
    assert on_disk() == [",".join(COLUMNS)]  # the header at once
    for k in range(100):
        now[0] = k * 0.001
        w.write(row(measured(k), None, None))
        lines = on_disk()
        written = [int(line.split(",")[1]) for line in lines[1:]]
        assert written == list(range(len(written)))  # a prefix, whole rows
        assert len(written) >= k + 1 - 50  # rows written more than 50 ms ago are all on disk
    w.close()
    assert len(on_disk()) == 101


def test_gap_counter():
    g = GapCounter()
    for s in [1, 2, 3, 6, 7, 7, 5, 8, 20]:
        g.add(s)
    assert (g.received, g.gaps, g.missing, g.out_of_order) == (9, 2, 2 + 11, 2)


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.cleanup()


def start_recorder(procs, tmp_path, *extra):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "rec.csv"
    p = procs.start(
        "record", "--out", str(out), "--listen", endpoint, "--no-multicast", "--json", *extra, name="record"
    )
    session = zenoh.open(zenoh_config(connect=[endpoint]))
    pubs = {
        k: session.declare_publisher(f"sher/sher21/{k}{suffix}", congestion_control=zenoh.CongestionControl.BLOCK)
        for k, suffix in (("measured", ""), ("servo_cr", f"/{SERVO.leader}"), ("leader/measured", f"/{LEADER.leader}"))
    }
    wait_until(lambda: all(pub.matching_status.matching for pub in pubs.values()), 30, "the recorder's subscribers")
    return p, session, pubs, out


@pytest.mark.network
def test_record_process_round_trip_and_gaps(procs, tmp_path):
    p, session, pubs, out = start_recorder(procs, tmp_path, "--trial", "3")
    try:
        skipped = {10, 20, 21, 22}
        pubs["leader/measured"].put(encode_leader_measured(LEADER))
        sent = []
        for seq in range(1, 61):
            if seq == 30:  # once the rows before it are written (on a loaded machine the keys' threads drift apart)
                wait_until(lambda: out.read_text().count("\n") == len(sent) + 1, 20, "the first rows on disk")
                pubs["servo_cr"].put(encode_servo(dataclasses.replace(SERVO, seq=99)))
            if seq in skipped:
                continue
            pubs["measured"].put(encode_measured(measured(seq)))
            sent.append(seq)
            time.sleep(0.001)
        wait_until(lambda: out.read_text().count("\n") == len(sent) + 1, 20, "every row on disk")
    finally:
        session.close()
    assert procs.stop(p, signal.SIGINT) == 0
    summary = json.loads(procs.log(p).strip().splitlines()[-1])
    assert summary["measured"] == {"received": 56, "gaps": 2, "missing": 4, "out_of_order": 0}
    assert summary["rows"] == 56
    cols = load(out)
    assert cols["seq"].tolist() == sent
    assert set(cols["trial"]) == {"3"}
    # the newest servo_cr joins the rows once it arrived (the keys are delivered on separate threads)
    with_servo = cols["seq"][cols["leader_seq"] == 99]
    assert with_servo.min() >= 30 and with_servo.tolist() == [s for s in sent if s >= with_servo.min()]
    rtt = cols["rtt_p50_s"]  # from leader/measured, put first, but on another key: it may join a row or two late
    assert (rtt[~np.isnan(rtt)] == LEADER.latency.rtt_p50 / 1e3).all() and np.isnan(rtt).sum() < 10


@pytest.mark.network
def test_record_survives_sigkill(procs, tmp_path):
    p, session, pubs, out = start_recorder(procs, tmp_path)
    try:
        for seq in range(1, 201):  # a burst, then the stream pauses
            pubs["measured"].put(encode_measured(measured(seq)))
        time.sleep(0.1)  # the bound under test: everything older than 100 ms is in the file
        t_kill = time.monotonic()
        seq = 201
        while time.monotonic() - t_kill < 0.3:  # kill it in mid-stream
            pubs["measured"].put(encode_measured(measured(seq)))
            seq += 1
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        session.close()
    text = out.read_text()
    assert text.endswith("\n")
    rows = list(csv.reader(text.splitlines()))
    assert rows[0] == list(COLUMNS) and all(len(r) == len(COLUMNS) for r in rows)
    seqs = [int(r[1]) for r in rows[1:]]
    assert seqs == list(range(1, len(seqs) + 1))  # contiguous prefix of what was sent
    assert len(seqs) >= 200, "samples older than 100 ms were lost"


def test_null_readings_become_empty_cells(tmp_path):
    path = tmp_path / "r.csv"
    nulls = dict(q=None, tip=None, rot=None, fs=None, fs_norm=None, ftip=None, depth=None, wrench=None)
    with RowWriter(path) as w:
        w.write(row(measured(5, state="fault", fault="joints_stale: 13 ms", **nulls), SERVO, LEADER))
    with open(path, newline="") as f:
        header, cells = list(csv.reader(f))
    got = dict(zip(header, cells))
    assert len(cells) == len(COLUMNS)
    assert all(got[c] == "" for c in ("q_x_m", "tip_z_m", "rot_x_rad", "fs_norm_N", "depth_m", "handle_tz_Nm"))
    assert got["state"] == "fault" and got["fault"] == "joints_stale: 13 ms" and got["qdot_x_m_s"] == "0.0"
    cols = load(path)
    assert np.isnan(cols["tip_x_m"][0]) and cols["seq"][0] == 5


def test_a_write_error_is_reported_with_the_rows_really_in_the_file_and_nothing_piles_up(tmp_path):
    """Found with the disk full: the buffer grew on every call, the counter counted rows that never
    reached the disk, close() failed. Here the file's descriptor is swapped for /dev/full mid-way."""
    import os

    from bridge.recording import RecordingWriteError

    path = tmp_path / "r.csv"
    now = [0.0]
    w = RowWriter(path, flush_s=0.05, clock=lambda: now[0])
    for k in range(100):
        now[0] = k * 0.001
        w.write(row(measured(k), None, None))
    w.flush()
    assert w.rows_written == 100
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, w._fd)
    os.close(full)
    errors = []
    for k in range(100, 3000):
        now[0] = k * 0.001
        try:
            w.write(row(measured(k), None, None))
        except RecordingWriteError as exc:
            errors.append(exc)
    assert len(errors) == 1  # raised once, when it happened
    message = str(errors[0])
    assert str(path) in message and "No space left on device" in message and "100 rows are in the file" in message
    assert w.rows == 3000 and w.rows_written == 100 and w.rows_lost == 2900
    assert w._buffer.tell() == 0 and not w._ends  # nothing piles up in memory
    w.close()  # closes without raising again
    assert w._fd is None
    cols = load(path)
    assert cols["seq"].tolist() == list(range(100))  # exactly what it says is there


def test_a_partly_written_row_is_cut_from_the_file(tmp_path, monkeypatch):
    import errno
    import os

    from bridge import recording
    from bridge.recording import RecordingWriteError

    path = tmp_path / "r.csv"
    w = RowWriter(path, flush_s=1e9, clock=lambda: 0.0)
    for k in range(10):
        w.write(row(measured(k), None, None))
    real_write, calls = os.write, [0]

    def short_then_full(fd, data):  # the disk fills in the middle of the 8th row
        calls[0] += 1
        if calls[0] == 1:
            ends = [i for i, c in enumerate(bytes(data)) if c == ord("\n")]
            return real_write(fd, bytes(data)[: ends[6] + 1 + 10])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recording.os, "write", short_then_full)
    with pytest.raises(RecordingWriteError, match="7 rows are in the file"):
        w.flush()
    monkeypatch.setattr(recording.os, "write", real_write)
    w.close()
    assert load(path)["seq"].tolist() == list(range(7))
    assert path.read_text().endswith("\n")


def test_rows_are_confirmed_on_disk_every_fsync_period(tmp_path, monkeypatch):
    import os

    from bridge import recording

    synced = []
    monkeypatch.setattr(recording.os, "fsync", lambda fd: synced.append(fd) or os.fstat(fd))
    now = [0.0]
    w = RowWriter(tmp_path / "r.csv", flush_s=0.05, clock=lambda: now[0], fsync_s=1.0)
    for k in range(3000):  # 3 s
        now[0] = k * 0.001
        w.write(row(measured(k), None, None))
    assert 2 <= len(synced) <= 3 and w.rows_synced >= 1900
    w.close()
    assert w.rows_synced == 3000


@pytest.mark.network
def test_record_on_sigterm_writes_everything_it_received_and_says_so(procs, tmp_path):
    p, session, pubs, out = start_recorder(procs, tmp_path, "--fsync-s", "0.2")
    try:
        for seq in range(1, 2001):  # a stream, then SIGTERM in mid-stream: no pause to flush in
            pubs["measured"].put(encode_measured(measured(seq)))
        p.send_signal(signal.SIGTERM)
        assert p.wait(20) == 0
    finally:
        session.close()
    summary = json.loads(procs.log(p).strip().splitlines()[-1])
    cols = load(out)
    assert summary["rows"] == summary["rows_received"] == summary["measured"]["received"] == len(cols["seq"])
    assert summary["rows_synced"] == summary["rows"] and summary["rows_lost"] == 0 and summary["error"] is None
    assert cols["seq"].tolist() == list(range(1, len(cols["seq"]) + 1))


@pytest.mark.network
def test_record_on_a_full_disk_names_the_file_and_the_error_reports_the_rows_kept_and_exits_1(procs, tmp_path):
    """A 64 KiB tmpfs (root only: skipped where mounting is not permitted) fills after some rows."""
    import subprocess

    disk = tmp_path / "small"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        out = disk / "rec.csv"
        p = procs.start("record", "--out", str(out), "--listen", endpoint, "--no-multicast", "--json", name="record")
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            pub = session.declare_publisher("sher/sher21/measured", congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: pub.matching_status.matching, 30, "the recorder's subscriber")
            seq = 0
            while p.poll() is None and seq < 100_000:  # about 450 bytes a row: 64 KiB hold about 140
                seq += 1
                pub.put(encode_measured(measured(seq)))
                if seq % 50 == 0:
                    time.sleep(0.01)
            assert p.wait(20) == 1
        log = procs.log(p)
        assert f"writing {out} failed: No space left on device" in log, log[-2000:]
        summary = json.loads(next(line for line in log.splitlines() if line.startswith("{")))
        cols = load(out)
        assert summary["rows"] == len(cols["seq"]) > 0  # what it says is in the file is in the file
        assert cols["seq"].tolist() == list(range(1, len(cols["seq"]) + 1))
        assert summary["rows_lost"] > 0 and summary["rows_received"] == summary["rows"] + summary["rows_lost"]
        assert out.read_text().endswith("\n")
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_the_protocol_doc_lists_the_columns_in_order():
    """docs/protocol.md's header block is the file's first line (wrapped after commas)."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    block = doc.split("one line in the file, wrapped here after commas):", 1)[1].split("```", 2)[1]
    assert "".join(line.strip() for line in block.splitlines()) == ",".join(COLUMNS)
