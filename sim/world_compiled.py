"""The simulated world's time step, compiled: the drives, the eye's contact and the two sensors.

``CompiledWorld`` is ``sim.world.SimWorld`` (kept as the reference the tests compare it with)
with its per-step work in a few numba kernels on arrays allocated once:

- ``robot_step``: the joints' velocity loop and hard stops (``SimRobot.advance``);
- ``world_truth``: the true kinematics (the calibrated chain's product of exponentials,
  ``common.poe_kernel``), the eye's rotation, the shaft's offset rates, the sclera, trocar
  and retina forces (``sim.eye.tool_contact``) and the tissue's wrench on the tool
  (``sim.sensors.tissue_wrench_body``), once per time step, when first asked;
- ``fbg_measure`` and ``handle_measure``: the two sensors' latency, drift and noise.

The noise is the reference's: the same seeded generator, drawn in blocks and consumed in the
same order (a block of N normals is the N the reference would have drawn one call at a
time), so a compiled world and a reference one given the same commands read the same to
1e-12 (tests/test_world_compiled.py). Faults, the hand and the readings' objects stay in
Python: they are cheap or rare. ``truth()`` builds its ``Kinematics`` and ``Contact`` only
when someone asks (the study's metrics, a scenario, the hand).
"""

from __future__ import annotations

import math

import numpy as np

from common.config import SimConfig
from common.kernel_cache import njit
from common.kinematics import N_JOINTS, Kinematics, SherModel
from common.poe_kernel import packed_kinematics, poe_constants
from common.readings import FbgReading, JointReading, WrenchReading
from common.so3_kernel import exp3
from sim.eye import Contact
from sim.robot import SimRobot
from sim.world import HandInput, SimWorld

# world_truth's output, one array: the kinematics, then the contact, then the tissue's wrench
R_, P_BODY, P_TIP, J_, J_TIP = slice(0, 9), slice(9, 12), slice(12, 15), slice(15, 45), slice(45, 60)
FS, SCLERA, FTIP, DEPTH, F_AXIAL, WRENCH, TROCAR = (slice(60, 63), slice(63, 66), slice(66, 69), 69, slice(70, 73),
                                                   slice(73, 79), slice(79, 82))  # fmt: skip
TRUTH_SIZE = 82
# eye: geometry, motion, tissue
CENTER, TROCAR_REST, RADIUS, RETINA, AMPLITUDE, FREQ, PHASE, SIN0 = (slice(0, 3), slice(3, 6), 6, 7, 8, slice(9, 15),
                                                                     slice(15, 21), slice(21, 27))  # fmt: skip
K_SCLERA, K_RETINA, DAMPING, FRICTION, FRICTION_SPEED = 27, 28, 29, 30, 31
EYE_SIZE = 32
# rates: has a previous step, its t, offset and depth, and the rates of offset and depth
HAS_PREVIOUS, T_PREVIOUS, OFFSET_PREVIOUS, DEPTH_PREVIOUS, OFFSET_RATE, DEPTH_RATE = (0, 1, slice(2, 5), 5, slice(6, 9),
                                                                                     9)  # fmt: skip
# fbg: parameters, then the bias's state
LATENCY, DRIFT, DRIFT_TAU, FORCE_NOISE, TIP_NOISE, DEPTH_NOISE, HAS_T_BIAS, T_BIAS, BIAS = (0, 1, 2, 3, 4, 5, 6, 7,
                                                                                            slice(8, 10))  # fmt: skip
NORMALS = 4096  # the block of noise drawn at once; a sensor reading takes at most 6


