"""Any CRTK device of a ROS 2 system as the leader's input device, over rmw_zenoh, no ROS installed.

A dVRK MTM, a sawSensablePhantom Omni or any device that speaks CRTK (collaborative-robotics):
``<prefix>/measured_cp`` (geometry_msgs/PoseStamped, m, in the device's base frame) and
``<prefix>/operating_state`` (crtk_msgs/OperatingState) come in; the operator-present and
clutch buttons are the dVRK console's foot pedal topics (sensor_msgs/Joy, ``buttons[0]`` 1 when
pressed, published on change: ``/footpedals/operatorpresent`` and ``/footpedals/clutch`` by
default, jhu-dvrk/sawIntuitiveResearchKit ros/dvrk_robot/src/dvrk_console.cpp); the haptic
force goes out as ``<prefix>/servo_cf`` (geometry_msgs/WrenchStamped, N, same frame as the pose).

``CrtkInput`` is the pure part: what the device last said, and whether it may engage. The
device disengages (``engage`` false, so the leader core stops transmitting and the follower
holds) when its pose is stale (no newer ``measured_cp`` for ``stale_s``), when its operating
state is not ENABLED, and when it sent a pose that was refused (not finite, not a unit
quaternion, beyond ``MAX_POSITION_M`` of its base, or stamped 0, which CRTK calls invalid).
After any of these, engaging again needs the operator-present button released and pressed
again: nothing resumes by itself. A refused pose is never used.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import Counter

import numpy as np
import pinocchio as pin

from bridge.rmw_zenoh import SENSOR_DATA, RosNode, check_name
from bridge.ros_messages import OPERATING_STATE, typestore
from common.readings import DeviceSample

MAX_POSITION_M = 1.0  # a haptic device's stylus stays within this of its base; more is a unit error (mm as m)
UNIT_QUATERNION_TOL = 1e-3
log = logging.getLogger("sher.leader")
SERVO_CF_KEEPALIVE_S = 0.1  # an unchanged force is sent again at least this often
POSE, STATE, JOY, WRENCH = (
    "geometry_msgs/msg/PoseStamped",
    OPERATING_STATE,
    "sensor_msgs/msg/Joy",
    "geometry_msgs/msg/WrenchStamped",
)


class CrtkInput:
    """The newest CRTK device readings and the rules that decide whether it may engage.

    Thread-safe: ``on_*`` are called from the transport's threads, ``sample`` from the leader loop.
    Times are the leader's monotonic clock (s).
    """

    def __init__(self, stale_s: float) -> None:
        if not stale_s > 0:
            raise ValueError(f"stale_s must be positive, got {stale_s}")
        self.stale_s = stale_s
        self._lock = threading.Lock()
        self.p_device = np.zeros(3)
        self.R_device = np.eye(3)
        self.frame = ""
        self.t_pose: float | None = None  # when the newest accepted pose arrived
        self.stamp_ns = 0  # its header stamp
        self.state: str | None = None
        self.operator_present = False
        self.clutch = False
        self.refused: Counter[str] = Counter()
        self.latched: str | None = None  # why engaging waits for the operator-present button to be released

    # ------------------------------------------------------------------ inputs
    def on_pose(self, t: float, stamp_ns: int, frame: str, position, quaternion_xyzw) -> str | None:
        """A ``measured_cp``; returns why it was refused, or None if it was taken."""
        p = np.asarray(position, dtype=float)
        q = np.asarray(quaternion_xyzw, dtype=float)
        reason = None
        with np.errstate(over="ignore", invalid="ignore"):
            q_norm, p_norm = float(np.linalg.norm(q)), float(np.linalg.norm(p))
        if p.shape != (3,) or q.shape != (4,) or not (np.isfinite(p).all() and np.isfinite(q).all()):
            reason = "not finite"
        elif abs(q_norm - 1.0) > UNIT_QUATERNION_TOL:
            reason = "not a unit quaternion"
        elif p_norm > MAX_POSITION_M:
            reason = f"position beyond {MAX_POSITION_M:g} m (not in m?)"
        elif stamp_ns == 0:
            reason = "stamp 0 (CRTK: invalid)"
        with self._lock:
            if reason is not None:
                self.refused[reason] += 1
                self.latched = f"refused a measured_cp: {reason}"
                return reason
            if stamp_ns <= self.stamp_ns:
                self.refused["not newer than the last"] += 1
                return "not newer than the last"
            x, y, z, w = (q / q_norm).tolist()
            self.R_device = pin.Quaternion(w, x, y, z).toRotationMatrix()
            self.p_device = p.copy()
            self.frame, self.t_pose, self.stamp_ns = frame, t, int(stamp_ns)
        return None

    def on_operating_state(self, state: str) -> None:
        with self._lock:
            self.state = state
            if state != "ENABLED":
                self.latched = f"operating_state {state}"

    def on_operator_present(self, pressed: bool) -> None:
        with self._lock:
            self.operator_present = bool(pressed)
            if not pressed:
                self.latched = None  # released: the next press may engage, if nothing is wrong then

    def on_clutch(self, pressed: bool) -> None:
        with self._lock:
            self.clutch = bool(pressed)

    # ------------------------------------------------------------------ the leader's view
    def fault(self, t: float) -> str | None:
        """Why the device may not engage at ``t``, apart from the latch (None: it may)."""
        if self.t_pose is None:
            return "no measured_cp received"
        if t - self.t_pose > self.stale_s:
            return f"measured_cp stale (none newer for {self.stale_s * 1e3:.0f} ms)"
        if self.state != "ENABLED":
            return f"operating_state {self.state or 'not received'}"
        return None

    def sample(self, t: float) -> DeviceSample:
        with self._lock:
            fault = self.fault(t)
            if fault is not None:
                self.latched = fault
            elif self.latched is not None and not self.operator_present:
                self.latched = None
            engage = self.operator_present and self.latched is None
            return DeviceSample(t=t, p_device=self.p_device.copy(), R_device=self.R_device.copy(), engage=engage,
                                clutch=self.clutch)  # fmt: skip

    def status(self, t: float) -> dict:
        with self._lock:
            return {
                "operating_state": self.state,
                "operator_present": self.operator_present,
                "clutch": self.clutch,
                "pose_age_ms": None if self.t_pose is None else (t - self.t_pose) * 1e3,
                "fault": self.fault(t),
                "waiting_for_release": self.latched,
                "refused": dict(self.refused),
            }


def wrench_stamped_cdr(stamp_ns: int, frame: str, force, torque=(0.0, 0.0, 0.0)) -> bytes:
    """geometry_msgs/WrenchStamped as CDR (little-endian, with its header), built without rosbags:
    the leader sends one per cycle."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    name = frame.encode() + b"\x00"
    body = struct.pack("<iII", sec, nanosec, len(name)) + name
    body += b"\x00" * (-len(body) % 8)  # float64 alignment, counted from the end of the encapsulation header
    return b"\x00\x01\x00\x00" + body + struct.pack("<6d", *force, *torque)


