"""The Net F/T backend (RDT over UDP) against the emulated box."""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest

from common.config import load_config
from follower.backends.netft import NetFtError, NetFtHandle, parse_rdt
from sim.emulators.lab import EmulatedLab
from sim.emulators.netft import RAW_OFFSET
from tests.helpers import RecordingLink
from tests.processes import free_port, wait_until


def test_rdt_records_parse_big_endian():
    data = struct.pack("!IIIiiiiii", 7, 70, 0, 1_000_000, -2_000_000, 3, -4, 5, -6)
    seq, ft_seq, status, counts = parse_rdt(data)
    assert (seq, ft_seq, status) == (7, 70, 0) and counts.tolist() == [1e6, -2e6, 3, -4, 5, -6]
    with pytest.raises(NetFtError, match="36 expected"):
        parse_rdt(data[:-1])


@pytest.fixture
def lab():
    with EmulatedLab(load_config(), devices=("netft",)) as lab:
        yield lab


def handle_for(lab, *overrides) -> NetFtHandle:
    return NetFtHandle(load_config([*lab.overrides(), *overrides]).hardware.netft)


def close_to_truth(handle, lab, atol):
    handle.sync(time.monotonic())
    return np.allclose(handle.read_wrench().wrench_body, lab.world.read_wrench().wrench_body, atol=atol)


@pytest.mark.network
def test_bias_at_start_removes_the_gauge_offset_and_counts_scale_to_si(lab):
    handle = handle_for(lab)
    handle.connect()
    wait_until(lambda: close_to_truth(handle, lab, 0.01), 2.0, "the biased reading")  # noise 1.5 mN RMS
    handle.close()
    raw = handle_for(lab, "hardware.netft.bias_at_start=false", "hardware.netft.counts_per_force=2e6")
    assert not lab.netft.bias.any()  # the bias above was the backend's own: the box's is not used
    lab.netft.scale[:3] = 2e6  # the box's cfgcpf
    raw.connect()
    time.sleep(0.02)
    assert raw.read_wrench().wrench_body[:3] == pytest.approx(RAW_OFFSET[:3], abs=0.01)  # not biased: the offset
    raw.close()


@pytest.mark.network
def test_the_sensor_frame_is_rotated_into_the_body_frame():
    cfg = load_config(["hardware.netft.rotation_rpy_deg=[0.0, 0.0, 90.0]"])
    with EmulatedLab(cfg, devices=("netft",)) as lab:  # the box is mounted turned by 90 deg about z
        lab.netft.bias[:] = 0
        handle = NetFtHandle(
            load_config([*lab.overrides(), "hardware.netft.rotation_rpy_deg=[0.0, 0.0, 90.0]"]).hardware.netft
        )
        handle.connect()
        wait_until(lambda: close_to_truth(handle, lab, 0.01), 2.0, "the rotated reading")
        handle.close()


@pytest.mark.network
def test_status_errors_stale_streams_and_gaps(lab):
    handle = handle_for(lab, "hardware.netft.stale_ms=5000")  # the gap and the status word here
    handle.connect()
    lab.netft.rdt_seq += 3
    wait_until(lambda: handle.records_lost == 3, 10.0, "the gap to be counted")
    lab.netft.status = 0x80010000
    assert "status 0x80010000" in wait_until(lambda: (handle.sync(time.monotonic()), handle.fault())[1], 2.0, "fault")
    handle.close()
    handle = handle_for(lab, "hardware.netft.stale_ms=300")
    lab.netft.status = 0
    handle.connect()
    lab.netft.remaining = 0  # the box stops streaming
    assert "no RDT record" in wait_until(lambda: (handle.sync(time.monotonic()), handle.fault())[1], 2.0, "fault")
    handle.close()
    nobody = NetFtHandle(load_config(["hardware.netft.address=127.0.0.1", f"hardware.netft.port={free_port()}",
                                      "hardware.netft.connect_timeout_s=0.3"]).hardware.netft)  # fmt: skip
    with pytest.raises(NetFtError, match="RDT records from the Net F/T"):
        nobody.connect()


