"""Checks of typed settings, shared by ``common.config`` and ``common.hardware_config``."""

from __future__ import annotations

import math

from common.errors import ConfigError


def positive(owner: object, *names: str, where: str = "") -> None:
    """Each of ``names`` on ``owner`` is a positive finite number (else ``ConfigError``)."""
    for name in names:
        value = getattr(owner, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"{where}{type(owner).__name__}.{name} must be a positive finite number, got {value!r}.")


def non_negative(owner: object, *names: str, where: str = "") -> None:
    """Each of ``names`` on ``owner`` is a finite number >= 0 (else ``ConfigError``)."""
    for name in names:
        value = getattr(owner, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ConfigError(f"{where}{type(owner).__name__}.{name} must be a finite number >= 0, got {value!r}.")