class CrtkDevice:
    """``InputDevice`` on a CRTK device reached through a ``RosNode`` (``prefix`` e.g. ``/MTMR``)."""

    name = "crtk"

    def __init__(self, node: RosNode, prefix: str, stale_s: float, operator_present_topic: str,
                 clutch_topic: str, clock=time.monotonic) -> None:  # fmt: skip
        self.prefix = check_name("topic prefix", prefix.rstrip("/") or "/")
        self.node = node
        self.clock = clock
        self.input = CrtkInput(stale_s)
        store = self.store = typestore()
        self.undecodable: Counter[str] = Counter()

        def sub(topic, ros_type, handler):
            node.subscription(topic, ros_type, store.hash_rihs01(ros_type), self._decoded(ros_type, handler))

        sub(f"{self.prefix}/measured_cp", POSE, self._on_pose)
        sub(f"{self.prefix}/operating_state", STATE, lambda m: self.input.on_operating_state(str(m.state)))
        sub(check_name("topic", operator_present_topic), JOY, lambda m: self.input.on_operator_present(_pressed(m)))
        sub(check_name("topic", clutch_topic), JOY, lambda m: self.input.on_clutch(_pressed(m)))
        self.servo_cf = node.publisher(f"{self.prefix}/servo_cf", WRENCH, store.hash_rihs01(WRENCH), SENSOR_DATA)
        self._last_force: tuple | None = None
        self._t_force = -math.inf
        self._logged: str | None = None

    def _decoded(self, ros_type: str, handler):
        def on_sample(payload: bytes, seq: int, stamp: int) -> None:
            try:
                msg = self.store.deserialize_cdr(payload, ros_type)
            except Exception:  # rosbags raises assorted errors on a short or malformed buffer
                self.undecodable[ros_type] += 1
                return
            handler(msg)

        return on_sample

    def _on_pose(self, msg) -> None:
        p, o, st = msg.pose.position, msg.pose.orientation, msg.header.stamp
        stamp_ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
        self.input.on_pose(self.clock(), stamp_ns, msg.header.frame_id, (p.x, p.y, p.z), (o.x, o.y, o.z, o.w))

    def read(self, t: float) -> DeviceSample:
        sample = self.input.sample(t)
        latched = self.input.latched
        if latched != self._logged:
            self._logged = latched
            if latched is not None:
                log.warning("CRTK device %s: %s; release and press operator-present to engage", self.prefix, latched)
        return sample

    def render_force(self, force_device: np.ndarray) -> None:
        """``servo_cf`` with this force (N, in the frame of ``measured_cp``); a force that did not
        change is sent again only every ``SERVO_CF_KEEPALIVE_S``."""
        force = tuple(float(x) for x in force_device)
        now = self.clock()
        if force == self._last_force and now - self._t_force < SERVO_CF_KEEPALIVE_S:
            return
        self._last_force, self._t_force = force, now
        self.servo_cf.publish(wrench_stamped_cdr(time.time_ns(), "", force))

    def status(self) -> dict:
        return {"prefix": self.prefix, **self.input.status(self.clock()), "undecodable": dict(self.undecodable)}

    def close(self) -> None:
        try:
            self._last_force = None
            self.render_force(np.zeros(3))
        finally:
            self.node.close()


def _pressed(joy) -> bool:
    buttons = joy.buttons
    return len(buttons) > 0 and int(buttons[0]) == 1