def test_ati_cal_files_are_read_in_si_units(tmp_path):
    from common.ati_cal import EXAMPLE_PATH, load_ati_calibration
    from common.errors import ConfigError

    cal = load_ati_calibration(EXAMPLE_PATH)
    text = EXAMPLE_PATH.read_text()
    first_tx = float(text.split('Name="Tx" values="')[1].split()[0])
    assert cal.serial == "FT-EXAMPLE" and cal.matrix_si[3, 0] == pytest.approx(first_tx * 1e-3)  # N-mm -> N m
    bad = tmp_path / "bad.cal"
    bad.write_text(text.replace('Name="Tz"', 'Name="Tq"'))
    with pytest.raises(ConfigError, match="needs UserAxis"):
        load_ati_calibration(bad)


@pytest.mark.network
def test_the_analog_variant_reads_the_gauges_from_the_galil_record():
    from follower.backends.galil import GalilRobot
    from follower.backends.galil_analog import GalilAnalogHandle

    with EmulatedLab(load_config(), devices=("galil",)) as lab:
        cfg = load_config([*lab.overrides(), "hardware.galil.watchdog_ms=500", "hardware.galil.record_timeout_ms=500"])
        robot = GalilRobot(cfg.hardware.galil, lab.model.limits)
        handle = GalilAnalogHandle(cfg.hardware.galil_analog, robot)
        robot.connect()
        handle.connect()  # the bias: the unloaded gauges' voltages
        # 16-bit quantisation of +-10 V through the example matrix: about 5 mN, 0.06 mN m
        wait_until(lambda: np.allclose(handle.read_wrench().wrench_body, lab.world.read_wrench().wrench_body,
                                       atol=[0.02] * 3 + [0.0005] * 3), 2.0, "the analog wrench")  # fmt: skip
        robot.close()


FAST = (  # short bounds for the outage test (the defaults suit a lab: docs/hardware.md)
    "hardware.netft.reconnect_min_s=0.05",
    "hardware.netft.reconnect_max_s=0.2",
    "hardware.netft.stale_ms=200",
    "hardware.netft.bias_samples=20",
)


@pytest.mark.network
def test_a_box_that_stops_sending_is_asked_again_keeps_the_bias_and_waits_for_a_reset(lab, caplog):
    handle = handle_for(lab, *FAST)
    handle.connect()
    wait_until(lambda: close_to_truth(handle, lab, 0.01), 2.0, "the biased reading")
    records = handle.records
    wait_until(lambda: handle.records > records + 100, 2.0, "0.1 s of records (the box's sample rate)")
    lab.netft.mute = True  # the cable pulled: the box runs on, and hears nothing of ours
    assert "no RDT record" in wait_until(handle.fault, 2.0, "the stale fault")
    assert "no RDT record" in handle.reset_fault() and handle.fault() is not None  # refused while silent
    # the requests while it is away are bounded, not a busy loop
    t0, heard0 = time.monotonic(), lab.netft.requests_received  # (a mute emulator counts what it hears)
    wait_until(lambda: lab.netft.requests_received - heard0 >= 2, 3.0, "two requests")
    time.sleep(0.4)  # counting requests, not synchronising
    heard = lab.netft.requests_received - heard0
    bound = math.ceil(math.log2(0.2 / 0.05)) + 2 + math.floor((time.monotonic() - t0) / 0.2) + 1
    assert 2 <= heard <= bound, (heard, bound)
    records = handle.records
    lab.netft.mute = False  # the cable back: the next request is answered
    wait_until(lambda: handle.records > records + 20, 3.0, "records again")
    assert handle.fault() is not None  # records again, and still in fault: only a reset clears it
    assert handle.reset_fault() is None
    handle.sync(time.monotonic())
    assert handle.fault() is None
    wait_until(lambda: close_to_truth(handle, lab, 0.01), 2.0, "the reading with the bias of the start")
    handle.close()
    said = [r.getMessage() for r in caplog.records]
    assert sum("asking it to stream again" in m for m in said) == 1  # once per outage


