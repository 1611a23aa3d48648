"""The real PHANTOM Omni through OpenHaptics, via the optional ``pyOpenHaptics`` package.

Install with ``pip install 'sher-teleop[omni]'`` on a PC with the OpenHaptics SDK and the
device driver. OpenHaptics runs its own 1 kHz servo thread and calls ``_servo`` in it: the
callback copies the stylus transform and buttons out and the newest force in; the leader's
loop reads and writes those copies. Without the package, the SDK or a device, ``OmniDevice``
raises ``DeviceError`` saying what is missing.
"""

from __future__ import annotations

import threading

import numpy as np

from common.errors import SherTeleopError
from common.readings import DeviceSample

MM = 1e-3


class DeviceError(SherTeleopError):
    """An input device cannot be opened or used."""


class OmniDevice:
    name = "omni"

    def __init__(self, device_name: str = "Default Device") -> None:
        try:
            import pyOpenHaptics.hd as hd
            from pyOpenHaptics.hd_callback import hd_callback
            from pyOpenHaptics.hd_device import HapticDevice
        except (ImportError, OSError) as exc:  # OSError: libHD.so (the SDK) is missing
            raise DeviceError(
                "the omni device needs the pyOpenHaptics package and the OpenHaptics SDK: install "
                "OpenHaptics and the Omni driver from 3D Systems, then pip install 'sher-teleop[omni]' "
                f"(import failed: {exc}). Use --device sim or --device keyboard without an Omni."
            ) from None
        self._hd = hd
        self._lock = threading.Lock()
        self._transform = np.eye(4)
        self._buttons = 0
        self._force = [0.0, 0.0, 0.0]

        @hd_callback
        def _servo() -> None:
            m = hd.get_transform()  # column-major 4x4, mm
            transform = np.array([[m[i][j] for j in range(4)] for i in range(4)], dtype=float).T
            buttons = int(hd.get_buttons())
            with self._lock:
                self._transform, self._buttons = transform, buttons
                force = list(self._force)
            hd.set_force(force)

        try:
            self._device = HapticDevice(device_name=device_name, callback=_servo)
        except Exception as exc:
            raise DeviceError(
                f"could not open the Omni {device_name!r} through OpenHaptics ({exc}); check that it is "
                "plugged in, powered, and configured with Phantom Configuration / Touch Setup."
            ) from exc

    def read(self, t: float) -> DeviceSample:
        with self._lock:
            transform, buttons = self._transform.copy(), self._buttons
        return DeviceSample(
            t=t,
            p_device=transform[:3, 3] * MM,
            R_device=transform[:3, :3],
            engage=bool(buttons & 1),
            clutch=bool(buttons & 2),
        )

    def render_force(self, force_device: np.ndarray) -> None:
        with self._lock:
            self._force = [float(x) for x in force_device]

    def close(self) -> None:
        self.render_force(np.zeros(3))
        try:
            self._device.close()
        except Exception:
            pass