@njit(cache=True, nogil=True)
def robot_step(state, timed_out, dt, tau, accel, stop_lower, stop_upper, q_new, v_new):
    """``SimRobot.advance`` on ``state`` = (q, v, command) rows: q_new, v_new; returns the hard stops hit."""
    q, v, command = state[0], state[1], state[2]
    blend = 1.0 - math.exp(-dt / tau)
    hits = 0
    for i in range(q.shape[0]):
        target = 0.0 if timed_out else command[i]
        dv = min(max(blend * (target - v[i]), -accel[i] * dt), accel[i] * dt)
        v_new[i] = v[i] + dv
        q_new[i] = q[i] + 0.5 * (v[i] + v_new[i]) * dt
        if q_new[i] < stop_lower[i] or q_new[i] > stop_upper[i]:
            hits += 1
            q_new[i] = min(max(q_new[i], stop_lower[i]), stop_upper[i])
            v_new[i] = 0.0
    return hits


@njit(cache=True, nogil=True)
def quantize(q, resolution, out):
    """Encoder counts: q rounded (half to even, as numpy) to the resolution."""
    for i in range(q.shape[0]):
        out[i] = np.rint(q[i] / resolution[i]) * resolution[i]


@njit(cache=True, nogil=True)
def clip_command(q_dot, limit, out):
    """``SimRobot.command_joint_velocity``'s clip; all zero if any is not finite."""
    finite = True
    for i in range(q_dot.shape[0]):
        out[i] = min(max(q_dot[i], -limit[i]), limit[i])
        finite = finite and math.isfinite(out[i])
    if not finite:
        out[:] = 0.0


@njit(cache=True, nogil=True)
def world_truth(constants, eye, rates, q, t, out, work):
    """The true state now into ``out`` (layout above); updates the offset ``rates``."""
    R = out[R_].reshape((3, 3))
    packed_kinematics(constants, q, R, out[P_BODY], out[P_TIP], out[J_].reshape((6, 5)),
                      out[J_TIP].reshape((3, 5)), work)  # fmt: skip
    center, trocar = eye[CENTER], out[TROCAR]
    trocar[:] = eye[TROCAR_REST]
    amplitude = eye[AMPLITUDE]
    if amplitude != 0.0:  # EyeMotion.moved: the trocar turned about the centre
        rv = np.zeros(3)
        if math.isfinite(t):
            freq, phase, sin0 = eye[FREQ], eye[PHASE], eye[SIN0]
            for k in range(3):
                s0 = math.sin(freq[2 * k] * t + phase[2 * k]) - sin0[2 * k]
                s1 = math.sin(freq[2 * k + 1] * t + phase[2 * k + 1]) - sin0[2 * k + 1]
                rv[k] = amplitude * (s0 + s1) / 4.0
        Re = np.empty((3, 3))
        exp3(rv, Re)
        d = eye[TROCAR_REST] - center
        for k in range(3):
            trocar[k] = center[k] + (Re[k, 0] * d[0] + Re[k, 1] * d[1] + Re[k, 2] * d[2])
    p_tip, p_body = out[P_TIP], out[P_BODY]
    axis = np.empty(3)
    for k in range(3):
        axis[k] = R[k, 2]
    depth = (trocar[0] - p_tip[0]) * axis[0] + (trocar[1] - p_tip[1]) * axis[1] + (trocar[2] - p_tip[2]) * axis[2]
    # the offset's rates (SimWorld._offset_rates), over the last step
    offset = np.empty(3)
    for k in range(3):
        offset[k] = p_tip[k] + depth * axis[k] - trocar[k]
    offset_rate, offset_previous = rates[OFFSET_RATE], rates[OFFSET_PREVIOUS]
    if rates[HAS_PREVIOUS] != 0.0 and t > rates[T_PREVIOUS]:
        h = t - rates[T_PREVIOUS]
        for k in range(3):
            offset_rate[k] = (offset[k] - offset_previous[k]) / h
        rates[DEPTH_RATE] = (depth - rates[DEPTH_PREVIOUS]) / h
    rates[HAS_PREVIOUS], rates[T_PREVIOUS], rates[DEPTH_PREVIOUS] = 1.0, t, depth
    offset_previous[:] = offset
    # the contact (sim.eye.tool_contact)
    fs, sclera, ftip, f_axial = out[FS], out[SCLERA], out[FTIP], out[F_AXIAL]
    for k in range(3):
        sclera[k] = p_tip[k] + depth * axis[k]
    fs[:] = 0.0
    f_axial[:] = 0.0
    ftip[:] = 0.0
    if depth > 0.0:
        for k in range(3):
            fs[k] = eye[K_SCLERA] * (sclera[k] - trocar[k])
        if eye[DAMPING] > 0.0:
            along = offset_rate[0] * axis[0] + offset_rate[1] * axis[1] + offset_rate[2] * axis[2]
            for k in range(3):
                fs[k] = fs[k] + eye[DAMPING] * (offset_rate[k] - axis[k] * along)
        if eye[FRICTION] > 0.0 and rates[DEPTH_RATE] != 0.0:
            drag = -eye[FRICTION] * math.tanh(rates[DEPTH_RATE] / eye[FRICTION_SPEED])
            for k in range(3):
                f_axial[k] = drag * axis[k]
    radial = p_tip - center
    r = math.sqrt(radial[0] * radial[0] + radial[1] * radial[1] + radial[2] * radial[2])
    penetration = r - eye[RETINA]
    if depth > 0.0 and penetration > 0.0:
        for k in range(3):
            ftip[k] = eye[K_RETINA] * penetration * radial[k] / r
    out[DEPTH] = depth
    # the tissue's wrench on the tool at and in {B} (sim.sensors.tissue_wrench_body)
    force, torque = np.empty(3), np.empty(3)
    a = -(fs + f_axial)
    b = -ftip
    s = sclera - p_body
    u = p_tip - p_body
    for k in range(3):
        force[k] = a[k] + b[k]
    torque[0] = (s[1] * a[2] - s[2] * a[1]) + (u[1] * b[2] - u[2] * b[1])
    torque[1] = (s[2] * a[0] - s[0] * a[2]) + (u[2] * b[0] - u[0] * b[2])
    torque[2] = (s[0] * a[1] - s[1] * a[0]) + (u[0] * b[1] - u[1] * b[0])
    wrench = out[WRENCH]
    for k in range(3):
        wrench[k] = R[0, k] * force[0] + R[1, k] * force[1] + R[2, k] * force[2]
        wrench[3 + k] = R[0, k] * torque[0] + R[1, k] * torque[1] + R[2, k] * torque[2]


