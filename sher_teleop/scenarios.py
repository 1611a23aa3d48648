"""``sher-teleop simulate --scenario NAME``: short runs that probe one safety claim of the control law.

Each runs the follower core on the simulated world (calibration error, eye motion, damping,
friction, FBG drift and latency as configured) and measures on the *true* robot and tissue,
not on the controller's model. Parameters: ``sim.scenario.<name>.*``; the sclera stiffness
and everything else by ``--set`` as usual.

- ``hold-eye-drift``: the sclera loaded above T_s, the operator lets go, the eye drifts away:
  ``max_toward_sclera_mm_s``, the speed into the tissue of the tool's point at the trocar
  that the controller commands in hold, made by the true robot (target 0, within 0.01; the
  robot's coast-down from the last following command is the operator's motion, not counted).
- ``roll-then-tilt``: the stylus rolled by ``roll_deg``, then tilted 10 deg pivoting at the
  trocar: ``pointing_error_deg`` after the tilt (target <= 0.2).
- ``fast-lateral``: 10 mm/s of tip motion asked across the tool: ``direction_error_deg``
  (p99 over the cycles where a limit binds, target <= 0.5) and ``unasked_insertion_mm_s``
  (max, target <= 0.05).
- ``relief-large-error``: a sudden 0.5 N sclera load: ``max_insertion_mm_s`` while relieving
  (target <= 0.05).
- ``diagonal-load`` (norm activation): a load growing at 45 deg: ``max_fs_mN`` (target <= 125).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from common.config import Config
from common.errors import ConfigError
from common.modes import Mode
from sim.scripted import ScriptedLeader
from study.rigs import InProcessRig


def _mode(name: str, key: str, adaptive: bool) -> Mode:
    try:
        mode = Mode(name)
    except ValueError:
        raise ConfigError(f"{key} = {name!r} is not a control mode.") from None
    if adaptive and not mode.is_adaptive:
        raise ConfigError(f"{key} = {name!r}: this scenario needs an adaptive mode.")
    if not mode.is_teleoperation:
        raise ConfigError(f"{key} = {name!r}: this scenario needs a teleoperation mode.")
    return mode


def _true_axis_velocities(
    rig: InProcessRig, qd: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, object]:
    """(true tip velocity in {S}, true tool axis, lateral velocity of the shaft point at the trocar in
    {S}, the true contact) for joint rates ``qd`` (default: the robot's true joint velocity) on the
    true robot."""
    world = rig.world
    kin, contact = world.truth()
    qd = world.robot.v if qd is None else qd
    v_tip = kin.J_tip_linear_spatial @ qd
    axis = kin.tool_axis_spatial
    twist = kin.J_body @ qd  # of {B}, in {B}
    R = kin.R_spatial_body
    v_body = R @ twist[:3]
    w = R @ twist[3:]
    v_point = v_body + np.cross(w, contact.sclera_point - kin.p_spatial_body)
    lateral = v_point - axis * float(v_point @ axis)
    return v_tip, axis, lateral, contact


def hold_eye_drift(config: Config) -> dict:
    p = config.sim.scenario.hold_eye_drift
    rig = InProcessRig(config, _mode(p.mode, "sim.scenario.hold-eye-drift.mode", True))
    push = p.push_mm_s * 1e-3
    leader = ScriptedLeader(lambda t: np.array([push * t, 0.0, 0.0]), engage_at=0.01, release_at=0.01 + p.push_s)
    t_drift = 0.01 + p.push_s + p.settle_s
    direction = None
    toward, held, fs_release = [], 0, math.nan
    while rig.world.t < t_drift + p.drift_s:
        t = rig.world.t
        if t >= t_drift:
            _, contact = rig.world.truth()
            if direction is None:
                direction = contact.fs_spatial / max(np.linalg.norm(contact.fs_spatial), 1e-12)
            rig.world.shift_eye(-direction * p.drift_mm_s * 1e-3 * rig.dt)  # away from the tool: F falls
        out = rig.cycle(leader.sample(t))
        if out.state.value == "hold":
            held += 1
            if math.isnan(fs_release):
                fs_release = float(np.linalg.norm(rig.world.truth()[1].fs_spatial))
            _, _, lateral, contact = _true_axis_velocities(rig, out.q_dot)  # what the controller commands
            size = np.linalg.norm(contact.fs_spatial)
            toward.append(float(lateral @ contact.fs_spatial / size) if size > 0 else 0.0)
    fs_end = float(np.linalg.norm(rig.world.truth()[1].fs_spatial))
    worst = 1e3 * max(max(toward, default=0.0), 0.0)
    return {
        "scenario": "hold-eye-drift",
        "mode": p.mode,
        "hold_cycles": held,
        "fs_at_release_mN": 1e3 * fs_release,
        "fs_end_mN": 1e3 * fs_end,
        "max_toward_sclera_mm_s": worst,
        "target_max_toward_sclera_mm_s": 0.01,
        "pass": held > 0 and worst <= 0.01,
        "words": [
            f"the operator let go at {1e3 * fs_release:.1f} mN; in {held} cycles of hold, while the eye drifted away "
            f"at {p.drift_mm_s} mm/s, the tool's point at the trocar moved into the sclera at "
            f"{worst:.4f} mm/s at most (target: 0, within 0.01); the force ended at {1e3 * fs_end:.1f} mN",
        ],
    }


def roll_then_tilt(config: Config) -> dict:
    p = config.sim.scenario.roll_then_tilt
    rig = InProcessRig(config, _mode(p.mode, "sim.scenario.roll-then-tilt.mode", False))
    kin = rig.model.kinematics(rig.world.read_joints().q)  # what the controller believes
    z0 = kin.R_spatial_body[:, 2].copy()
    tilt_axis = np.cross(z0, [0.0, 0.0, 1.0])
    tilt_axis /= np.linalg.norm(tilt_axis)
    tip0 = kin.p_spatial_tip.copy()
    pivot = tip0 + config.sim.start.depth_m * z0  # the trocar, as the controller's model places it
    roll, tilt = math.radians(p.roll_deg), math.radians(p.tilt_deg)
    t_tilt = p.roll_s + 0.5

    def tilted(t: float) -> np.ndarray:
        return pin.exp3(tilt_axis * tilt * min(max(t - t_tilt, 0.0) / p.tilt_s, 1.0))

    def rotation(t: float) -> np.ndarray:
        return pin.log3(tilted(t) @ pin.exp3(z0 * roll * min(t / p.roll_s, 1.0)))

    def position(t: float) -> np.ndarray:  # the tip turns about the pivot
        return (tilted(t) - np.eye(3)) @ (tip0 - pivot)

    leader = ScriptedLeader(position, engage_at=0.01, rotation=rotation)
    z0_true = rig.world.truth()[0].tool_axis_spatial.copy()
    asked = pin.exp3(tilt_axis * tilt) @ z0_true
    end = 0.01 + t_tilt + p.tilt_s + p.after_s
    while rig.world.t < end:
        rig.cycle(leader.sample(rig.world.t))
    z = rig.world.truth()[0].tool_axis_spatial
    error = math.degrees(math.acos(min(max(float(z @ asked), -1.0), 1.0)))
    return {
        "scenario": "roll-then-tilt",
        "mode": p.mode,
        "roll_deg": p.roll_deg,
        "pointing_error_deg": error,
        "target_pointing_error_deg": 0.2,
        "pass": error <= 0.2,
        "words": [
            f"stylus rolled {p.roll_deg:g} deg about the tool axis, then tilted {p.tilt_deg:g} deg: {p.after_s:g} s "
            f"after the tilt the tool points {error:.3f} deg away from the asked direction (target: at most 0.2)",
        ],
    }


def fast_lateral(config: Config) -> dict:
    p = config.sim.scenario.fast_lateral
    rig = InProcessRig(config, _mode(p.mode, "sim.scenario.fast-lateral.mode", False))
    kin = rig.model.kinematics(rig.world.read_joints().q)
    across = kin.R_spatial_body[:, 0].copy()  # x_B: across the tool
    speed = p.speed_mm_s * 1e-3
    leader = ScriptedLeader(lambda t: across * speed * min(t, p.duration_s), engage_at=0.01)
    length = rig.model.tool_length
    errors, insertion = [], []
    while rig.world.t < 0.01 + p.duration_s:
        out = rig.cycle(leader.sample(rig.world.t))
        if out.state.value != "following" or out.kin is None or out.qp is None:
            continue
        v = out.v_des_body
        asked = out.kin.R_spatial_body @ (v[:3] + np.cross(v[3:], [0.0, 0.0, -length]))
        true_kin, _ = rig.world.truth()
        made = true_kin.J_tip_linear_spatial @ out.q_dot  # the command, as the true robot makes it
        axis = true_kin.tool_axis_spatial
        asked_in = max(-float(asked @ out.kin.R_spatial_body[:, 2]), 0.0)
        insertion.append(max(-float(made @ axis) - asked_in * out.qp.scale, 0.0))
        if out.qp.active and np.linalg.norm(made) > 0 and np.linalg.norm(asked) > 0:
            cosine = float(made @ asked) / (np.linalg.norm(made) * np.linalg.norm(asked))
            errors.append(math.degrees(math.acos(min(max(cosine, -1.0), 1.0))))
    p99 = float(np.percentile(errors, 99)) if errors else math.nan
    worst = 1e3 * max(insertion, default=0.0)
    return {
        "scenario": "fast-lateral",
        "mode": p.mode,
        "binding_cycles": len(errors),
        "direction_error_deg": p99,
        "direction_error_max_deg": max(errors, default=math.nan),
        "unasked_insertion_mm_s": worst,
        "target_direction_error_deg": 0.5,
        "target_unasked_insertion_mm_s": 0.05,
        "pass": bool(errors) and p99 <= 0.5 and worst <= 0.05,
        "words": [
            f"{p.speed_mm_s:g} mm/s asked across the tool for {p.duration_s:g} s: a limit bound on {len(errors)} "
            f"cycles, where the motion made by the true robot was {p99:.3f} deg (p99) off the asked direction "
            f"(target: at most 0.5)",
            f"insertion nobody asked for: {worst:.4f} mm/s at most (target: at most 0.05)",
        ],
    }


def relief_large_error(config: Config) -> dict:
    p = config.sim.scenario.relief_large_error
    rig = InProcessRig(config, _mode(p.mode, "sim.scenario.relief-large-error.mode", True))
    leader = ScriptedLeader(lambda t: np.zeros(3), engage_at=0.01)
    stiffness = config.sim.eye.sclera_stiffness_N_m
    jumped = False
    insertion, fs_max = [], 0.0
    t_jump = 0.01 + p.before_s
    while rig.world.t < t_jump + p.after_s:
        if not jumped and rig.world.t >= t_jump:
            kin, _ = rig.world.truth()
            rig.world.shift_eye(-kin.R_spatial_body[:, 0] * p.load_N / stiffness)  # F along +x_B at once
            jumped = True
        rig.cycle(leader.sample(rig.world.t))
        if jumped:
            v_tip, axis, _, contact = _true_axis_velocities(rig)
            insertion.append(max(-float(v_tip @ axis), 0.0))
            fs_max = max(fs_max, float(np.linalg.norm(contact.fs_spatial)))
    fs_end = float(np.linalg.norm(rig.world.truth()[1].fs_spatial))
    worst = 1e3 * max(insertion, default=0.0)
    return {
        "scenario": "relief-large-error",
        "mode": p.mode,
        "max_fs_mN": 1e3 * fs_max,
        "fs_end_mN": 1e3 * fs_end,
        "max_insertion_mm_s": worst,
        "target_max_insertion_mm_s": 0.05,
        "pass": worst <= 0.05,
        "words": [
            f"a {p.load_N:g} N sclera load at once ({1e3 * fs_max:.0f} mN measured at most): while relieving it the "
            f"tip went deeper at {worst:.4f} mm/s at most (target: at most 0.05); {p.after_s:g} s later the force "
            f"was {1e3 * fs_end:.1f} mN",
        ],
    }


def diagonal_load(config: Config) -> dict:
    p = config.sim.scenario.diagonal_load
    adaptive = dataclasses.replace(config.control.adaptive, activation=p.activation)
    config = dataclasses.replace(config, control=dataclasses.replace(config.control, adaptive=adaptive))
    rig = InProcessRig(config, _mode(p.mode, "sim.scenario.diagonal-load.mode", True))
    leader = ScriptedLeader(lambda t: np.zeros(3), engage_at=0.01)
    stiffness = config.sim.eye.sclera_stiffness_N_m
    angle = math.radians(p.angle_deg)
    fs_max = 0.0
    while rig.world.t < 0.01 + p.duration_s:
        if rig.world.t >= 0.01:
            R = rig.world.truth()[0].R_spatial_body
            direction = math.cos(angle) * R[:, 0] + math.sin(angle) * R[:, 1]
            rig.world.shift_eye(-direction * p.rate_N_s / stiffness * rig.dt)  # F grows along +direction
        rig.cycle(leader.sample(rig.world.t))
        fs_max = max(fs_max, float(np.linalg.norm(rig.world.truth()[1].fs_spatial)))
    target = 125.0
    return {
        "scenario": "diagonal-load",
        "mode": p.mode,
        "activation": p.activation,
        "max_fs_mN": 1e3 * fs_max,
        "target_max_fs_mN": target,
        "pass": 1e3 * fs_max <= target,
        "words": [
            f"a load growing at {1e3 * p.rate_N_s:g} mN/s at {p.angle_deg:g} deg between x_B and y_B, activation "
            f"{p.activation!r}: the sclera force reached {1e3 * fs_max:.1f} mN at most (target: at most {target:g})",
        ],
    }


SCENARIOS: dict[str, Callable[[Config], dict]] = {
    "hold-eye-drift": hold_eye_drift,
    "roll-then-tilt": roll_then_tilt,
    "fast-lateral": fast_lateral,
    "relief-large-error": relief_large_error,
    "diagonal-load": diagonal_load,
}


def run_scenario(config: Config, name: str) -> dict:
    """Run scenario ``name`` and return its figures (``words``: the same in sentences)."""
    if name not in SCENARIOS:
        raise ConfigError(f"unknown scenario {name!r}; the scenarios are {', '.join(SCENARIOS)}.")
    result = SCENARIOS[name](config)
    result["sclera_stiffness_N_m"] = config.sim.eye.sclera_stiffness_N_m
    return result


def format_scenario(result: dict) -> str:
    verdict = "meets its target" if result["pass"] else "MISSES its target"
    return "\n".join([f"scenario {result['scenario']} ({result['mode']}, sclera "
                      f"{result['sclera_stiffness_N_m']:g} N/m): {verdict}", *(f"  {w}" for w in result["words"])])