@pytest.mark.network
@pytest.mark.parametrize("biased_by_the_box", [False, True])
def test_a_box_that_restarted_stays_in_fault_until_the_operator_re_biases_it(lab, biased_by_the_box):
    """Found by review: a box that held a bias of its own (an earlier session's 0x0042, its web page's
    button) loses it when it restarts, and the bias of the start no longer removes the gauges'
    offset; the reset was accepted and a free handle drove the robot at about 4 mm/s. A restart is
    seen by the box's sample counter going back: refused until the operator re-biases (the handle
    free), which no longer needs a restart of the follower."""
    if biased_by_the_box:
        lab.netft.loop.call(lambda: setattr(lab.netft, "bias", lab.netft.raw()))
        time.sleep(0.05)
    handle = handle_for(lab, *FAST)
    handle.connect()
    wait_until(lambda: close_to_truth(handle, lab, 0.01), 2.0, "the biased reading")
    lab.netft.power_off()
    wait_until(handle.fault, 2.0, "the stale fault")
    records = handle.records
    lab.netft.power_on()  # booted: its own bias gone, its sample counter from zero
    wait_until(lambda: handle.records > records + 20, 3.0, "records again")
    for _ in range(3):
        why = handle.reset_fault()
        assert why is not None and "restarted" in why and "reset --rebias" in why, why
        handle.sync(time.monotonic())
        assert handle.fault() is not None
        time.sleep(0.05)
    assert handle.status()["now"] is not None
    assert handle.rebias() is None
    assert "re-biasing" in handle.reset_fault()  # refused until the new bias is taken
    wait_until(lambda: handle.rebiases == 1, 2.0, "the re-bias")
    assert handle.reset_fault() is None and handle.fault() is None
    wait_until(lambda: close_to_truth(handle, lab, 0.01), 2.0, "the reading with the new bias")
    handle.close()


@pytest.mark.network
def test_an_outage_just_after_connect_is_not_taken_for_a_restart(lab):
    """The box's counter rate was unknown for 50 ms after the first record, and an outage then was taken
    for a restart (a fault only a restart of the follower cleared). connect now returns once it is known."""
    handle = handle_for(lab, *FAST, "hardware.netft.bias_at_start=false")
    handle.connect()
    lab.netft.mute = True
    assert "no RDT record" in wait_until(handle.fault, 2.0, "the stale fault")
    records = handle.records
    lab.netft.mute = False
    wait_until(lambda: handle.records > records + 20, 3.0, "records again")
    assert handle.reset_fault() is None and handle.fault() is None
    handle.close()