@njit(cache=True, nogil=True)
def fbg_measure(truth, fbg, queue, ends, normals, taken, t, reading):
    """``FbgTool.measure`` at ``t``: (t_taken, fs x, fs y, |f_tip|, depth) into ``reading``.

    ``queue`` holds the readings taken (t, fs x, fs y, |f_tip|, depth) from row ends[0] to
    ends[1]; returns False when it is full (the caller grows it and calls again)."""
    head, tail = ends[0], ends[1]
    if tail == queue.shape[0]:  # compact
        n = tail - head
        if n == queue.shape[0]:
            return False
        queue[:n] = queue[head:tail].copy()
        head, tail = 0, n
    R = truth[R_].reshape((3, 3))
    fs = truth[FS]
    row = queue[tail]
    row[0] = t
    row[1] = R[0, 0] * fs[0] + R[1, 0] * fs[1] + R[2, 0] * fs[2]
    row[2] = R[0, 1] * fs[0] + R[1, 1] * fs[1] + R[2, 1] * fs[2]
    ft = truth[FTIP]
    row[3] = math.sqrt(ft[0] * ft[0] + ft[1] * ft[1] + ft[2] * ft[2])
    row[4] = truth[DEPTH]
    tail += 1
    while tail - head > 1 and queue[head + 1, 0] <= t - fbg[LATENCY] + 1e-12:
        head += 1
    ends[0], ends[1] = head, tail
    oldest = queue[head]
    t_taken = oldest[0]
    bias = fbg[BIAS]
    # the bias's drift to t_taken (FbgTool._drift: Ornstein-Uhlenbeck, exact steps)
    if fbg[HAS_T_BIAS] == 0.0 or fbg[DRIFT] == 0.0:
        fbg[HAS_T_BIAS], fbg[T_BIAS] = 1.0, t_taken
    elif t_taken - fbg[T_BIAS] > 0.0:
        dt = t_taken - fbg[T_BIAS]
        fbg[T_BIAS] = t_taken
        keep = math.exp(-dt / fbg[DRIFT_TAU])
        spread = fbg[DRIFT] * math.sqrt(1.0 - keep * keep)
        i = taken[0]
        bias[0] = bias[0] * keep + spread * normals[i]
        bias[1] = bias[1] * keep + spread * normals[i + 1]
        taken[0] = i + 2
    i = taken[0]
    reading[0] = t_taken
    reading[1] = oldest[1] + bias[0] + fbg[FORCE_NOISE] * normals[i]
    reading[2] = oldest[2] + bias[1] + fbg[FORCE_NOISE] * normals[i + 1]
    reading[3] = oldest[3] + fbg[TIP_NOISE] * normals[i + 2]
    reading[4] = oldest[4] + fbg[DEPTH_NOISE] * normals[i + 3]
    taken[0] = i + 4
    return True


