"""Typed settings of the real hardware backends (``[hardware.*]`` in ``defaults.toml``).

One section per device: the Galil motion controller behind SHER's joints, the HYPERION
si155 FBG interrogator and the ATI Net F/T box of the handle's Nano17. The numbers and where
they come from are in ``defaults.toml``; what each backend does with them is in
``docs/hardware.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.checks import positive
from common.errors import ConfigError

GALIL_AXIS_LETTERS = "ABCDEFGH"


def _positive(owner: object, *names: str) -> None:
    positive(owner, *names, where="hardware: ")


def _port(owner: object, *names: str) -> None:
    for name in names:
        value = getattr(owner, name)
        if not 0 < value < 65536:
            raise ConfigError(f"hardware: {type(owner).__name__}.{name} = {value} is not a TCP/UDP port (1-65535).")


def _backoff(owner: object, section: str) -> None:
    _positive(owner, "reconnect_min_s", "reconnect_max_s")
    if owner.reconnect_max_s < owner.reconnect_min_s:
        raise ConfigError(
            f"hardware.{section}.reconnect_max_s ({owner.reconnect_max_s:g}) must be at least reconnect_min_s "
            f"({owner.reconnect_min_s:g})."
        )


@dataclass(frozen=True)
class GalilConfig:
    address: str
    port: int
    axes: str
    counts_per_mm_or_deg: tuple[float, float, float, float, float]
    sign: tuple[int, int, int, int, int]
    offset_counts: tuple[int, int, int, int, int]
    record_period_ms: float
    record_velocity_scale: float
    accel_mm_s2_or_deg_s2: tuple[float, float, float, float, float]
    watchdog_ms: float
    reply_timeout_ms: float
    record_timeout_ms: float
    connect_timeout_s: float
    program_file: str
    switch_bit_active: bool
    pedal_input: int  # the general input (1-80) the operator-present pedal is wired to; 0: no pedal
    pedal_active_low: bool  # the pedal is pressed when that input reads 0
    reconnect_min_s: float  # after a fault, a failed attempt to make the link anew is tried again after this, ...
    reconnect_max_s: float  # ... then after twice as long each time, up to this

    def __post_init__(self) -> None:
        axes = self.axes
        if len(axes) != 5 or len(set(axes)) != 5 or any(a not in GALIL_AXIS_LETTERS for a in axes):
            raise ConfigError(
                f"hardware.galil.axes = {axes!r} must name 5 different Galil axes (letters A-H), one per joint "
                'x, y, z, rotation, tilt, e.g. "ABCEF".'
            )
        for name in ("counts_per_mm_or_deg", "sign", "offset_counts", "accel_mm_s2_or_deg_s2"):
            if len(getattr(self, name)) != 5:
                raise ConfigError(f"hardware.galil.{name} must hold 5 values, one per joint x, y, z, rotation, tilt.")
        if any(not (math.isfinite(c) and c > 0) for c in self.counts_per_mm_or_deg):
            raise ConfigError("hardware.galil.counts_per_mm_or_deg must be positive (signs: hardware.galil.sign).")
        if any(s not in (1, -1) for s in self.sign):
            raise ConfigError(f"hardware.galil.sign = {self.sign} must be 1 or -1 per joint.")
        if any(not (math.isfinite(a) and a > 0) for a in self.accel_mm_s2_or_deg_s2):
            raise ConfigError("hardware.galil.accel_mm_s2_or_deg_s2 must be positive.")
        _positive(self, "record_period_ms", "record_velocity_scale", "watchdog_ms", "reply_timeout_ms")
        _positive(self, "record_timeout_ms", "connect_timeout_s")
        _backoff(self, "galil")
        _port(self, "port")
        if not 0 <= self.pedal_input <= 80:
            raise ConfigError(f"hardware.galil.pedal_input = {self.pedal_input} must be a general input 1-80, or 0 for "
                              "no pedal.")  # fmt: skip
        if self.record_timeout_ms < 2 * self.record_period_ms:
            raise ConfigError(
                f"hardware.galil.record_timeout_ms ({self.record_timeout_ms:g}) must be at least two record periods "
                f"({2 * self.record_period_ms:g} ms)."
            )


@dataclass(frozen=True)
class HyperionConfig:
    address: str
    command_port: int
    peaks_port: int
    calibration_file: str
    tare_at_start: bool
    tare_samples: int
    stale_ms: float
    connect_timeout_s: float
    command_timeout_s: float  # a command's reply must have come within this
    lost_after_s: float  # no peak frame for this long: the connection is lost, made anew in the background
    reconnect_min_s: float  # the first attempt after a lost connection; then twice as long each time ...
    reconnect_max_s: float  # ... up to this

    def __post_init__(self) -> None:
        _port(self, "command_port", "peaks_port")
        _positive(self, "tare_samples", "stale_ms", "connect_timeout_s", "command_timeout_s", "lost_after_s")
        _backoff(self, "hyperion")


@dataclass(frozen=True)
class NetFtConfig:
    address: str
    port: int
    counts_per_force: float
    counts_per_torque: float
    bias_at_start: bool
    bias_samples: int
    stale_ms: float
    connect_timeout_s: float
    reconnect_min_s: float  # no record for stale_ms: the streaming request is sent again now, after this, ...
    reconnect_max_s: float  # ... then at twice the interval each time up to this
    rotation_rpy_deg: tuple[float, float, float]

    def __post_init__(self) -> None:
        _port(self, "port")
        _positive(self, "counts_per_force", "counts_per_torque", "bias_samples", "stale_ms", "connect_timeout_s")
        _backoff(self, "netft")  # (rotation_rpy_deg's length: by its type, in common.config)


@dataclass(frozen=True)
class GalilAnalogConfig:
    cal_file: str
    axes: str
    volts_per_count: float
    zero_count: float
    bias_samples: int
    rotation_rpy_deg: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.axes) != 6 or len(set(self.axes)) != 6 or any(a not in GALIL_AXIS_LETTERS for a in self.axes):
            raise ConfigError(
                f"hardware.galil_analog.axes = {self.axes!r} must name the 6 Galil axes (A-H) whose analog inputs "
                'carry the Nano17\'s gauges 0-5, e.g. "ABCDEF".'
            )
        _positive(self, "volts_per_count", "bias_samples")


@dataclass(frozen=True)
class HardwareConfig:
    galil: GalilConfig
    hyperion: HyperionConfig
    netft: NetFtConfig
    galil_analog: GalilAnalogConfig
