"""The project's one exception tree.

Every error carries a sentence that says what was wrong and what to do about it.
"""

from __future__ import annotations


class SherTeleopError(Exception):
    """Base class of every error raised on purpose by sher-teleop."""


class ConfigError(SherTeleopError):
    """A configuration value or override is missing, unknown or out of range."""


class InvalidInput(SherTeleopError):
    """An input (sensor reading, command, message) is malformed, non-finite or out of range.

    ``kind`` names the input ("fbg", "joints", "servo_cr", ...) so that rejections can be
    counted per kind; ``reason`` is the human sentence.
    """

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(f"rejected {kind}: {reason}")
        self.kind = kind
        self.reason = reason


class SensorFault(InvalidInput):
    """A sensor or drive found faulty by a check over several cycles (a frozen encoder, a
    tracking error, a frozen FBG, ...): not one bad sample but a broken device. ``kind`` is
    the fault's name (``encoder_frozen``, ``tracking_error``, ...)."""


class ModelError(SherTeleopError):
    """The robot model (URDF) could not be loaded or is not what the controller expects."""
