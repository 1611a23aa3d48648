"""The interface every input device meets (simulated Omni, keyboard, OpenHaptics Omni)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from common.readings import DeviceSample

__all__ = ["DeviceSample", "InputDevice"]


class InputDevice(Protocol):
    """Lifecycle: ``read`` once per leader cycle, ``render_force`` with the haptic force."""

    name: str

    def read(self, t: float) -> DeviceSample: ...

    def render_force(self, force_device: np.ndarray) -> None:
        """Apply a force (N, device frame) on the stylus; devices without actuators ignore it."""
        ...

    def close(self) -> None: ...

    # optional: ``notify(text)`` shows a message to the operator (the follower's faults)
