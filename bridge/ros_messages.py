"""The follower's samples as ROS 2 messages with CRTK names: one mapping for the rosbag2
recordings (``bridge.rosbag``) and the live ROS 2 view (``bridge.ros_view``).

``RowMessages`` takes rows of ``bridge.recording.COLUMNS`` (one per follower sample, with the
newest leader fields), so a bag, the live view and the CSV of the same samples hold the same
values, as ROS 2 messages under ``/<namespace>/`` (default: the robot id upper-cased, ``/SHER21``):

| topic | type | content (frame, unit) |
|---|---|---|
| ``measured_js`` | sensor_msgs/JointState | joint positions (m, m, m, rad, rad) |
| ``setpoint_js`` | sensor_msgs/JointState | the joint velocity command of the cycle (m/s, rad/s) |
| ``measured_cp`` | geometry_msgs/PoseStamped | tip pose in the robot's spatial frame {S} (m) |
| ``measured_cv`` | geometry_msgs/TwistStamped | tip twist in {S}, from consecutive measured poses (m/s, rad/s) |
| ``sclera/measured_cf`` | geometry_msgs/WrenchStamped | sclera force on the tool, x and y of the body frame {B} (N) |
| ``sclera/desired_cf`` | geometry_msgs/WrenchStamped | the adaptive controller's desired force f_d in {B} (N) |
| ``sclera/compliance`` | geometry_msgs/Vector3Stamped | its compliance estimates alpha_x, alpha_y (m/N) |
| ``tip/measured_cf`` | geometry_msgs/WrenchStamped | tip force along the tool axis (N) |
| ``handle/measured_cf`` | geometry_msgs/WrenchStamped | handle wrench in {B} (N, Nm) |
| ``operating_state`` | crtk_msgs/OperatingState | CRTK state (below) |
| ``servo_cr`` | geometry_msgs/TransformStamped | the leader's cumulative scaled increment of the epoch, in {S} |
| ``diagnostics`` | diagnostic_msgs/DiagnosticArray | latency, loss, loop health, mode, fault |

CRTK operating state from the follower's: ``idle`` -> ENABLED (not busy), ``following`` ->
ENABLED (busy), ``hold`` -> PAUSED, ``fault`` -> FAULT; ``is_homed`` is true (the stages'
reference is the controller's, SHER has no homing of its own in this system).

Stamps are the follower's clock (``t_s``) plus ``clock_offset_ns`` (the wall clock's offset
from the monotonic clock, so the messages show real dates). ``servo_cr`` comes when a new
leader sample appears (its ``seq``), ``diagnostics`` when a value changes and at least every
100 ms of follower time; ``measured_cv`` is the difference of this row's pose and the
previous row's (NaN on the first).

Messages are built and serialised with ``rosbags`` (pure Python, no ROS needed), which also
computes each type's RIHS01 hash.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bridge.recording import COLUMNS, JOINTS
from common.errors import SherTeleopError

# crtk_msgs/msg/OperatingState, from collaborative-robotics/crtk_msgs msg/OperatingState.msg
OPERATING_STATE_MSG = """\
std_msgs/Header header
string          state
bool            is_homed
bool            is_busy
"""
OPERATING_STATE = "crtk_msgs/msg/OperatingState"
CRTK_STATE = {"idle": ("ENABLED", False), "following": ("ENABLED", True), "hold": ("PAUSED", False)}
DIAGNOSTICS_PERIOD_NS = 100_000_000
JOINT_NAMES = tuple(f"q_{j}" for j, _ in JOINTS)  # as the CSV columns, without the unit

TOPICS = {
    "measured_js": "sensor_msgs/msg/JointState",
    "setpoint_js": "sensor_msgs/msg/JointState",
    "measured_cp": "geometry_msgs/msg/PoseStamped",
    "measured_cv": "geometry_msgs/msg/TwistStamped",
    "sclera/measured_cf": "geometry_msgs/msg/WrenchStamped",
    "sclera/desired_cf": "geometry_msgs/msg/WrenchStamped",
    "sclera/compliance": "geometry_msgs/msg/Vector3Stamped",
    "tip/measured_cf": "geometry_msgs/msg/WrenchStamped",
    "handle/measured_cf": "geometry_msgs/msg/WrenchStamped",
    "operating_state": OPERATING_STATE,
    "servo_cr": "geometry_msgs/msg/TransformStamped",
    "diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}

_col = {name: i for i, name in enumerate(COLUMNS)}
_STORE = None


def typestore():
    """ROS 2 Jazzy's message types plus crtk_msgs/OperatingState (built once per process)."""
    global _STORE
    if _STORE is None:
        store = get_typestore(Stores.ROS2_JAZZY)
        store.register(get_types_from_msg(OPERATING_STATE_MSG, OPERATING_STATE))
        _STORE = store
    return _STORE


