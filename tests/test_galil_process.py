"""A real follower process on the emulated Galil, frozen with SIGSTOP while the axes jog:
the emulated controller's own watchdog program stops them within its bound."""

from __future__ import annotations

import math
import os
import signal
import time

import pytest

from common.config import load_config
from sim.emulators.lab import SHARED_PC_BOUNDS, EmulatedLab
from tests.processes import Procs, free_port, wait_until


@pytest.mark.network
@pytest.mark.slow
def test_a_follower_frozen_mid_jog_is_stopped_by_the_controller(tmp_path):
    cfg = load_config()
    procs = Procs(tmp_path)
    with EmulatedLab(cfg, devices=("galil",)) as lab:
        galil = lab.galil
        # the emulated lab's widened reading bounds (it shares this PC), but the controller's watchdog as configured
        widened = [o for o in SHARED_PC_BOUNDS if not o.startswith("hardware.galil.watchdog_ms")]
        sets = [a for o in [*lab.overrides(), *widened] for a in ("--set", o)]
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        follower = procs.start(
            "follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation",
            "--robot", "galil", *sets, "--set", "hardware.galil.record_timeout_ms=500", name="follower",
        )  # fmt: skip
        try:
            procs.start(
                "leader", "--device", "sim", "--connect", endpoint, "--listen", "tcp/127.0.0.1:0", "--no-multicast",
                "--set", "sim.operator.task=line", "--set", "sim.operator.line_m=[0.02, 0.0, 0.0]",
                "--set", "sim.operator.line_speed_m_s=0.01", name="leader",
            )  # fmt: skip
            threshold = 0.5e-3 * galil.counts_per_si[0]  # 0.5 mm/s on a stage: clearly jogging

            def jogging():
                assert follower.poll() is None, procs.log(follower)
                return max(abs(v) for v in galil.axis_speeds().values()) > threshold

            wait_until(jogging, 60.0, "the follower to jog the axes", interval_s=0.0005)
            os.kill(follower.pid, signal.SIGSTOP)
            t_frozen = time.monotonic()
            seen_at_freeze = len(galil.commands_seen)
            speeds_at_freeze = galil.axis_speeds()
            wait_until(
                lambda: all(v == 0 for v in galil.axis_speeds().values()), 5.0, "the controller to stop the axes"
            )
            stopped_at, last_beat = galil.stopped_at, galil.hb_changed_at  # the emulator's own clock readings
            watchdog_s = cfg.hardware.galil.watchdog_ms * 1e-3
            # the program's bound from the last heartbeat the controller saw: its timeout, one 2 ms wait of its
            # loop, one tick, plus this machine's scheduling noise as the emulator loop saw it
            sample_s = galil.sample_s  # TIME's unit: the limit is whole samples, the loop's WT 2 ms rounds up
            limit_s = math.ceil(watchdog_s / sample_s) * sample_s
            bound = limit_s + (math.ceil(0.002 / sample_s) + 1) * sample_s + lab.loop.period_s + lab.loop.tick_gap_max
            print(
                f"stopped {1e3 * (stopped_at - last_beat):.1f} ms after the last heartbeat, "
                f"{1e3 * (stopped_at - t_frozen):.1f} ms after the freeze (bound {1e3 * bound:.1f} ms)"
            )
            assert max(abs(v) for v in speeds_at_freeze.values()) > threshold
            assert stopped_at > t_frozen  # (the last heartbeat may be read after the freeze: it was in flight)
            assert stopped_at - last_beat <= bound, (stopped_at - last_beat, bound, lab.loop.tick_gap_max)
            assert galil.axes["A"].za == -1  # the watchdog program aborted the motion
            late = galil.commands_seen[seen_at_freeze + 3 :]  # (a line may still have been in flight)
            assert not any(c.startswith(("ST", "AB", "MO")) for c in late)
            assert all(galil.axes[a].servo for a in "ABCEF")  # AB 1 keeps the servo: the axes hold position
        finally:
            if follower.poll() is None:
                os.kill(follower.pid, signal.SIGCONT)
            procs.cleanup()
