"""Typed configuration: ``defaults.toml``, then a lab's own TOML file (``--params FILE``, any of
its values), then ``--set dotted.key=value`` overrides.

Every nominal number lives in ``common/defaults.toml`` with its source; the dataclasses
here only give them types and check them (a tuple's length by its type, in ``_coerce``).
Unknown or missing keys are errors that name the key, so a typo never passes silently.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
import typing
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.checks import non_negative as _non_negative
from common.checks import positive as _positive
from common.errors import ConfigError
from common.hardware_config import HardwareConfig

DEFAULTS_PATH = Path(__file__).resolve().parent / "defaults.toml"


@dataclass(frozen=True)
class AdmittanceConfig:
    gain_linear_m_s_per_N: float
    gain_angular_rad_s_per_Nm: float
    deadband_force_N: float
    deadband_torque_Nm: float
    filter_hz: float

    def __post_init__(self) -> None:
        _positive(self, "gain_linear_m_s_per_N", "gain_angular_rad_s_per_Nm", "filter_hz")
        _non_negative(self, "deadband_force_N", "deadband_torque_Nm")


@dataclass(frozen=True)
class TeleoperationConfig:
    position_gain_per_s: float
    orientation_gain_per_s: float
    max_linear_m_s: float
    max_angular_rad_s: float
    feedforward_timeout_ms: float
    engage_window_ms: float

    def __post_init__(self) -> None:
        _positive(self, *(f.name for f in dataclasses.fields(self)))


@dataclass(frozen=True)
class AdaptiveConfig:
    activation_N: float
    safety_N: float
    tau_s: float
    force_gain_m_s_per_N: float
    adaptation_gain: float
    compliance_initial_m_per_N: float
    compliance_min_m_per_N: float
    compliance_max_m_per_N: float
    release_N: float
    release_intent_m_s: float
    min_active_s: float
    chase: bool  # in following, may the law move into the sclera to restore f_d (the paper's law)?
    chase_margin_N: float  # without chase, a component releases once its force is this far below f_d
    activation: str  # "axis" (per component, the paper's) or "norm" (on |F_s|, along its direction)

    def __post_init__(self) -> None:
        if self.activation not in ("axis", "norm"):
            raise ConfigError(f"control.adaptive.activation {self.activation!r} must be axis or norm.")
        _non_negative(self, "chase_margin_N")
        _positive(self, "activation_N", "safety_N", "tau_s", "force_gain_m_s_per_N")
        _positive(self, "compliance_initial_m_per_N", "compliance_min_m_per_N")
        _positive(self, "compliance_max_m_per_N", "release_N", "release_intent_m_s")
        _non_negative(self, "adaptation_gain", "min_active_s")
        if not self.compliance_min_m_per_N <= self.compliance_initial_m_per_N <= self.compliance_max_m_per_N:
            raise ConfigError(
                "control.adaptive: compliance_initial_m_per_N must lie between "
                "compliance_min_m_per_N and compliance_max_m_per_N."
            )
        if not self.release_N < self.activation_N / 2:
            raise ConfigError(
                "control.adaptive.release_N must be below activation_N / 2 (the force the "
                "controller brings the sclera down to), or it would release at once."
            )


@dataclass(frozen=True)
class ReadingsConfig:
    """Bounds of the per-cycle freshness and consistency checks (``follower.reading_health``)."""

    joint_stale_ms: float
    handle_stale_ms: float
    encoder_frozen_m: float
    encoder_frozen_rad: float
    encoder_moved_m: float
    encoder_moved_rad: float
    rest_drift_m: float
    rest_drift_rad: float
    velocity_mismatch_m: float
    velocity_mismatch_rad: float
    tracking_error_m: float
    tracking_error_rad: float
    velocity_error_m_s: float
    velocity_error_rad_s: float
    velocity_error_cycles: int
    drive_lag_s: float
    drive_accel_m_s2: float
    drive_accel_rad_s2: float
    error_leak_s: float
    resync_gap_ms: float
    fbg_frozen_ms: float
    fbg_mismatch_N: float
    fbg_mismatch_filter_s: float
    handle_frozen_ms: float
    handle_saturation_N: tuple[float, float, float]
    handle_saturation_Nm: float
    late_step_envelope: bool  # late steps against the acceleration envelope only (see defaults.toml)

    def __post_init__(self) -> None:
        not_bounds = ("handle_saturation_N", "late_step_envelope")
        names = [f.name for f in dataclasses.fields(self) if f.name not in not_bounds]
        _positive(self, *names)
        if min(self.handle_saturation_N) <= 0:
            raise ConfigError("control.readings.handle_saturation_N must hold 3 positive forces (N).")
        if self.resync_gap_ms <= self.joint_stale_ms:
            raise ConfigError(
                f"control.readings.resync_gap_ms ({self.resync_gap_ms:g}) must exceed joint_stale_ms "
                f"({self.joint_stale_ms:g}): readings further apart than the gap are never checked against each other."
            )


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float
    watchdog_ms: float
    sensor_fault_cycles: int
    qp_fault_cycles: int
    fbg_stale_ms: float
    phase_lock_lead_ms: float
    loop_guard_ms: float
    admittance: AdmittanceConfig
    teleoperation: TeleoperationConfig
    adaptive: AdaptiveConfig
    readings: ReadingsConfig

    def __post_init__(self) -> None:
        _positive(self, "rate_hz", "watchdog_ms", "sensor_fault_cycles", "qp_fault_cycles")
        _positive(self, "fbg_stale_ms", "loop_guard_ms")
        _non_negative(self, "phase_lock_lead_ms")
        if self.phase_lock_lead_ms >= 1e3 / self.rate_hz:
            raise ConfigError(
                f"control.phase_lock_lead_ms ({self.phase_lock_lead_ms:g}) must be shorter than the cycle period "
                f"({1e3 / self.rate_hz:g} ms at {self.rate_hz:g} Hz): --set control.phase_lock_lead_ms=X "
                "(0 turns the phase lock off)."
            )

    @property
    def dt(self) -> float:
        """Cycle period, s."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class LeaderConfig:
    rate_hz: float
    scale: float
    rotation_scale: float
    registration_rpy_deg: tuple[float, float, float]
    haptic_gain: float
    haptic_max_N: float
    haptic_stale_ms: float
    haptic_fade_ms: float
    measured_rate_hz: float
    latency_window: int

    def __post_init__(self) -> None:
        _positive(self, "rate_hz", "haptic_max_N", "haptic_stale_ms", "haptic_fade_ms", "measured_rate_hz")
        _positive(self, "latency_window")
        _non_negative(self, "rotation_scale", "haptic_gain")
        if not 0.01 <= self.scale <= 1.0:
            raise ConfigError(f"leader.scale must lie in [0.01, 1], got {self.scale}.")