def default_namespace(robot_id: str) -> str:
    return robot_id.upper().replace("-", "_")


def check_namespace(namespace: str) -> str:
    """``SHER21`` or ``/LAB/SHER`` -> the namespace without its outer slashes; SherTeleopError if ROS refuses it."""
    ns = namespace.strip("/")
    if not ns or not all(part.replace("_", "a").isalnum() and not part[0].isdigit() for part in ns.split("/")):
        raise SherTeleopError(
            f"ROS namespace {namespace!r} is not valid: letters, digits and '_', not starting with a digit."
        )
    return ns


def _num(cells, name: str) -> float:
    value = cells[_col[name]]
    return math.nan if value == "" or value is None else float(value)


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation matrix of a rotation vector (NaN matrix if it has a NaN)."""
    r = np.array([rx, ry, rz])
    return pin.exp3(r) if np.isfinite(r).all() else np.full((3, 3), math.nan)


def _quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    if not np.isfinite(R).all():
        return math.nan, math.nan, math.nan, math.nan
    x, y, z, w = pin.Quaternion(R).coeffs().tolist()
    return x, y, z, w


class RowMessages:
    """Rows -> (topic, stamp ns, message). Keeps what a stream of rows needs between rows (the
    previous pose for ``measured_cv``, the last leader sample and diagnostics sent): give it
    the rows of one follower in order."""

    def __init__(self, namespace: str = "SHER21", clock_offset_ns: int = 0, frame_prefix: str | None = None) -> None:
        self.namespace = check_namespace(namespace)
        self.offset_ns = int(clock_offset_ns)
        prefix = frame_prefix if frame_prefix is not None else self.namespace.lower()
        self.frame_spatial, self.frame_body = f"{prefix}_base", f"{prefix}_handle"
        self.store = typestore()
        self._T = self.store.types
        self._last_servo = None
        self._last_pose = None  # (t_ns, p, R)
        self._last_diag = None  # (t_ns, values)

    @staticmethod
    def topics() -> dict[str, str]:
        """Topic (under the namespace) -> ROS 2 type."""
        return dict(TOPICS)

    def serialize(self, msg) -> bytes:
        """CDR, little-endian, with the encapsulation header (what rosbag2 and rmw_zenoh carry)."""
        return self.store.serialize_cdr(msg, msg.__msgtype__)

    # ------------------------------------------------------------------ building
    def _header(self, t_ns: int, frame: str):
        T = self._T
        sec, nanosec = divmod(t_ns, 1_000_000_000)
        stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def _vector(self, x, y, z):
        return self._T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def _wrench(self, t_ns, frame, f, tau=(0.0, 0.0, 0.0)):
        T = self._T
        wrench = T["geometry_msgs/msg/Wrench"](force=self._vector(*f), torque=self._vector(*tau))
        return T["geometry_msgs/msg/WrenchStamped"](header=self._header(t_ns, frame), wrench=wrench)

    def messages(self, cells) -> list[tuple[str, int, object]]:
        """(topic, stamp ns, message) for one row."""
        T = self._T
        num = lambda name: _num(cells, name)  # noqa: E731
        t_ns = round(num("t_s") * 1e9) + self.offset_ns
        out = []
        q = [num(f"q_{j}_{u}") for j, u in JOINTS]
        q_dot = [num(f"qdot_{j}_{u}_s") for j, u in JOINTS]
        empty = np.zeros(0)
        JS = T["sensor_msgs/msg/JointState"]
        out.append(("measured_js", JS(header=self._header(t_ns, ""), name=list(JOINT_NAMES),
                                      position=np.array(q), velocity=empty, effort=empty)))  # fmt: skip
        out.append(("setpoint_js", JS(header=self._header(t_ns, ""), name=list(JOINT_NAMES),
                                      position=empty, velocity=np.array(q_dot), effort=empty)))  # fmt: skip
        p = (num("tip_x_m"), num("tip_y_m"), num("tip_z_m"))
        R = _rotation(num("rot_x_rad"), num("rot_y_rad"), num("rot_z_rad"))
        quat = _quaternion(R)
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
        )
        out.append(("measured_cp", T["geometry_msgs/msg/PoseStamped"](header=self._header(t_ns, self.frame_spatial),
                                                                      pose=pose)))  # fmt: skip
        v, w = (math.nan,) * 3, (math.nan,) * 3
        if self._last_pose is not None and t_ns > self._last_pose[0]:
            t0, p0, R0 = self._last_pose
            dt = (t_ns - t0) * 1e-9
            v = tuple((a - b) / dt for a, b in zip(p, p0))
            if np.isfinite(R).all() and np.isfinite(R0).all():
                w = tuple((pin.log3(R @ R0.T) / dt).tolist())  # spatial angular velocity
        self._last_pose = (t_ns, p, R)
        twist = T["geometry_msgs/msg/Twist"](linear=self._vector(*v), angular=self._vector(*w))
        out.append(("measured_cv", T["geometry_msgs/msg/TwistStamped"](header=self._header(t_ns, self.frame_spatial),
                                                                       twist=twist)))  # fmt: skip
        body = self.frame_body
        out.append(("sclera/measured_cf", self._wrench(t_ns, body, (num("fs_x_N"), num("fs_y_N"), 0.0))))
        out.append(("sclera/desired_cf", self._wrench(t_ns, body, (num("fdes_x_N"), num("fdes_y_N"), 0.0))))
        out.append(
            (
                "sclera/compliance",
                T["geometry_msgs/msg/Vector3Stamped"](
                    header=self._header(t_ns, body),
                    vector=self._vector(num("alpha_x_m_per_N"), num("alpha_y_m_per_N"), 0.0),
                ),
            )
        )
        out.append(("tip/measured_cf", self._wrench(t_ns, body, (0.0, 0.0, num("ftip_N")))))
        h = [num(f"handle_{c}_{u}") for c, u in (("fx", "N"), ("fy", "N"), ("fz", "N"), ("tx", "Nm"), ("ty", "Nm"),
                                                  ("tz", "Nm"))]  # fmt: skip
        out.append(("handle/measured_cf", self._wrench(t_ns, body, h[:3], h[3:])))
        state = cells[_col["state"]]
        crtk, busy = CRTK_STATE.get(state, ("FAULT", False))
        out.append(("operating_state", T[OPERATING_STATE](header=self._header(t_ns, ""), state=crtk, is_homed=True,
                                                           is_busy=busy)))  # fmt: skip
        servo_key = (cells[_col["leader_id"]], cells[_col["leader_epoch"]], cells[_col["leader_seq"]])
        if servo_key[2] != "" and servo_key != self._last_servo:
            self._last_servo = servo_key
            cq = _quaternion(_rotation(num("cr_x_rad"), num("cr_y_rad"), num("cr_z_rad")))
            transform = T["geometry_msgs/msg/Transform"](
                translation=self._vector(num("cp_x_m"), num("cp_y_m"), num("cp_z_m")),
                rotation=T["geometry_msgs/msg/Quaternion"](x=cq[0], y=cq[1], z=cq[2], w=cq[3]),
            )
            t_leader = num("leader_t_s")
            stamp = round(t_leader * 1e9) if math.isfinite(t_leader) else t_ns
            out.append(("servo_cr", T["geometry_msgs/msg/TransformStamped"](
                header=self._header(stamp, self.frame_spatial), child_frame_id=f"leader_{servo_key[0]}_epoch",
                transform=transform)))  # fmt: skip
        diag = self._diagnostics(cells, t_ns)
        if diag is not None:
            out.append(("diagnostics", diag))
        return [(topic, t_ns, msg) for topic, msg in out]

    def _diagnostics(self, cells, t_ns: int):
        names = ("rtt_p50_s", "one_way_p50_s", "servo_lost", "rejected", "cycle_time_s", "deadline_misses",
                 "mode", "state", "fault")  # fmt: skip
        values = tuple(str(cells[_col[n]]) for n in names)
        last = self._last_diag
        if last is not None and last[1] == values and t_ns - last[0] < DIAGNOSTICS_PERIOD_NS:
            return None
        self._last_diag = (t_ns, values)
        T = self._T
        level = b"\x02" if cells[_col["state"]] == "fault" else b"\x00"  # ERROR / OK
        status = T["diagnostic_msgs/msg/DiagnosticStatus"](
            level=level[0], name=f"{self.namespace}/follower", hardware_id=self.namespace,
            message=str(cells[_col["fault"]] or cells[_col["state"]]),
            values=[T["diagnostic_msgs/msg/KeyValue"](key=k, value=v) for k, v in zip(names, values)],
        )  # fmt: skip
        return T["diagnostic_msgs/msg/DiagnosticArray"](header=self._header(t_ns, ""), status=[status])
