"""The FBG tool on a Luna (Micron Optics) HYPERION si155 interrogator: the follower's ``FbgBackend``.

The protocol, after Luna's ``hyperion.py`` (MicronOptics/hyperion-api-python3) and JHU's
``hLibrary.cpp`` (dlezcan1/mtsFBGInterrogator), spoken with ``struct``:

- commands on TCP ``command_port`` (51971): an 8-byte header ``<BBHI`` (request options, 0,
  command length, argument length), the ASCII command (``#GetSerialNumber``), its argument;
  the reply: an 8-byte header ``<BBHI`` (status, 0 = success; response type; message length;
  content length), the message (ASCII), the content (binary);
- peaks streamed on TCP ``peaks_port`` (51972) after ``#EnablePeakDataStreaming``: each frame is
  a reply (header + content) whose content is a 24-byte header ``<HBBIQII`` (length of the
  header with the peak counts, buffer available, version, reserved, serial number, seconds,
  nanoseconds), an ``int16`` peak count per channel, then the peaks as ``float64`` nm.

``connect`` checks the instrument, opens the stream, and (``tare_at_start``) averages
``tare_samples`` frames into the base wavelengths (tool free). Each frame is turned into
forces by ``common.fbg_model``; ``fault()`` reports a stale stream, a frame without the
calibration's gratings, or a broken connection.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import threading
import time

import numpy as np

from common.errors import SherTeleopError
from common.fbg_model import FbgCalibration, FbgForceModel, load_calibration
from common.hardware_config import HyperionConfig
from common.readings import FbgReading

log = logging.getLogger("sher.hyperion")

HEADER = struct.Struct("<BBHI")
PEAKS_HEADER = struct.Struct("<HBBIQII")
SUCCESS = 0


class HyperionError(SherTeleopError):
    """The interrogator refused a command, did not answer, or sent an unreadable frame."""


def request(command: str, argument: str = "", options: int = 0) -> bytes:
    cmd, arg = command.encode("ascii"), argument.encode("ascii")
    return HEADER.pack(options, 0, len(cmd), len(arg)) + cmd + arg


def parse_peaks(content: bytes) -> tuple[int, float, list[np.ndarray]]:
    """A peak frame -> (serial number, instrument time s, peaks per channel in nm)."""
    if len(content) < PEAKS_HEADER.size:
        raise HyperionError(f"peak frame of {len(content)} bytes is shorter than its 24-byte header.")
    length, _, _, _, serial, seconds, nanoseconds = PEAKS_HEADER.unpack_from(content, 0)
    if length < PEAKS_HEADER.size or (length - PEAKS_HEADER.size) % 2 or length > len(content):
        raise HyperionError(f"peak frame header length {length} does not fit a frame of {len(content)} bytes.")
    counts = np.frombuffer(content, dtype="<i2", count=(length - PEAKS_HEADER.size) // 2, offset=PEAKS_HEADER.size)
    if (counts < 0).any() or PEAKS_HEADER.size + 0 > length or length + 8 * int(counts.sum()) != len(content):
        raise HyperionError(
            f"peak frame: {counts.tolist()} peaks per channel do not match its {len(content) - length} bytes of data."
        )
    peaks = np.frombuffer(content, dtype="<f8", offset=length)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return serial, seconds + nanoseconds * 1e-9, [peaks[bounds[i] : bounds[i + 1]] for i in range(len(counts))]


class _Stream:
    """Replies read from a socket with their framing: header, message, content."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buffer = bytearray()

    def read(self, n: int, deadline: float | None) -> bytes:
        while len(self.buffer) < n:
            timeout = None if deadline is None else deadline - time.monotonic()
            if timeout is not None and (timeout <= 0 or not select.select([self.sock], [], [], timeout)[0]):
                raise HyperionError("the HYPERION did not answer in time.")
            chunk = self.sock.recv(65536)
            if not chunk:
                raise HyperionError("the HYPERION closed the connection.")
            self.buffer += chunk
        data = bytes(self.buffer[:n])
        del self.buffer[:n]
        return data

    def reply(self, deadline: float | None) -> tuple[int, str, bytes]:
        status, _, message_length, content_length = HEADER.unpack(self.read(HEADER.size, deadline))
        message = self.read(message_length, deadline).decode("ascii", "replace") if message_length else ""
        content = self.read(content_length, deadline) if content_length else b""
        return status, message, content


