"""Input devices: keyboard keys, the missing OpenHaptics SDK, the simulated Omni and surgeon."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest

from common.config import load_config
from common.modes import Mode
from leader.keyboard import KeyboardDevice
from leader.omni import DeviceError, OmniDevice
from study.rigs import NodeRig
from tests.processes import ROOT


def test_keyboard_moves_the_stylus_and_toggles_engage_and_clutch():
    keys = KeyboardDevice(step_m=1e-3, stream=io.StringIO("dd w c"))
    sample = keys.read(0.0)
    assert np.allclose(sample.p_device, [2e-3, 1e-3, 0.0])
    assert sample.engage is False  # space pressed twice: on, then off
    assert sample.clutch is True
    keys = KeyboardDevice(stream=io.StringIO(" +f"))
    sample = keys.read(0.0)
    assert sample.engage and np.allclose(sample.p_device, [0, 0, -2e-3])


def test_keyboard_without_a_terminal_says_so():
    result = subprocess.run(
        [sys.executable, "-c", "from leader.keyboard import KeyboardDevice; KeyboardDevice()"],
        cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True,
    )  # fmt: skip
    assert "needs an interactive terminal" in result.stderr


def test_omni_without_the_sdk_says_what_is_missing():
    pytest.importorskip("numpy")
    try:
        import pyOpenHaptics  # noqa: F401
    except (ImportError, OSError):
        pass
    else:
        pytest.skip("pyOpenHaptics and its SDK are installed here")
    with pytest.raises(DeviceError, match="pyOpenHaptics package and the OpenHaptics SDK"):
        OmniDevice()
    result = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "leader", "--device", "omni", "--no-multicast", "--no-realtime"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2 and "OpenHaptics SDK" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.slow
def test_the_simulated_surgeon_brings_the_tip_onto_the_vessel_and_follows_it():
    rig = NodeRig(load_config(), Mode.ADAPTIVE_TELEOPERATION)
    for _ in range(int(12.0 / rig.config.control.dt)):
        out = rig.step()
    operator = rig.operator
    target, _ = operator.target()
    assert out.state.value in ("following", "hold")
    assert operator.s > 1e-3 or operator.vessels_done > 0  # moved along the vessel
    assert np.linalg.norm(target - out.kin.p_spatial_tip) < 2e-3
    assert out.fbg.depth > 0.02  # deep in the eye, near the retina
    # the simulated Omni recorded every force it was asked to render, within its limits
    device = rig.leader.device
    assert device.rendered_count > 10000
    forces = np.array([f for _, f in device.rendered])
    assert np.linalg.norm(forces, axis=1).max() <= rig.leader.core.cfg.haptic_max_N + 1e-12
    assert np.linalg.norm(forces, axis=1).max() > 0.0


def test_tremor_has_the_configured_rms_in_its_band():
    from sim.omni import Tremor

    tremor = Tremor(182e-6, (8.0, 12.0), np.random.default_rng(3))
    t = np.arange(0, 20, 1e-3)
    x = np.array([tremor.at(ti) for ti in t])
    assert np.sqrt((x**2).sum(axis=1).mean()) == pytest.approx(182e-6, rel=0.1)
    spectrum = np.abs(np.fft.rfft(x[:, 0])) ** 2
    freqs = np.fft.rfftfreq(len(t), 1e-3)
    assert spectrum[(freqs >= 7.9) & (freqs <= 12.1)].sum() > 0.99 * spectrum.sum()


@pytest.mark.network
@pytest.mark.slow
def test_demo_runs_two_processes_and_prints_a_summary(tmp_path):
    rrd = tmp_path / "demo.rrd"
    result = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "demo", "--duration", "4", "--json", "--rrd", str(rrd)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    # 4 s at 1 kHz: a stream, not a rate test. The demo's watcher runs at the normal priority, after the
    # real-time nodes: with both cores oversubscribed it took 923, beside two CPU hogs 75-305
    assert summary["engaged"] and summary["samples"] > 50
    assert 0 < summary["rtt_p50_ms"] < 50 and summary["rtt_p99_ms"] >= summary["rtt_p50_ms"]
    assert summary["one_way_ms"] == pytest.approx(summary["rtt_p50_ms"] / 2)
    # express samples are dropped rather than queued under congestion: a few may be lost
    assert summary["servo_lost"] <= 0.01 * summary["servo_received"]
    assert summary["measured_lost"] <= 0.01 * summary["measured_received"]
    assert summary["max_fs_mN"] >= summary["mean_fs_mN"] > 0
    assert 0 <= summary["pct_time_above_120mN"] <= 100
    # the demo records with the monitor: the rerun file holds the forces and the moving robot
    from tests.test_monitor import read_rrd

    data = read_rrd(rrd)
    norm = [v[0] for v in data["/forces/sclera_mN/norm"]["Scalars:scalars"]]
    assert len(norm) > 100 and max(norm) == pytest.approx(summary["max_fs_mN"], rel=0.5)
    tips = data["/world/robot/tool_tip"]["Transform3D:translation"]
    assert len(tips) > 20 and len({tuple(t[0]) for t in tips}) > 1