@dataclass(frozen=True)
class QpConfig:
    weight_linear: float
    weight_angular: float
    weight_roll: float
    damping: float
    tip_speed_max_m_s: float
    lag_allowance_s: float
    accel_limit_m_s2: float  # the command's change per cycle is kept within these (direction kept) ...
    accel_limit_rad_s2: float  # ... so the robot's per-joint acceleration limits do not bend it

    def __post_init__(self) -> None:
        _positive(self, "weight_linear", "weight_angular", "damping", "tip_speed_max_m_s")
        _positive(self, "accel_limit_m_s2", "accel_limit_rad_s2")
        _non_negative(self, "weight_roll", "lag_allowance_s")


@dataclass(frozen=True)
class SimRobotConfig:
    velocity_time_constant_s: float
    accel_limit_m_s2: float
    accel_limit_rad_s2: float
    encoder_resolution_m: float
    encoder_resolution_rad: float
    hard_stop_margin_m: float
    hard_stop_margin_rad: float
    command_timeout_s: float

    def __post_init__(self) -> None:
        _positive(self, *(f.name for f in dataclasses.fields(self)))


@dataclass(frozen=True)
class SimEyeConfig:
    radius_m: float
    trocar_polar_deg: float
    trocar_azimuth_deg: float
    sclera_stiffness_N_m: float
    retina_depth_m: float
    retina_stiffness_N_m: float
    sclera_damping_N_s_m: float  # lateral damping of the sclera at the trocar
    trocar_friction_N: float  # Coulomb friction of the trocar along the shaft
    friction_speed_m_s: float  # the friction is smoothed over axial speeds of about this

    def __post_init__(self) -> None:
        _positive(self, "radius_m", "sclera_stiffness_N_m", "retina_stiffness_N_m", "friction_speed_m_s")
        _non_negative(self, "retina_depth_m", "sclera_damping_N_s_m", "trocar_friction_N")
        if not 0.0 < self.trocar_polar_deg < 90.0:
            raise ConfigError("sim.eye.trocar_polar_deg must lie in (0, 90) degrees.")