@pytest.mark.network
def test_after_a_restart_of_a_box_that_held_a_bias_the_reset_is_refused_and_a_free_handle_moves_nothing(lab):
    """Found by review, the follower's whole chain in cooperative mode (the handle free throughout):
    the reset was taken after the restart, and the box's lost bias drove the tip 1.23 mm in 0.3 s."""
    from common.kinematics import SherModel
    from common.modes import Mode
    from follower.backends.hardware import HardwareBackend
    from follower.core import FollowerCore
    from follower.node import FollowerNode
    from follower.state_machine import State
    from sim.live import LiveSimBackend

    lab.netft.loop.call(lambda: setattr(lab.netft, "bias", lab.netft.raw()))  # biased by an earlier session
    time.sleep(0.05)
    cfg = load_config([*lab.overrides(), *FAST, "control.readings.handle_stale_ms=50"])
    model = SherModel()
    live = LiveSimBackend(cfg.sim, model, t_start=time.monotonic())
    netft = NetFtHandle(cfg.hardware.netft)
    backend = HardwareBackend(live, live, netft)
    pedal = [True]
    live.pedal = lambda: pedal[0]
    backend.connect()
    node = FollowerNode(FollowerCore(model, cfg, Mode.COOPERATIVE), backend, cfg.control.rate_hz)
    link = RecordingLink()
    node.attach(link)

    def run(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            node.cycle(time.monotonic())
            time.sleep(0.001)

    def tip():
        return np.array(node.last_measured.tip)

    def cycle_until(predicate, what, timeout_s=3.0):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            node.cycle(time.monotonic())
            assert time.monotonic() < deadline, what
            time.sleep(0.001)

    try:
        cycle_until(lambda: node.last_output is not None and node.last_output.handle is not None, "a wrench")
        pedal[0] = False
        run(0.05)
        pedal[0] = True
        run(0.05)
        assert node.core.state == State.FOLLOWING
        before = tip()
        run(0.3)
        still = np.linalg.norm(tip() - before)
        assert still < 5e-5, still  # before the reboot: the free handle moves nothing
        lab.netft.power_off()
        cycle_until(lambda: node.core.state == State.FAULT, "the fault")
        records = netft.records
        lab.netft.power_on()
        cycle_until(lambda: netft.records > records + 20, "records again")
        pedal[0] = False
        link.resets.append("operator checked the handle is free")
        cycle_until(lambda: node.last_reset_request is not None, "the reply")
        assert not node.last_reset_request["accepted"] and "restarted" in node.last_reset_request["reason"]
        pedal[0] = True
        run(0.05)
        before = tip()
        run(0.3)
        moved = np.linalg.norm(tip() - before)
        assert moved < 5e-5, f"the tip moved {1e3 * moved:.2f} mm in 0.3 s with no hand on the handle"
        # the operator re-biases (sher-teleop reset --rebias): refused with the pedal pressed (a hand on the
        # handle), taken in fault with it released, then a reset clears it
        pedal[0] = True
        link.resets.append("re-bias, the pedal held")
        link.rebias = True
        cycle_until(lambda: node.last_reset_request["n"] == 2, "the re-bias reply")
        assert node.last_reset_request["rebias"] is False and "pedal is pressed" in node.last_reset_request["reason"]
        pedal[0] = False
        link.resets.append("handle free, re-bias")
        link.rebias = True
        cycle_until(lambda: node.last_reset_request["n"] == 3, "the re-bias reply")
        assert node.last_reset_request["rebias"] is True and not node.last_reset_request["accepted"]
        cycle_until(lambda: netft.rebiases == 1, "the re-bias")
        link.resets.append("re-biased")
        cycle_until(lambda: node.last_reset_request["n"] == 4, "the reset reply")
        assert node.last_reset_request["accepted"], node.last_reset_request
        pedal[0] = True
        run(0.05)
        assert node.core.state == State.FOLLOWING
        before = tip()
        run(0.3)
        moved = np.linalg.norm(tip() - before)
        assert moved < 5e-5, f"after the re-bias the tip moved {1e3 * moved:.2f} mm in 0.3 s with no hand on it"
        # a re-bias outside fault is refused: someone may hold the handle
        link.resets.append("re-bias while following")
        link.rebias = True
        cycle_until(lambda: node.last_reset_request["n"] == 5, "the refusal")
        assert (
            node.last_reset_request["rebias"] is False
            and "only while the follower is in fault" in (node.last_reset_request["reason"])
        )
        assert netft.rebiases == 1 and node.core.state == State.FOLLOWING
    finally:
        backend.close()


def test_the_reset_payload_carries_a_rebias_and_refuses_anything_else():
    import msgpack

    from common.codec import decode_reset, decode_reset_request, encode_reset
    from common.errors import InvalidInput

    assert decode_reset_request(encode_reset("checked")) == ("checked", False)  # (a plain reset: unchanged)
    assert decode_reset_request(encode_reset("free", rebias=True)) == ("free", True)
    assert decode_reset(encode_reset("free", rebias=True)) == "free"
    for bad in ({"note": "x", "rebias": 1}, {"rebias": True, "mode": "x"}, {"note": 3}, {"note": "\x07"}):
        with pytest.raises(InvalidInput):
            decode_reset_request(msgpack.packb(bad))


def test_reset_rebias_asks_waits_for_the_new_bias_then_resets(monkeypatch, capsys):
    """``sher-teleop reset --rebias`` against a follower that answers as the node does (re-bias begun,
    done a few status queries later, then the plain reset taken)."""
    import argparse

    from common.codec import decode_reset_request
    from sher_teleop import tools

    class Follower:
        def __init__(self):
            self.request, self.rebiases, self.pending, self.puts = {"n": 0}, 0, None, []

        def put(self, key, payload):
            note, rebias = decode_reset_request(payload)
            self.puts.append((key, note, rebias))
            n = self.request["n"] + 1
            if rebias:
                self.request = {"n": n, "accepted": False, "reason": "re-biasing (keep the handle free)",
                                "rebias": True, "from": "operator cli"}  # fmt: skip
                self.pending = 3  # queries until the bias is done
            else:
                ok = self.pending is None
                self.request = {
                    "n": n,
                    "accepted": ok,
                    "reason": "fault cleared (x)" if ok else "re-biasing: 5 of 20",
                    "from": "operator cli",
                }  # (the command's sender without certificates)

        def status(self):
            if self.pending is not None:
                self.pending -= 1
                if self.pending == 0:
                    self.pending, self.rebiases = None, self.rebiases + 1
            devices = {"netft": {"rebiases": self.rebiases}}
            return {"last_reset_request": self.request, "state": "idle", "devices": devices}

    follower = Follower()

    class Session:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def put(self, key, payload):
            follower.put(key, payload)

    monkeypatch.setattr(tools, "session_for", lambda args: Session())
    monkeypatch.setattr(tools, "query_status", lambda session, keys, timeout: {"follower": follower.status()})
    args = argparse.Namespace(robot_id="sher", note="handle free", rebias=True, timeout=2.0)
    assert tools.run_reset(args) == 0
    assert [p[2] for p in follower.puts] == [True, False] and follower.rebiases == 1
    out = capsys.readouterr().out
    assert "re-biasing" in out and "re-biased" in out and "fault cleared" in out
    follower.__init__()
    follower.put = lambda key, payload: setattr(follower, "request", {  # a follower not in fault refuses it
        "n": 1, "accepted": False, "reason": "refused: a re-bias is taken only while the follower is in fault",
        "rebias": False, "from": "operator cli"})  # fmt: skip
    with pytest.raises(tools.CommandFailed, match="refused the re-bias: refused: a re-bias is taken only"):
        tools.run_reset(args)


@pytest.mark.network
def test_a_re_bias_taken_while_the_handle_moves_is_refused(lab):
    """Found by review: a hand on the handle during the re-bias became the bias, and a phantom force
    stayed once the hand let go. A hand that moves shows in the records' spread: refused."""
    handle = handle_for(lab, *FAST)
    handle.connect()
    base = lab.netft.raw()
    rng = np.random.default_rng(3)
    lab.netft.raw = lambda: base + np.concatenate([rng.normal(0, 0.2, 3), rng.normal(0, 0.002, 3)])  # a hand
    assert handle.rebias() is None
    wait_until(lambda: handle.status()["rebias_refused"], 3.0, "the refusal")
    assert "the handle was touched" in handle.status()["rebias_refused"] and handle.rebiases == 0
    lab.netft.raw = lambda: base  # the hand off: taken
    # (once the records sent with the hand on are in: under load a few were still on their way, and a
    # re-bias asked at once took them and was refused, as it should)
    clean = np.round((base - lab.netft.bias) * lab.netft.scale).astype(int)  # the box's counts, the hand off
    wait_until(lambda: np.array_equal(handle._newest[1], clean), 3.0, "a record with the hand off")
    assert handle.rebias() is None and handle.status()["rebias_refused"] is None
    wait_until(lambda: handle.rebiases == 1, 3.0, "the re-bias")
    handle.close()
