"""An emulated HYPERION si155: the simulated FBG tool's forces as streamed peak wavelengths.

Commands on a TCP port (framing of Luna's ``hyperion.py``: request header ``<BBHI``, reply
header ``<BBHI`` + message + content); peaks on another TCP port, one frame per tick
(1 kHz) to every connected client while streaming is enabled. Each frame's peaks are the
wavelengths the calibration's model maps back to the simulated world's true sclera force,
lateral tip force and insertion depth (``FbgForceModel.inverse``), plus a slow common-mode
temperature drift per section and white noise; channels without gratings carry none.

Commands: ``#GetSerialNumber``, ``#GetFirmwareVersion``, ``#isready``, ``#GetDutChannelCount``,
``#GetPeaks``, and, with the ``legacy`` firmware only, ``#SetPeakDataStreamingDivider n``,
``#EnablePeakDataStreaming``, ``#DisablePeakDataStreaming``; anything else is refused (status 1
with a message).

Two firmware behaviours (``firmware``): ``legacy``, as JHU's hLibrary expects, streams peaks
only once enabled (an instrument-wide setting, off again after a power cycle); ``current``, as
Luna's client library 2.0.3.1 expects (its ``stream_data`` connects to the peak port and reads,
and its command list has no streaming commands), streams to every connected client unasked and
refuses the streaming commands as unknown. The version strings are the emulator's own.

Fault injection for the tests: ``stall`` (commands never answered), ``trickle_bytes`` (replies
sent that many bytes per tick), ``close_mid_reply`` (commands answered by half a reply, then
the connection closed), ``power_off`` / ``power_on`` (every connection dropped, the ports
closed, then open again on the same ports, streaming off, possibly as another instrument).
"""

from __future__ import annotations

import math
import socket
import struct

import numpy as np

from common.fbg_model import FbgCalibration, FbgInverse, example_calibration, load_calibration
from common.hardware_config import HyperionConfig
from sim.emulators.loop import EmulatorLoop, accept
from sim.world import SimWorld

HEADER = struct.Struct("<BBHI")
PEAKS_HEADER = struct.Struct("<HBBIQII")
CHANNELS = 4
WAVELENGTH_NOISE_NM = 0.00008  # 0.08 pm RMS: about 0.5 mN RMS on the sclera force with the example tool (sim.fbg)
DRIFT_NM = 0.02  # common-mode (temperature) drift amplitude, about 2 K (ASSUMPTION)
DRIFT_PERIOD_S = 120.0
STREAM_BUFFER = 1 << 16  # bytes queued per stream client
FIRMWARE = {"legacy": "1.3.0-emulated (streams when enabled)", "current": "2.5.0-emulated (streams unasked)"}
STREAMING_COMMANDS = ("#SetPeakDataStreamingDivider", "#EnablePeakDataStreaming", "#DisablePeakDataStreaming")


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buffer = bytearray()
        self.out = bytearray()  # reply bytes not sent yet (trickle_bytes)