class HyperionClient:
    """The command connection."""

    def __init__(self, host: str, port: int, timeout_s: float = 2.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self.sock: socket.socket | None = None
        self._stream: _Stream | None = None

    def connect(self, timeout_s: float) -> None:
        self.sock = _connect(self.host, self.port, timeout_s, "command")
        self._stream = _Stream(self.sock)

    def execute(self, command: str, argument: str = "") -> tuple[str, bytes]:
        """(message, content) of a successful command; ``HyperionError`` with the message otherwise."""
        self.sock.sendall(request(command, argument))
        status, message, content = self._stream.reply(time.monotonic() + self.timeout_s)
        if status != SUCCESS:
            raise HyperionError(f"the HYPERION refused {command} {argument}: {message or f'status {status}'}".strip())
        return message, content

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def _connect(host: str, port: int, timeout_s: float, what: str) -> socket.socket:
    deadline = time.monotonic() + timeout_s
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            sock = socket.create_connection((host, port), timeout=max(deadline - time.monotonic(), 0.05))
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            return sock
        except OSError as exc:
            last = exc
            time.sleep(0.05)
    raise HyperionError(
        f"could not connect to the HYPERION's {what} port {host}:{port} within {timeout_s:g} s ({last}); check "
        "hardware.hyperion.address and the ports."
    )


class HyperionFbg:
    """``FbgBackend`` over a HYPERION interrogator and a calibrated FBG tool."""

    name = "hyperion"

    def __init__(self, cfg: HyperionConfig, calibration: FbgCalibration | None = None, clock=time.monotonic) -> None:
        self.cfg = cfg
        if calibration is None:
            if not cfg.calibration_file:
                raise HyperionError(
                    "--fbg hyperion needs the tool's calibration: set hardware.hyperion.calibration_file "
                    "(format in docs/hardware.md; `sher-teleop fbg-tare` writes its base wavelengths)."
                )
            calibration = load_calibration(cfg.calibration_file)
        self.calibration = calibration
        self.model = FbgForceModel(calibration)
        self.clock = clock
        self.client = HyperionClient(cfg.address, cfg.command_port)
        self.serial_number = ""
        self._peaks_sock: socket.socket | None = None
        self._rx: threading.Thread | None = None
        self._stop = threading.Event()
        self._newest: tuple[float, np.ndarray] | None = None  # (arrival time, the 9 wavelengths)
        self.frames = 0
        self.frames_lost = 0
        self._fault: str | None = None
        self._since: float | None = None
        self._stream_fault: str | None = None
        self._reading: FbgReading | None = None
        self._reading_of: float | None = None

    def connect(self) -> None:
        cfg = self.cfg
        deadline = self.clock() + cfg.connect_timeout_s
        self.client.connect(cfg.connect_timeout_s)
        try:
            self.serial_number = self.client.execute("#GetSerialNumber")[1].decode("ascii", "replace").strip()
            _, content = self.client.execute("#GetDutChannelCount")
            channels = struct.unpack("<I", content[:4])[0]
            needed = max(c for c, _ in self.calibration.gratings)
            if channels < needed:
                raise HyperionError(
                    f"the HYPERION {self.serial_number} has {channels} channels; the tool needs {needed}."
                )
            self.client.execute("#SetPeakDataStreamingDivider", "1")
            self.client.execute("#EnablePeakDataStreaming")
            self._peaks_sock = _connect(cfg.address, cfg.peaks_port, max(deadline - self.clock(), 0.1), "peak stream")
            self._stop.clear()
            self._rx = threading.Thread(target=self._receive, name="hyperion-peaks", daemon=True)
            self._rx.start()
            if not self._wait(lambda: self._newest is not None or self._stream_fault, deadline) or self._stream_fault:
                raise HyperionError(self._stream_fault or "no peak frame arrived from the HYPERION.")
            if cfg.tare_at_start:
                self.model = FbgForceModel(self.calibration.with_base(self.tare(cfg.tare_samples, deadline)))
        except Exception:
            self.close()
            raise
        log.info("HYPERION %s connected: %d channels, tool %s", self.serial_number, channels, self.calibration.tool)

    def tare(self, samples: int, deadline: float | None = None) -> np.ndarray:
        """Average ``samples`` new frames (the tool free of contact): the base wavelengths (nm)."""
        deadline = deadline if deadline is not None else self.clock() + self.cfg.connect_timeout_s
        total, n, last = np.zeros(9), 0, None
        while n < samples:
            if self.clock() > deadline or self._stream_fault:
                raise HyperionError(self._stream_fault or f"only {n} of {samples} peak frames for the tare in time.")
            newest = self._newest
            if newest is not None and newest[0] != last:
                last = newest[0]
                total += newest[1]
                n += 1
            else:
                time.sleep(0.0005)
        return total / samples

    def _wait(self, predicate, deadline: float) -> bool:
        while self.clock() < deadline:
            if predicate():
                return True
            time.sleep(0.002)
        return bool(predicate())

    def _receive(self) -> None:
        stream = _Stream(self._peaks_sock)
        previous = None
        gratings = self.calibration.gratings
        while not self._stop.is_set():
            try:
                status, message, content = stream.reply(None)
                t = self.clock()
                if status != SUCCESS:
                    raise HyperionError(f"the peak stream reported an error: {message or status}")
                serial, _, channels = parse_peaks(content)
                try:
                    wavelengths = np.array([channels[c - 1][p] for c, p in gratings])
                except IndexError:
                    counts = [len(ch) for ch in channels]
                    raise HyperionError(
                        f"a peak frame has {counts} peaks per channel; the calibration's gratings "
                        f"{[list(g) for g in gratings]} are not all there (a broken fibre or a grating out of range?)"
                    ) from None
            except (HyperionError, OSError, struct.error) as exc:
                if not self._stop.is_set():
                    self._stream_fault = str(exc)
                return
            if previous is not None:
                self.frames_lost += max(serial - previous - 1, 0)
            previous = serial
            self.frames += 1
            self._newest = (t, wavelengths)

    def sync(self, t: float) -> None:
        if self._fault is not None or self._newest is None:
            return
        if self._since is None:
            self._since = t  # ages count from the first cycle (the node's start-up may pause the process)
        age = t - max(self._newest[0], self._since)
        if self._stream_fault is not None:
            self._fault = self._stream_fault
        elif age > self.cfg.stale_ms * 1e-3:
            self._fault = f"no peak frame for {1e3 * age:.0f} ms (hardware.hyperion.stale_ms)"
        if self._fault is not None:
            log.error("HYPERION fault: %s", self._fault)

    def fault(self) -> str | None:
        return self._fault

    def read_fbg(self) -> FbgReading:
        t, wavelengths = self._newest
        if self._reading_of != t:  # one force computation per frame
            fs, ftip, depth = self.model.forces(wavelengths)
            self._reading = FbgReading(t=t, fs_body=fs, ftip=float(np.hypot(*ftip)), depth=depth)
            self._reading_of = t
        return self._reading

    def close(self) -> None:
        self._stop.set()
        if self._peaks_sock is not None:
            try:
                self._peaks_sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._peaks_sock.close()
            self._peaks_sock = None
        if self._rx is not None:
            self._rx.join(1.0)
            self._rx = None
        if self.client.sock is not None:
            try:
                self.client.execute("#DisablePeakDataStreaming")
            except (HyperionError, OSError):
                pass
            self.client.close()