@dataclass(frozen=True)
class SimEyeMotionConfig:
    amplitude_deg: float  # bound of the eye's rotation about its centre, per axis (0: the eye stays still)
    period_s: tuple[float, float]  # the rotation is a sum of sinusoids with periods in this range

    def __post_init__(self) -> None:
        _non_negative(self, "amplitude_deg")
        if not 0 < self.period_s[0] <= self.period_s[1]:
            raise ConfigError("sim.eye_motion.period_s must be [shortest, longest] with 0 < shortest <= longest.")


@dataclass(frozen=True)
class SimCalibrationConfig:
    enabled: bool  # the simulated robot's kinematics differ from the controller's URDF
    offset_m: float  # RMS per component of each joint placement's position error
    misalignment_deg: float  # RMS of each joint placement's rotation error
    tool_length_m: float  # RMS of the tool length error

    def __post_init__(self) -> None:
        _non_negative(self, "offset_m", "misalignment_deg", "tool_length_m")


@dataclass(frozen=True)
class SimStartConfig:
    depth_m: float
    stages_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        _positive(self, "depth_m")


@dataclass(frozen=True)
class SimFbgConfig:
    force_noise_N: float
    tip_force_noise_N: float
    depth_noise_m: float
    bias_drift_N: float  # RMS of the sclera channels' slowly drifting bias (0: none)
    bias_time_constant_s: float  # correlation time of that drift
    latency_s: float  # age of a reading when the controller gets it

    def __post_init__(self) -> None:
        _non_negative(self, *(f.name for f in dataclasses.fields(self)))
        _positive(self, "bias_time_constant_s")


@dataclass(frozen=True)
class SimHandleConfig:
    force_noise_N: float
    torque_noise_Nm: float

    def __post_init__(self) -> None:
        _non_negative(self, *(f.name for f in dataclasses.fields(self)))


@dataclass(frozen=True)
class SimOmniConfig:
    workspace_m: tuple[float, float, float]
    resolution_m: float

    def __post_init__(self) -> None:
        _positive(self, "resolution_m")
        if min(self.workspace_m) <= 0:
            raise ConfigError("sim.omni.workspace_m must hold 3 positive sizes (m).")


@dataclass(frozen=True)
class SimOperatorConfig:
    task: str
    line_m: tuple[float, float, float]
    line_speed_m_s: float
    vessel: str
    follow_speed_m_s: float
    hover_m: float
    reaction_s: float
    position_gain_per_s: float
    orientation_gain_per_s: float
    hand_speed_max_m_s: float
    tip_speed_m_s: float
    angular_speed_max_rad_s: float
    tremor_rms_m: float
    tremor_band_hz: tuple[float, float]
    pivot_error_m: float
    clutch_margin_m: float
    plan_hz: float
    hand_stiffness_N_m: float
    haptic_yield_m_per_N_s: float
    load_adaptation_s: float
    roll_amplitude_deg: float  # the hand rolls the stylus about its axis by up to this (0: never)
    roll_period_s: float  # ... back and forth over about this period

    def __post_init__(self) -> None:
        _positive(self, "follow_speed_m_s", "position_gain_per_s", "orientation_gain_per_s", "hand_speed_max_m_s")
        _positive(self, "tip_speed_m_s", "plan_hz", "hand_stiffness_N_m", "angular_speed_max_rad_s")
        _positive(self, "load_adaptation_s", "roll_period_s")
        _non_negative(self, "roll_amplitude_deg")
        _non_negative(self, "hover_m", "reaction_s", "tremor_rms_m", "pivot_error_m", "clutch_margin_m")
        _non_negative(self, "haptic_yield_m_per_N_s")
        if self.task not in ("vessel", "line"):
            raise ConfigError(f"sim.operator.task {self.task!r} must be vessel or line.")
        _positive(self, "line_speed_m_s")
        if self.vessel not in ("red", "green", "blue", "yellow"):
            raise ConfigError(f"sim.operator.vessel {self.vessel!r} must be red, green, blue or yellow.")
        if not 0 < self.tremor_band_hz[0] < self.tremor_band_hz[1]:
            raise ConfigError("sim.operator.tremor_band_hz must be [low, high] with 0 < low < high.")


