"""The paper's four control modes, under the names used everywhere (CLI, wire, CSV)."""

from __future__ import annotations

from enum import StrEnum

from common.errors import ConfigError


class Mode(StrEnum):
    COOPERATIVE = "cooperative"
    ADAPTIVE_COOPERATIVE = "adaptive-cooperative"
    TELEOPERATION = "teleoperation"
    ADAPTIVE_TELEOPERATION = "adaptive-teleoperation"

    @property
    def is_adaptive(self) -> bool:
        """The adaptive sclera force controller runs in this mode."""
        return self in (Mode.ADAPTIVE_COOPERATIVE, Mode.ADAPTIVE_TELEOPERATION)

    @property
    def is_teleoperation(self) -> bool:
        """User motion comes from the leader's increments (else from the handle wrench)."""
        return self in (Mode.TELEOPERATION, Mode.ADAPTIVE_TELEOPERATION)

    @classmethod
    def parse(cls, text: str) -> Mode:
        try:
            return cls(text)
        except ValueError:
            names = ", ".join(m.value for m in cls)
            raise ConfigError(f"unknown control mode {text!r}; choose one of: {names}.") from None


MODE_NAMES = tuple(m.value for m in Mode)
