"""Wiring of the follower and leader processes: backends, cores, links, signals, cleanup."""

from __future__ import annotations

import logging
import os
import re
import socket
import time

from bridge.follower_link import ZenohFollowerLink
from bridge.leader_link import ZenohLeaderLink
from common.config import Config
from common.errors import SherTeleopError
from common.keys import Keys, check_id
from common.kinematics import SherModel
from common.modes import Mode
from follower.core import FollowerCore
from follower.node import FollowerNode
from leader.core import make_leader_core
from leader.node import LeaderNode
from sher_teleop.process import raise_loop_priority, session_for, setup_realtime, stop_on_signals

log = logging.getLogger("sher")


def default_leader_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_\-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


def make_follower_backend(args, config: Config, model: SherModel):
    """The follower's backend for ``--robot``, ``--fbg`` and ``--handle`` (all ``sim`` by default).
    Real devices are connected by its ``connect()``, which ``run_follower`` calls last."""
    robot, fbg, handle = getattr(args, "robot", "sim"), getattr(args, "fbg", "sim"), getattr(args, "handle", "sim")
    if robot == "sim":
        if (fbg, handle) != ("sim", "sim"):
            raise SherTeleopError(
                "a real FBG interrogator or handle sensor needs the real robot: add --robot galil (for the "
                "emulated lab, `sher-teleop emulate` prints the options)."
            )
        from sim.live import LiveSimBackend

        return LiveSimBackend(config.sim, model, t_start=time.monotonic())
    from follower.backends.galil import GalilRobot
    from follower.backends.hardware import HardwareBackend

    sensors = None
    if "sim" in (fbg, handle):
        from sim.kinematic import KinematicSensors

        sensors = KinematicSensors(config.sim, model)
    if fbg == "hyperion":
        from follower.backends.hyperion import HyperionFbg

        fbg_backend = HyperionFbg(config.hardware.hyperion)
    else:
        fbg_backend = sensors
    robot_backend = GalilRobot(config.hardware.galil, model.limits)
    if config.hardware.galil.pedal_input == 0:
        log.warning("no pedal on the robot (hardware.galil.pedal_input = 0): the cooperative modes will not engage")
    if handle == "netft":
        from follower.backends.netft import NetFtHandle

        handle_backend = NetFtHandle(config.hardware.netft)
    elif handle == "galil-analog":
        from follower.backends.galil_analog import GalilAnalogHandle

        handle_backend = GalilAnalogHandle(config.hardware.galil_analog, robot_backend)
    else:
        handle_backend = sensors
    return HardwareBackend(robot_backend, fbg_backend, handle_backend)


def run_follower(args, config: Config) -> int:
    """``sher-teleop follower``: the SHER side, on the simulated robot or the real devices."""
    keys = Keys(args.robot_id)
    model = SherModel()
    # the kernels (the core's, and the simulated world's) are compiled or loaded from numba's disk cache
    # here, before real-time priority
    t0 = time.monotonic()
    backend = make_follower_backend(args, config, model)  # not connected yet
    core = FollowerCore(model, config, Mode(args.mode), drive_timeout_s=backend.command_timeout_s)
    log.info("control kernels ready in %.1f s (compiled on the first start after an install, then loaded from "
             "numba's cache)", time.monotonic() - t0)  # fmt: skip
    setup_realtime(args.realtime)  # before any thread exists (the session's, the devices')
    node = FollowerNode(core, backend, config.control.rate_hz, keys.robot)
    session = None
    link = None
    try:
        session = session_for(args, protected=True)
        sec = config.security
        link = ZenohFollowerLink(
            session, keys, node.status, sec.max_senders, sec.mode_requests_per_cycle, sec.status_refresh_ms * 1e-3,
            sec.max_sample_rate_hz,
        )  # fmt: skip
        node.attach(link)
        log.info(
            "follower %s up: backend %s, mode %s, %.0f Hz, watchdog %.0f ms, zenoh id %s; Ctrl-C to stop",
            keys.robot, backend.name, core.mode, config.control.rate_hz, config.control.watchdog_ms, session.zid(),
        )  # fmt: skip
        raise_loop_priority(args.realtime)  # the devices' reader threads, started by connect(), inherit it
        connect = getattr(backend, "connect", None)
        if connect is not None:  # the devices last: the controller's watchdog wants a cycle soon after
            connect()
        with stop_on_signals() as stop:
            node.run(stop, args.duration)
        log.info("follower stopped after %d cycles (%d deadline misses)", node.cycles, node.misses)
    finally:
        if link is not None:
            link.close()
        backend.close()
        if session is not None:
            session.close()
    return 0