SIM_FAULT_KINDS = (
    "encoder-freeze", "encoder-jump", "drive-stall", "drive-runaway", "fbg-freeze", "fbg-nan", "fbg-drift",
    "handle-freeze", "handle-saturate", "loop-stall", "cycle-exception",
)  # fmt: skip


@dataclass(frozen=True)
class SimFaultConfig:
    """A simulated fault to inject (``sim.faults``); kind "none" injects nothing."""

    kind: str
    at_s: float
    duration_s: float
    every_s: float
    magnitude: float
    joint: int

    def __post_init__(self) -> None:
        if self.kind != "none" and self.kind not in SIM_FAULT_KINDS:
            raise ConfigError(f"sim.fault.kind {self.kind!r} must be none or one of {', '.join(SIM_FAULT_KINDS)}.")
        _non_negative(self, "at_s", "duration_s", "every_s", "magnitude")
        if self.every_s and self.duration_s >= self.every_s:
            raise ConfigError("sim.fault.duration_s must be shorter than sim.fault.every_s (or every_s 0: once).")
        if not 0 <= self.joint <= 4:
            raise ConfigError(f"sim.fault.joint {self.joint} must be a joint index 0-4 (x, y, z, rotation, tilt).")


@dataclass(frozen=True)
class HoldEyeDriftConfig:
    mode: str  # an adaptive mode
    push_mm_s: float  # the tip is pushed along x_S at this speed ...
    push_s: float  # ... this long (the sclera loaded above T_s), then the operator lets go
    settle_s: float  # hold this long before the eye moves
    drift_mm_s: float  # then the eye (the trocar) drifts away from the tool at this speed ...
    drift_s: float  # ... this long

    def __post_init__(self) -> None:
        _positive(self, "push_mm_s", "push_s", "drift_mm_s", "drift_s")
        _non_negative(self, "settle_s")


@dataclass(frozen=True)
class RollThenTiltConfig:
    mode: str
    roll_deg: float  # the stylus is rolled about the tool axis by this ...
    roll_s: float  # ... over this long,
    tilt_deg: float  # then tilted by this about an axis across the tool (pivoting at the trocar) ...
    tilt_s: float  # ... over this long;
    after_s: float  # the pointing error is taken this long after the tilt ends

    def __post_init__(self) -> None:
        _positive(self, "roll_s", "tilt_s", "after_s")


@dataclass(frozen=True)
class FastLateralConfig:
    mode: str
    speed_mm_s: float  # tip motion asked across the tool, above the tip speed limit
    duration_s: float

    def __post_init__(self) -> None:
        _positive(self, "speed_mm_s", "duration_s")


@dataclass(frozen=True)
class ReliefLargeErrorConfig:
    mode: str  # an adaptive mode
    load_N: float  # the eye jumps so that the sclera is loaded this much at once
    before_s: float  # engaged, holding still, this long before the jump
    after_s: float  # and watched this long after it

    def __post_init__(self) -> None:
        _positive(self, "load_N", "before_s", "after_s")


@dataclass(frozen=True)
class DiagonalLoadConfig:
    mode: str  # an adaptive mode
    activation: str  # control.adaptive.activation for the run: "norm" (or "axis", to compare)
    rate_N_s: float  # the eye drifts so that the sclera force would grow at this rate ...
    angle_deg: float  # ... along this direction in the x_B, y_B plane (45: diagonal) ...
    duration_s: float  # ... this long

    def __post_init__(self) -> None:
        _positive(self, "rate_N_s", "duration_s")
        if self.activation not in ("axis", "norm"):
            raise ConfigError(f"sim.scenario.diagonal-load.activation {self.activation!r} must be axis or norm.")


