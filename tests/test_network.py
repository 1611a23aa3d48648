"""Leader and follower as real processes over Zenoh on loopback (free ports, multicast off)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from tests.processes import ROOT, Procs, Watcher, free_port, status, wait_until, zenoh_config

pytestmark = pytest.mark.network

LINE = ["--set", "sim.operator.task=line", "--set", "sim.operator.tremor_rms_m=0"]


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.cleanup()


@pytest.fixture
def net(procs):
    """A follower listening on a free loopback port, and a watching session connected to it."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"

    def follower(*extra):
        return procs.start("follower", "--listen", endpoint, "--no-multicast", *extra, name="follower")

    def leader(leader_id, *extra):
        return procs.start(
            "leader", "--device", "sim", "--leader-id", leader_id, "--listen", "tcp/127.0.0.1:0",
            "--connect", endpoint, "--no-multicast", *extra, name=leader_id,
        )  # fmt: skip

    def tool(*args, timeout=30):
        return subprocess.run(
            [sys.executable, "-m", "sher_teleop", *args, "--connect", endpoint, "--no-multicast"],
            cwd=ROOT, capture_output=True, text=True, timeout=timeout,
        )  # fmt: skip

    session = zenoh.open(zenoh_config(connect=[endpoint]))
    try:
        yield {"endpoint": endpoint, "follower": follower, "leader": leader, "tool": tool, "session": session,
               "watch": Watcher(session)}  # fmt: skip
    finally:
        session.close()


def tip(m: dict) -> np.ndarray:
    return np.array(m["tip"])


def following(watch: Watcher) -> bool:
    m = watch.last()
    return m is not None and m["state"] == "following"


def start_tip() -> np.ndarray:
    """Where the simulated follower's tip starts (the default configuration)."""
    from common.config import load_config
    from common.kinematics import TIP_FRAME, SherModel
    from common.phantom import place_eye

    model = SherModel()
    config = load_config()
    _, q_start = place_eye(model, config.sim.eye, config.sim.start)
    return model.forward(q_start, TIP_FRAME)[:3, 3]


def stylus_beyond(watch: Watcher, distance_m: float) -> bool:
    """The newest leader/measured has the stylus more than ``distance_m`` from where it began
    (False before any leader/measured arrived: it is on another key than measured)."""
    m = watch.last("leader")
    return m is not None and np.linalg.norm(m["p_device"]) > distance_m


def settled(watch: Watcher, seconds: float = 0.3, tol_m: float = 2e-6) -> dict | None:
    """The newest sample if the tip has not moved more than ``tol_m`` over ``seconds``."""
    recent = watch.since(time.monotonic() - seconds)
    if len(recent) < 50:
        return None
    tips = np.array([m["tip"] for m in recent])
    return recent[-1] if np.ptp(tips, axis=0).max() < tol_m else None


def test_operator_motion_arrives_at_the_tip_scaled(net):
    net["follower"]("--mode", "teleoperation")
    net["leader"]("L1", "--scale", "0.2", *LINE)
    watch = net["watch"]
    wait_until(lambda: following(watch), 30, "the follower to follow the leader")
    # The robot is still until the operator engages, at the simulated start pose. (Not the first
    # sample the watcher got: on a loaded machine its session may connect after motion began.)
    first = {"tip": start_tip()}
    wait_until(lambda: stylus_beyond(watch, 0.0099), 20, "the stylus to finish the line")
    final = wait_until(lambda: settled(watch), 30, "the tip to settle after the line")
    device_moved = np.array(watch.last("leader")["p_device"])
    tip_moved = tip(final) - tip(first)
    expected = 0.2 * device_moved  # identity registration
    assert np.linalg.norm(device_moved) == pytest.approx(0.010, abs=1e-4)
    assert np.linalg.norm(tip_moved - expected) <= 0.05 * np.linalg.norm(expected)


