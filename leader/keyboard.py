"""Keyboard as the input device, from the terminal (no extra packages, POSIX terminals).

Keys (typematic repeat gives continuous motion):
    w / s   +y / -y        a / d   -x / +x        r / f   +z / -z     (1 mm per press)
    space   operator present (engage) on / off
    c       clutch on / off (the stylus moves without moving the robot)
    + / -   step size x2 / /2
Terminals report key presses but not releases, so engage and clutch are toggles here.
"""

from __future__ import annotations

import os
import select
import sys

import numpy as np

from common.readings import DeviceSample
from leader.omni import DeviceError

MOVES = {
    "a": (-1, 0, 0), "d": (1, 0, 0), "w": (0, 1, 0), "s": (0, -1, 0), "r": (0, 0, 1), "f": (0, 0, -1),
}  # fmt: skip


class KeyboardDevice:
    name = "keyboard"

    def __init__(self, step_m: float = 1e-3, stream=None) -> None:
        self._in = stream if stream is not None else sys.stdin
        self._fd = None
        self._saved = None
        if stream is None:
            if not sys.stdin.isatty():
                raise DeviceError(
                    "the keyboard device needs an interactive terminal (stdin is not a TTY); "
                    "run `sher-teleop leader --device keyboard` in a terminal, or use --device sim."
                )
            import termios
            import tty

            self._fd = sys.stdin.fileno()
            self._saved = termios.tcgetattr(self._fd)
            tty.setcbreak(self._fd)
            print(__doc__.split("\n\n", 1)[1], file=sys.stderr)
        self.step = step_m
        self.p = np.zeros(3)
        self.engage = False
        self.clutch = False

    def _pending(self) -> str:
        if self._fd is None:
            return self._in.read()
        chars = ""
        while select.select([self._fd], [], [], 0)[0]:
            chars += os.read(self._fd, 64).decode(errors="ignore")
        return chars

    def handle(self, key: str) -> None:
        if key in MOVES:
            self.p += self.step * np.array(MOVES[key], dtype=float)
        elif key == " ":
            self.engage = not self.engage
        elif key == "c":
            self.clutch = not self.clutch
        elif key == "+":
            self.step *= 2
        elif key == "-":
            self.step /= 2

    def read(self, t: float) -> DeviceSample:
        for key in self._pending():
            self.handle(key.lower())
        return DeviceSample(t=t, p_device=self.p.copy(), R_device=np.eye(3), engage=self.engage, clutch=self.clutch)

    def render_force(self, force_device: np.ndarray) -> None:
        """A keyboard has no actuator: the force is only shown in status."""

    def notify(self, text: str) -> None:
        """Show a message to the operator on the terminal."""
        print(f"\r\n*** {text} ***\r", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._fd is not None and self._saved is not None:
            import termios

            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