@njit(cache=True, nogil=True)
def handle_measure(truth, hand, noise, normals, taken, out):
    """``HandleSensor.measure``: the tissue's wrench plus the hand's, plus noise (N, then N m)."""
    wrench = truth[WRENCH]
    i = taken[0]
    for k in range(6):
        out[k] = wrench[k] + hand[k] + noise[0 if k < 3 else 1] * normals[i + k]
    taken[0] = i + 6


class CompiledRobot(SimRobot):
    """``SimRobot`` with its step and its clip compiled (same attributes; new q and v arrays each
    step, as the reference's)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._state = np.zeros((3, N_JOINTS))
        self._q_in = np.zeros(N_JOINTS)  # (the loop's thread only: read_joints)
        self._velocity = np.ascontiguousarray(self.limits.velocity, dtype=float)
        self._tau = float(self.cfg.velocity_time_constant_s)
        self._accel = np.ascontiguousarray(self.accel_limit, dtype=float)
        self._resolution = np.ascontiguousarray(self.resolution, dtype=float)
        self._stops = (np.ascontiguousarray(self.stop_lower, dtype=float),
                       np.ascontiguousarray(self.stop_upper, dtype=float))  # fmt: skip

    def command_joint_velocity(self, q_dot: np.ndarray) -> np.ndarray:
        command = np.array(q_dot, dtype=float)  # its own: the loop guard's thread commands zero too
        if command.shape != (N_JOINTS,):
            return super().command_joint_velocity(q_dot)  # (the reference's broadcasting, or its error)
        applied = np.empty(N_JOINTS)
        clip_command(command, self._velocity, applied)
        self.command = applied
        self._t_command = self.t
        return applied

    def advance(self, dt: float) -> None:
        state = self._state
        state[0], state[1], state[2] = self.q, self.v, self.command  # whatever arrays a caller left there
        q_new, v_new = np.empty(N_JOINTS), np.empty(N_JOINTS)
        timed_out = not self.t - self._t_command <= self.cfg.command_timeout_s
        hits = robot_step(state, timed_out, float(dt), self._tau, self._accel, self._stops[0], self._stops[1],
                          q_new, v_new)  # fmt: skip
        if hits:
            self.hard_stop_hits += hits
        self.q, self.v = q_new, v_new
        self.t += dt

    def read_joints(self) -> JointReading:
        self._q_in[:] = self.q
        q = np.empty(N_JOINTS)
        quantize(self._q_in, self._resolution, q)
        return JointReading(t=self.t, q=q, q_dot=self.v.copy())


class CompiledWorld(SimWorld):
    """``SimWorld`` with its per-step work compiled (see the module docstring)."""

    def __init__(self, cfg: SimConfig, model: SherModel | None = None, hand: HandInput | None = None) -> None:
        super().__init__(cfg, model, hand)
        reference = self.robot
        self.robot = CompiledRobot(self.model.limits, cfg.robot, self.q_start)
        self.robot.q, self.robot.v = reference.q, reference.v
        self._rng = self.fbg_tool.rng  # the generator the reference's two sensors share
        self.fbg_tool = self.handle_sensor = None  # their state is below, in arrays
        self._constants = poe_constants(self._data_model)
        self._work = np.empty((2, 3, 4))
        self._q = np.zeros(N_JOINTS)
        self._truth = np.zeros(TRUTH_SIZE)
        self._t_truth = math.nan  # the robot's t the truth is of
        self._objects: tuple[float, Kinematics, Contact] | None = None
        self._rates = np.zeros(10)
        self._eye = np.zeros(EYE_SIZE)
        self._pack_eye()
        fbg = cfg.fbg
        self._fbg = np.zeros(10)
        self._fbg[:6] = (fbg.latency_s, fbg.bias_drift_N, fbg.bias_time_constant_s, fbg.force_noise_N,
                         fbg.tip_force_noise_N, fbg.depth_noise_m)  # fmt: skip
        self._queue = np.zeros((64, 5))
        self._ends = np.zeros(2, dtype=np.int64)
        self._fbg_out = np.zeros(5)
        self._handle_noise = np.array([cfg.handle.force_noise_N, cfg.handle.torque_noise_Nm])
        self._hand = np.zeros(6)
        self._normals = self._rng.standard_normal(NORMALS)
        self._taken = np.zeros(1, dtype=np.int64)
        self.warm_up()  # compiled (or loaded from numba's cache) here, not in a live node's first cycle

    def _pack_eye(self) -> None:
        g, m, e = self.geometry, self.eye_motion, self.cfg.eye
        eye = self._eye
        eye[CENTER], eye[TROCAR_REST] = g.center_spatial, g.trocar_spatial
        eye[RADIUS], eye[RETINA] = g.radius, g.retina_radius
        eye[AMPLITUDE] = m.amplitude
        eye[FREQ], eye[PHASE], eye[SIN0] = m.freq.ravel(), m.phase.ravel(), m._sin0.ravel()
        eye[K_SCLERA], eye[K_RETINA] = e.sclera_stiffness_N_m, e.retina_stiffness_N_m
        eye[DAMPING], eye[FRICTION] = e.sclera_damping_N_s_m, e.trocar_friction_N
        eye[FRICTION_SPEED] = e.friction_speed_m_s

    def _normals_for(self, n: int) -> None:
        """At least ``n`` normals left in the block: the rest moves to its front, new ones behind it."""
        i = int(self._taken[0])
        if i + n <= NORMALS:
            return
        rest = self._normals[i:].copy()
        self._normals[: rest.size] = rest
        self._normals[rest.size :] = self._rng.standard_normal(NORMALS - rest.size)
        self._taken[0] = 0

    @property
    def geometry(self):
        return self._geometry

    @geometry.setter
    def geometry(self, geometry) -> None:
        """The eye at rest; set anew (a scenario's or a test's), the kernel's copy and the truth follow."""
        self._geometry = geometry
        if "_eye" in self.__dict__:
            self._pack_eye()
            self._invalidate()

    @property
    def _cache(self):
        return None

    @_cache.setter
    def _cache(self, value) -> None:  # the reference's way to say "recompute the truth" (tests use it)
        if value is None and "_truth" in self.__dict__:
            self._invalidate()

    def _invalidate(self) -> None:
        self._t_truth = math.nan
        self._objects = None

    def _true_now(self) -> np.ndarray:
        t = self.robot.t
        q = self.robot.q
        if self._t_truth != t or q.tolist() != self._q.tolist():  # (a joint moved by hand: the truth too)
            self._q[:] = q
            world_truth(self._constants, self._eye, self._rates, self._q, float(t), self._truth, self._work)
            self._t_truth = t
            self._objects = None
        return self._truth

    def truth(self) -> tuple[Kinematics, Contact]:
        """True pose and contact forces now (built from the kernel's arrays, once per time step)."""
        out = self._true_now()
        if self._objects is None or self._objects[0] != self._t_truth:
            kin = Kinematics(q=self.robot.q.copy(), R_spatial_body=out[R_].reshape(3, 3).copy(),
                             p_spatial_body=out[P_BODY].copy(), p_spatial_tip=out[P_TIP].copy(),
                             J_body=out[J_].reshape(6, 5).copy(),
                             J_tip_linear_spatial=out[J_TIP].reshape(3, 5).copy())  # fmt: skip
            contact = Contact(fs_spatial=out[FS].copy(), sclera_point=out[SCLERA].copy(), ftip_spatial=out[FTIP].copy(),
                              depth=float(out[DEPTH]), f_axial_spatial=out[F_AXIAL].copy())  # fmt: skip
            self._objects = (self._t_truth, kin, contact)
        return self._objects[1], self._objects[2]

    def shift_eye(self, delta_spatial: np.ndarray) -> None:
        delta = np.asarray(delta_spatial, dtype=float)
        g = self.geometry
        self.geometry = type(g)(center_spatial=g.center_spatial + delta, radius=g.radius,
                                retina_radius=g.retina_radius, trocar_spatial=g.trocar_spatial + delta)  # fmt: skip
        if self._rates[HAS_PREVIOUS]:
            previous = self._rates[T_PREVIOUS : DEPTH_PREVIOUS + 1].copy()  # the step before, as the reference
            axis = self.truth()[0].tool_axis_spatial  # (this step's truth if not yet computed: it moves the rates)
            lateral = delta - axis * float(delta @ axis)
            previous[1:4] -= lateral
            previous[4] += float(delta @ axis)
            self._rates[T_PREVIOUS : DEPTH_PREVIOUS + 1] = previous
        self._pack_eye()
        self._invalidate()

    def tissue_wrench(self) -> np.ndarray:
        return self._true_now()[WRENCH].copy()

    def read_fbg(self) -> FbgReading:
        out = self._true_now()
        self._normals_for(6)
        while not fbg_measure(out, self._fbg, self._queue, self._ends, self._normals, self._taken, float(self.t),
                              self._fbg_out):  # fmt: skip
            self._queue = np.concatenate([self._queue, np.zeros_like(self._queue)])  # full: never with 1 kHz reads
        r = self._fbg_out
        reading = FbgReading(t=float(r[0]), fs_body=r[1:3].copy(), ftip=float(r[3]), depth=float(r[4]))
        return self.faults.fbg(self.t, reading)

    def read_wrench(self) -> WrenchReading:
        hand = self._hand
        if self.hand is None:
            hand[:] = 0.0
        else:
            hand[:] = np.asarray(self.hand(self.t, self), dtype=float)
        out = self._true_now()
        self._normals_for(6)
        wrench = np.empty(6)
        handle_measure(out, hand, self._handle_noise, self._normals, self._taken, wrench)
        return self.faults.wrench(self.t, WrenchReading(t=self.t, wrench_body=wrench))

    def warm_up(self) -> None:
        """Compile (or load) every kernel now, on scratch arrays: the world's state is untouched."""
        scratch = np.zeros((3, N_JOINTS)), np.zeros(N_JOINTS), np.zeros(N_JOINTS)
        robot_step(scratch[0], False, 1e-3, 1.0, scratch[1], scratch[1], scratch[1], scratch[1], scratch[2])
        quantize(scratch[1], self.robot._resolution, scratch[2])
        clip_command(scratch[1], scratch[1], scratch[2])
        truth, rates = np.zeros(TRUTH_SIZE), np.zeros(10)
        world_truth(self._constants, self._eye, rates, scratch[1], 0.0, truth, np.empty((2, 3, 4)))
        fbg, ends, taken = self._fbg.copy(), np.zeros(2, dtype=np.int64), np.zeros(1, dtype=np.int64)
        fbg_measure(truth, fbg, np.zeros((4, 5)), ends, np.zeros(16), taken, 0.0, np.zeros(5))
        handle_measure(truth, np.zeros(6), self._handle_noise, np.zeros(16), taken, np.zeros(6))