def test_scale_changed_live_takes_effect_without_a_jump(net):
    net["follower"]("--mode", "teleoperation")
    # 0.8 mm/s of stylus, the `scale` tool started once the stylus is under way: 12 s of line left for it
    # to start (a Python process: seconds to start on a loaded machine, where at 1 mm/s with 8 s left
    # it once came after the line's end)
    net["leader"]("L1", "--scale", "0.2", *LINE, "--set", "sim.operator.line_speed_m_s=0.0008")
    watch = net["watch"]
    wait_until(lambda: following(watch), 30, "the follower to follow the leader")
    wait_until(lambda: stylus_beyond(watch, 0.0003), 10, "the stylus under way")
    result = net["tool"]("scale", "0.1")
    assert result.returncode == 0, result.stderr
    assert "scale 0.1 in effect (leader L1)" in result.stdout
    wait_until(lambda: stylus_beyond(watch, 0.0099), 40, "the stylus to finish the line")
    final = wait_until(lambda: settled(watch), 30, "the tip to settle")
    samples = [m for m in watch.since(0.0) if m["state"] == "following"]
    tips = np.array([m["tip"] for m in samples])
    # no jump: cycle by cycle, the tip moves no more than the tip speed limit (5 mm/s) allows,
    # give or take the encoders' 0.25 um resolution
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    dt = np.diff([m["t"] for m in samples]) * 1e-9
    assert (steps <= 0.005 * dt + 1e-6).all(), (steps - 0.005 * dt).max()
    # the motion before the change was scaled by 0.2, the rest by 0.1
    at_change = next(m for m in watch.since(0.0, "leader") if m["scale"] == pytest.approx(0.1))
    before = np.linalg.norm(at_change["p_device"])
    expected = 0.2 * before + 0.1 * (0.010 - before)
    assert 0.0003 < before < 0.0099, "the scale must change in mid-motion"
    assert np.linalg.norm(tip(final) - start_tip()) == pytest.approx(expected, rel=0.05, abs=2e-5)


def test_scale_out_of_range_or_without_leader_exits_1(net):
    result = net["tool"]("scale", "2.0")
    assert result.returncode == 1 and "outside [0.01, 1]" in result.stderr
    result = net["tool"]("scale", "0.5", "--timeout", "0.5")
    assert result.returncode == 1 and "no leader" in result.stderr


def test_status_json_holds_mode_state_scale_latency_and_rejections(net):
    net["follower"]("--mode", "adaptive-teleoperation")
    net["leader"]("L1", *LINE)
    wait_until(lambda: following(net["watch"]), 30, "following")
    wait_until(lambda: (status(net["session"])["follower"] or {}).get("latency", {}).get("rtt_p50_ms"), 10, "latency")
    result = net["tool"]("status", "--json")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    f, leaders = doc["follower"], doc["leaders"]
    # following, or in hold for a moment if a scheduling stall of this 2-core machine tripped
    # the watchdog (the simulated surgeon then re-engages)
    assert f["mode"] == "adaptive-teleoperation" and f["state"] in ("following", "hold")
    assert f["scale"] == pytest.approx(0.2) and f["leader"] in ("L1", None)
    assert 0 < f["latency"]["rtt_p50_ms"] < 100 and "loss_pct" in f["latency"]
    assert isinstance(f["rejected"], dict) and "counts" in f["wire_rejected"]
    (leader,) = leaders
    assert leader["scale"] == pytest.approx(0.2) and leader["leader"] == "L1"
    assert 0 < leader["latency"]["rtt_p50_ms"] < 100
    assert leader["latency"]["one_way_p50_ms"] == pytest.approx(leader["latency"]["rtt_p50_ms"] / 2)


def test_mode_change_is_refused_while_engaged_and_taken_when_not(net):
    net["follower"]("--mode", "teleoperation")
    watch = net["watch"]
    wait_until(lambda: watch.last() is not None, 30, "the follower")
    result = net["tool"]("mode", "adaptive-teleoperation")
    assert result.returncode == 0, result.stderr
    assert watch.last()["mode"] == "adaptive-teleoperation"
    net["leader"]("L1", *LINE)
    wait_until(lambda: following(watch), 30, "following")
    result = net["tool"]("mode", "cooperative")
    assert result.returncode == 1 and "release" in result.stderr