@dataclass(frozen=True)
class SimScenarioConfig:
    """Parameters of the ``simulate --scenario NAME`` scenarios (keys ``sim.scenario.NAME.*``)."""

    hold_eye_drift: HoldEyeDriftConfig
    roll_then_tilt: RollThenTiltConfig
    fast_lateral: FastLateralConfig
    relief_large_error: ReliefLargeErrorConfig
    diagonal_load: DiagonalLoadConfig


@dataclass(frozen=True)
class SimConfig:
    seed: int
    robot: SimRobotConfig
    calibration: SimCalibrationConfig
    eye: SimEyeConfig
    eye_motion: SimEyeMotionConfig
    start: SimStartConfig
    fbg: SimFbgConfig
    handle: SimHandleConfig
    omni: SimOmniConfig
    operator: SimOperatorConfig
    fault: SimFaultConfig
    scenario: SimScenarioConfig


@dataclass(frozen=True)
class StudyConfig:
    vessels: int
    delay_ms: float
    jitter_ms: float
    loss: float
    timeout_s: float
    variation: float

    def __post_init__(self) -> None:
        _non_negative(self, "delay_ms", "jitter_ms", "variation")
        _positive(self, "timeout_s")
        if not 0.0 <= self.loss < 1.0:
            raise ConfigError(f"study.loss = {self.loss} must be in [0, 1).")
        if not 1 <= self.vessels <= 4:
            raise ConfigError(f"study.vessels = {self.vessels} must be 1 to 4.")
        if self.variation > 0.5:
            raise ConfigError(f"study.variation = {self.variation} must be at most 0.5 (a relative spread).")


@dataclass(frozen=True)
class RosConfig:
    domain_id: int
    view_rate_hz: float
    view_nice: int
    crtk_stale_ms: float
    operator_present_topic: str
    clutch_topic: str

    def __post_init__(self) -> None:
        _positive(self, "view_rate_hz", "crtk_stale_ms")
        if not 0 <= self.domain_id <= 232:
            raise ConfigError(f"ros.domain_id = {self.domain_id} must be in [0, 232] (ROS 2 domain ids).")
        if self.view_rate_hz > 1000.0:
            raise ConfigError(f"ros.view_rate_hz = {self.view_rate_hz}: the follower sends 1000 samples a second.")
        if not 0 <= self.view_nice <= 19:
            raise ConfigError(f"ros.view_nice = {self.view_nice} must be in [0, 19].")


@dataclass(frozen=True)
class SecurityConfig:
    """Plausibility bounds on what senders claim, and the sizes of per-sender tables
    (docs/security.md)."""

    max_sample_rate_hz: float  # a leader's seq may advance at most this fast in its own time
    clock_slack_ms: float  # its send times may run ahead of their arrival times by at most this
    cp_jump_margin_m: float  # cp may move by the tip speed limit over the samples' interval plus this
    max_senders: int  # entries in every per-sender table (least recently used out)
    mode_requests_per_cycle: int  # mode requests taken per follower cycle (a flood waits its turn)
    status_refresh_ms: float  # the status document is rebuilt at most this often
    force_max_N: float  # a measured sclera force above this is not rendered (not physical for the tool)
    force_rate_N_s: float  # nor one that changed faster than this since the previous sample ...
    force_margin_N: float  # ... plus this

    def __post_init__(self) -> None:
        _positive(self, *(f.name for f in dataclasses.fields(self)))


@dataclass(frozen=True)
class Config:
    """The whole configuration of one sher-teleop process."""

    control: ControlConfig
    leader: LeaderConfig
    qp: QpConfig
    sim: SimConfig
    study: StudyConfig
    hardware: HardwareConfig
    ros: RosConfig
    security: SecurityConfig