def make_device(kind: str, config: Config, node_holder: dict):
    if kind == "sim":
        from sim.omni import make_sim_omni

        return make_sim_omni(config, vision=lambda: node_holder["node"].follower(),
                             scale=lambda: node_holder["node"].core.scale, seed=config.sim.seed)  # fmt: skip
    if kind == "keyboard":
        from leader.keyboard import KeyboardDevice

        return KeyboardDevice()
    if kind == "omni":
        from leader.omni import OmniDevice

        return OmniDevice()
    raise SherTeleopError(f"unknown device {kind!r}; choose sim, keyboard, omni or crtk.")


def make_crtk_device(args, config: Config, session, leader_id: str):
    """``--device crtk``: a CRTK device of a ROS 2 system over rmw_zenoh, on the leader's session."""
    from bridge.rmw_zenoh import RosNode
    from leader.crtk import CrtkDevice
    from sher_teleop.tools import ros_domain

    if not args.ros_topic:
        raise SherTeleopError("--device crtk needs --ros-topic, the device's namespace (e.g. /MTMR).")
    node_name = "sher_teleop_leader_" + re.sub(r"[^A-Za-z0-9_]", "_", leader_id)
    node = RosNode(session, node_name, "/", ros_domain(args, config))
    try:
        r = config.ros
        return CrtkDevice(node, args.ros_topic, r.crtk_stale_ms / 1e3, r.operator_present_topic, r.clutch_topic)
    except Exception:
        node.close()
        raise


def run_leader(args, config: Config) -> int:
    """``sher-teleop leader``: the Omni side."""
    keys = Keys(args.robot_id)
    leader_id = check_id("leader id", args.leader_id or default_leader_id())
    t0 = time.monotonic()  # the kernels compiled, or loaded from numba's cache, before real-time priority
    core = make_leader_core(config.leader, leader_id, epoch_base=int(time.time() * 1000), security=config.security)
    log.info("leader kernels ready in %.1f s", time.monotonic() - t0)
    setup_realtime(args.realtime)
    holder: dict = {}
    crtk = args.device == "crtk"
    device = None if crtk else make_device(args.device, config, holder)  # crtk: on the session, below
    session = None
    link = None
    try:
        session = session_for(args, protected=True)
        if crtk:
            device = make_crtk_device(args, config, session, leader_id)
        node = LeaderNode(core, device, config.leader.rate_hz, keys.robot)
        holder["node"] = node
        link = ZenohLeaderLink(session, keys, leader_id, node.status, config.security.status_refresh_ms * 1e-3)
        node.attach(link)
        log.info(
            "leader %s up for robot %s: device %s, scale %g, zenoh id %s; Ctrl-C to stop",
            leader_id, keys.robot, device.name, core.scale, session.zid(),
        )  # fmt: skip
        raise_loop_priority(args.realtime)
        with stop_on_signals() as stop:
            node.run(stop, args.duration)
        log.info("leader stopped after %d cycles (%d deadline misses)", node.cycles, node.misses)
    finally:
        if link is None and device is not None:
            device.close()
        if link is not None:
            link.close()
        if session is not None:
            session.close()
    return 0