def test_a_second_leader_is_refused_while_the_first_is_engaged(net):
    # Three nodes on one 2-core host, so the leaders run at 250 Hz: at 1 kHz the three real-time
    # loops take about 1.9 of the 2 cores, and Linux then stops a core's real-time threads for up
    # to 50 ms a second whenever another task waits, which the watchdog rightly answers with hold
    # (docs/performance.md, "A full machine"). The follower keeps its 1 kHz.
    rate = ("--set", "leader.rate_hz=250")
    net["follower"]("--mode", "teleoperation")
    net["leader"]("first", *LINE, *rate)
    watch = net["watch"]
    wait_until(lambda: following(watch) and watch.last()["leader"] == "first", 30, "the first leader engaged")
    net["leader"]("second", *LINE, *rate, "--set", "sim.operator.line_m=[0, 0.01, 0]")

    def refused():
        s = status(net["session"])
        second = [d for d in s["leaders"] if d["leader"] == "second"]
        return s if second and second[0]["refused"] else None

    s = wait_until(refused, 30, "the second leader to be refused")
    watchdog = s["follower"]["watchdog"]
    # a trip would free the follower for whichever leader engages next: then nothing here is tested
    assert watchdog["trips"] == 0, f"the host stopped the nodes ({watchdog}): see the comment above"
    second = next(d for d in s["leaders"] if d["leader"] == "second")
    assert "'first' holds the engagement" in second["refused"]
    assert s["follower"]["leader"] == "first"
    assert s["follower"]["rejected"].get("foreign_leader", 0) > 0
    time.sleep(2.0)  # "second" goes on pushing its engaged stream: it must not take over later either
    later = status(net["session"])
    f = later["follower"]
    assert f is not None and f["leader"] == "first" and f["watchdog"]["trips"] == 0, f
    assert f["rejected"]["foreign_leader"] > s["follower"]["rejected"]["foreign_leader"]  # still trying
    second = next(d for d in later["leaders"] if d["leader"] == "second")
    assert second["engaged"] and "'first' holds the engagement" in second["refused"]
    history = watch.since(0)
    engaged_at = next(i for i, m in enumerate(history) if m["state"] == "following")
    # from the first engage on, following "first" on every sample: no hold that "first" then won back
    assert all(m["state"] == "following" and m["leader"] == "first" for m in history[engaged_at:])
    assert abs(watch.last()["tip"][1] - history[0]["tip"][1]) < 1e-4  # no y motion from "second"


def test_sigterm_stops_both_nodes_cleanly_and_withdraws_their_tokens(net, procs):
    f = net["follower"]("--mode", "teleoperation")
    leader = net["leader"]("L1", *LINE)
    watch = net["watch"]
    wait_until(lambda: following(watch), 30, "following")
    alive = set()
    lock_sub = (
        net["session"]
        .liveliness()
        .declare_subscriber(
            "sher/sher21/alive/**",
            lambda s: alive.add(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else alive.discard(str(s.key_expr)),
            history=True,
        )
    )
    wait_until(lambda: {"sher/sher21/alive/follower", "sher/sher21/alive/leader/L1"} <= alive, 10, "tokens")
    assert procs.stop(leader) == 0
    wait_until(lambda: watch.last()["state"] == "hold", 5, "the follower to hold when the leader stops")
    wait_until(lambda: "sher/sher21/alive/leader/L1" not in alive, 5, "the leader's token withdrawn")
    assert procs.stop(f, signal.SIGINT) == 0
    wait_until(lambda: "sher/sher21/alive/follower" not in alive, 5, "the follower's token withdrawn")
    lock_sub.undeclare()
    assert "follower stopped after" in procs.log(f)


def test_through_a_router_when_the_two_sides_cannot_reach_each_other(procs, tmp_path):
    router = f"tcp/127.0.0.1:{free_port()}"
    procs.start("router", "--listen", router, "--no-multicast", name="router")
    client = ("--client", "--connect", router, "--no-multicast")
    with zenoh.open(zenoh_config(connect=[router])) as session:
        watch = Watcher(session)
        procs.start("follower", *client, "--mode", "teleoperation", name="follower")
        procs.start("leader", "--device", "sim", "--leader-id", "far", *client, *LINE, name="leader")
        wait_until(lambda: following(watch) and watch.last()["leader"] == "far", 30, "following through the router")
        s = status(session)
        assert s["follower"]["leader"] == "far" and s["leaders"][0]["follower_state"] == "following"