def parse_override(text: str) -> tuple[str, Any]:
    """``"a.b.c=value"`` -> ``("a.b.c", value)``; the value is read as TOML, else as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set expects dotted.key=value, got {text!r}.")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError as exc:
        if raw.strip()[:1] in ('"', "'", "["):  # meant as a TOML string or list, and not one
            raise ConfigError(f"--set {key}: {raw.strip()!r} is not a valid TOML value ({exc}).") from None
        value = raw.strip()
    return key, value


def _apply(tree: dict[str, Any], key: str, value: Any) -> None:
    node = tree
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if not isinstance(child, dict):
            raise ConfigError(f"unknown configuration key {key!r}: {'.'.join(parts[: i + 1])!r} is not a section.")
        node = child
    if parts[-1] not in node:
        known = ", ".join(sorted(node))
        raise ConfigError(f"unknown configuration key {key!r}; known keys here: {known}.")
    if isinstance(node[parts[-1]], dict):
        raise ConfigError(f"{key!r} is a section, not a value; set one of its keys.")
    node[parts[-1]] = value


def _build(cls: type, tree: dict[str, Any], path: str) -> Any:
    """``cls`` from ``tree``; a key's dashes stand for the field's underscores (``hold-eye-drift``)."""
    tree = {key.replace("-", "_"): value for key, value in tree.items()}
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    extra = set(tree) - names
    if extra:
        raise ConfigError(f"unknown configuration key(s) in [{path}]: {', '.join(sorted(extra))}.")
    kwargs = {}
    for name in names:
        where = f"{path}.{name}" if path else name
        if name not in tree:
            raise ConfigError(f"configuration key {where!r} is missing.")
        kwargs[name] = _coerce(hints[name], tree[name], where)
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where!r} must be a section.")
        return _build(hint, value, where)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}.")
        if not math.isfinite(value):  # (a NaN bound passes every comparison: a check that never trips)
            raise ConfigError(f"{where} must be a finite number, got {value!r}.")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}.")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}.")
        return value
    if hint is str:
        return str(value)
    if typing.get_origin(hint) is tuple:  # tuple[float, float] holds exactly 2; tuple[float, ...] any number
        kinds = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}.")
        if kinds[-1] is not Ellipsis and len(value) != len(kinds):
            raise ConfigError(f"{where} must hold {len(kinds)} values, got {len(value)}: {list(value)!r}.")
        kinds = [kinds[0]] * len(value) if kinds[-1] is Ellipsis else kinds
        return tuple(_coerce(kind, v, f"{where}[{k}]") for k, (kind, v) in enumerate(zip(kinds, value)))
    raise ConfigError(f"{where}: unsupported configuration type {hint!r}.")  # pragma: no cover


_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_value(key: str, value: Any) -> str:
    """``value`` (as ``tomllib`` reads it) written back as TOML; ``key`` names it in an error."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):  # a TOML basic string: UTF-8 as is, control characters and DEL escaped
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(key, v) for v in value) + "]"
    raise ConfigError(f"{key}: a value of type {type(value).__name__} ({value!r}) is no setting.")


def params_overrides(path: str | Path) -> list[str]:
    """A TOML file of settings (any values of ``defaults.toml``, in its sections) as the
    ``dotted.key=value`` overrides it amounts to: what ``--params FILE`` hands on, as ``--set`` does,
    to every process and study worker. A key that is not a setting fails in ``load_config``, named."""
    try:
        tree = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"could not read the settings file {path}: {exc}") from exc

    def flat(node: dict, prefix: str):
        for key, value in node.items():
            if not _KEY.match(key):  # (a quoted key may hold '.', '=' or spaces: no setting's name does)
                raise ConfigError(f"{prefix}{key!r} is not a setting's name.")
            if isinstance(value, dict):
                yield from flat(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}={_toml_value(prefix + key, value)}"

    try:
        return list(flat(tree, ""))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def load_config(overrides: Iterable[str] = (), path: str | Path = DEFAULTS_PATH) -> Config:
    """Read the defaults file, apply ``dotted.key=value`` overrides, check and type it."""
    try:
        tree = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"could not read the configuration {path}: {exc}") from exc
    for text in overrides:
        _apply(tree, *parse_override(text))
    return _build(Config, tree, "")