class EmulatedHyperion:
    def __init__(
        self,
        loop: EmulatorLoop,
        world: SimWorld,
        cfg: HyperionConfig,
        host: str = "127.0.0.1",
        command_port: int = 0,
        peaks_port: int = 0,
        calibration: FbgCalibration | None = None,
        seed: int = 7,
        firmware: str = "legacy",
    ) -> None:
        if firmware not in FIRMWARE:
            raise ValueError(f"firmware {firmware!r}: one of {sorted(FIRMWARE)}")
        self.firmware = firmware
        self.loop = loop
        self.world = world
        if calibration is None:
            calibration = load_calibration(cfg.calibration_file) if cfg.calibration_file else example_calibration()
        self.calibration = calibration
        self._inverse = FbgInverse(calibration)
        self.rng = np.random.default_rng(seed)
        self.serial = "HYP-EMU-0001"
        self.streaming = False  # (legacy firmware: enabled by a client; the current firmware always streams)
        self.stream_commands: list[str] = []  # the streaming commands received, in order
        self.frame_serial = 0
        self.t = 0.0
        self.clients: list[_Client] = []
        self.streams: list[socket.socket] = []
        self.refuse_all = False  # fault injection: every command refused
        self.refuse: set[str] = set()  # fault injection: these commands refused
        self.drop_grating: tuple[int, int] | None = None  # fault injection: (channel, peak) missing
        self.stall: set[str] = set()  # fault injection: commands whose reply never comes
        self.trickle_bytes = 0  # fault injection: replies sent this many bytes per tick (0: at once)
        self.close_mid_reply: set[str] = set()  # fault injection: half a reply, then the connection closed
        self.frames_sent = 0
        self.frames_dropped = 0
        self.command_accepts = 0  # command connections accepted
        self.host = host
        self.command_server = self._listen(host, command_port, self._accept_command)
        self.peaks_server = self._listen(host, peaks_port, self._accept_stream)
        self.command_port = self.command_server.getsockname()[1]
        self.peaks_port = self.peaks_server.getsockname()[1]
        loop.add_tick(self.stream)

    def _listen(self, host: str, port: int, on_accept) -> socket.socket:
        server = socket.socket()
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((host, port))
        server.listen(4)
        server.setblocking(False)
        self.loop.add_socket(server, lambda: on_accept(server))
        return server

    # ------------------------------------------------------------ commands
    def _accept_command(self, server: socket.socket) -> None:
        conn = accept(server)
        if conn is None:
            return
        self.command_accepts += 1
        client = _Client(conn)
        self.clients.append(client)
        self.loop.add_socket(conn, lambda: self._command_readable(client))

    def _drop(self, client: _Client) -> None:
        self.loop.remove_socket(client.sock)
        client.sock.close()
        if client in self.clients:
            self.clients.remove(client)

    def _command_readable(self, client: _Client) -> None:
        try:
            data = client.sock.recv(4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop(client)
            return
        client.buffer += data
        buf = client.buffer
        while len(buf) >= HEADER.size:
            _, _, command_length, argument_length = HEADER.unpack_from(buf, 0)
            end = HEADER.size + command_length + argument_length
            if len(buf) < end:
                break
            command = bytes(buf[HEADER.size : HEADER.size + command_length]).decode("ascii", "replace")
            argument = bytes(buf[HEADER.size + command_length : end]).decode("ascii", "replace")
            del buf[:end]
            if command in self.stall:
                continue
            status, message, content = self.execute(command, argument)
            reply = HEADER.pack(status, 0, len(message), len(content)) + message + content
            if command in self.close_mid_reply:
                reply = reply[: len(reply) // 2]
            try:
                if self.trickle_bytes:
                    client.out += reply
                else:
                    client.sock.sendall(reply)
            except OSError:
                self._drop(client)
                return
            if command in self.close_mid_reply:
                self._drop(client)
                return

    def execute(self, command: str, argument: str) -> tuple[int, bytes, bytes]:
        if self.refuse_all or command in self.refuse:
            return 1, b"Instrument busy (emulated refusal)", b""
        if command == "#GetSerialNumber":
            return 0, b"", self.serial.encode()
        if command == "#GetFirmwareVersion":
            return 0, b"", FIRMWARE[self.firmware].encode()
        if command in STREAMING_COMMANDS:
            self.stream_commands.append(command)
            if self.firmware == "current":
                return 1, f"Unknown command {command}".encode(), b""
        if command == "#isready":
            return 0, b"", b"\x01"
        if command == "#GetDutChannelCount":
            return 0, b"", struct.pack("<I", CHANNELS)
        if command == "#GetPeaks":
            return 0, b"", self.frame()
        if command == "#SetPeakDataStreamingDivider":
            try:
                if int(argument) < 1:
                    raise ValueError
            except ValueError:
                return 1, f"Invalid divider {argument!r}".encode(), b""
            return 0, b"Peak streaming divider set.", b""
        if command == "#EnablePeakDataStreaming":
            self.streaming = True
            return 0, b"Peak data streaming enabled.", b""
        if command == "#DisablePeakDataStreaming":
            self.streaming = False
            return 0, b"Peak data streaming disabled.", b""
        return 1, f"Unknown command {command}".encode(), b""

    # ------------------------------------------------------------ peaks
    def _accept_stream(self, server: socket.socket) -> None:
        conn = accept(server)
        if conn is None:
            return
        self.streams.append([conn, bytearray()])

    def wavelengths(self) -> np.ndarray:
        """The 9 grating wavelengths now (nm), in the calibration's order."""
        kin, contact = self.world.truth()
        R = kin.R_spatial_body
        fs_body = (R.T @ contact.fs_spatial)[:2]
        ftip_body = (R.T @ contact.ftip_spatial)[:2]
        depth = min(float(contact.depth), self.calibration.distal_from_tip_m - 1e-4)  # the model's valid range
        drift = DRIFT_NM * math.sin(2 * math.pi * self.t / DRIFT_PERIOD_S)
        common = (drift, 0.9 * drift, 0.8 * drift)
        exact = self._inverse(fs_body, ftip_body, max(depth, 0.0), common)
        return exact + WAVELENGTH_NOISE_NM * self.rng.standard_normal(9)

    def frame(self) -> bytes:
        per_channel: list[list[float]] = [[] for _ in range(CHANNELS)]
        slots = sorted(zip(self.calibration.gratings, self.wavelengths().tolist()))
        for (channel, _), wavelength in slots:  # each channel's peaks sorted by index, i.e. by wavelength
            if self.drop_grating is not None and (channel, len(per_channel[channel - 1])) == self.drop_grating:
                continue
            per_channel[channel - 1].append(wavelength)
        counts = [len(c) for c in per_channel]
        length = PEAKS_HEADER.size + 2 * CHANNELS
        seconds = int(self.t)
        header = PEAKS_HEADER.pack(length, 0, 1, 0, self.frame_serial, seconds, int((self.t - seconds) * 1e9))
        peaks = [w for c in per_channel for w in c]
        return header + struct.pack(f"<{CHANNELS}h", *counts) + struct.pack(f"<{len(peaks)}d", *peaks)

    def _trickle(self) -> None:
        for client in list(self.clients):
            if client.out:
                try:
                    sent = client.sock.send(client.out[: self.trickle_bytes])
                    del client.out[:sent]
                except BlockingIOError:
                    pass
                except OSError:
                    self._drop(client)

    def stream(self, t: float, dt: float) -> None:
        self.t = t - self.loop.t0  # the instrument's clock runs on while this process stalls
        if self.trickle_bytes:
            self._trickle()
        if not (self.streaming or self.firmware == "current") or not self.streams:
            return
        self.frame_serial += 1
        content = self.frame()
        message = HEADER.pack(0, 0, 0, len(content)) + content
        for entry in list(self.streams):
            sock, out = entry
            if len(out) < STREAM_BUFFER:  # a client that does not read loses whole frames, never part of one
                out += message
            else:
                self.frames_dropped += 1
            try:
                sent = sock.send(out)
                del out[:sent]
            except BlockingIOError:
                pass
            except OSError:
                self.streams.remove(entry)
                sock.close()
        self.frames_sent += 1

    def _drop_connections(self) -> None:
        for client in list(self.clients):
            self._drop(client)
        for sock, _ in self.streams:
            sock.close()
        self.streams.clear()

    def drop_link(self) -> str:
        """A scripted outage (``EmulatedLab.drop``): powered off; back as a reboot (``restore_link``)."""
        self.power_off()
        return "powered off"

    def restore_link(self) -> str:
        self.power_on()
        return "powered on"

    def power_off(self) -> None:
        """Every connection dropped and both ports closed (a reboot, a cable pulled)."""
        self.loop.call(self._power_off)

    def power_on(self, serial: str | None = None) -> None:
        """Listening again on the same ports (after ``power_off``), possibly as another instrument."""
        self.loop.call(lambda: self._power_on(serial))

    def _power_off(self) -> None:
        self._drop_connections()
        for server in (self.command_server, self.peaks_server):
            self.loop.remove_socket(server)
            server.close()
        self.streaming = False  # (the legacy firmware's setting is lost with the power)
        self.frame_serial = 0

    def _power_on(self, serial: str | None) -> None:
        if serial is not None:
            self.serial = serial
        self.command_server = self._listen(self.host, self.command_port, self._accept_command)
        self.peaks_server = self._listen(self.host, self.peaks_port, self._accept_stream)

    def close(self) -> None:
        self._drop_connections()
        for server in (self.command_server, self.peaks_server):
            self.loop.remove_socket(server)
            server.close()
