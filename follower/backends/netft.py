"""The handle's Nano17 through an ATI Net F/T box (RDT over UDP): the follower's ``HandleSensorBackend``.

RDT (ATI's Raw Data Transfer), big-endian: a request is ``!HHI`` (header 0x1234, command,
sample count; 0 = forever), commands 0x0002 start streaming, 0x0000 stop, 0x0042 set the
box's software bias. Each record is 36 bytes ``!IIIiiiiii``: RDT sequence, F/T sequence,
status, then Fx, Fy, Fz, Tx, Ty, Tz in counts; force = counts / ``counts_per_force``
(``cfgcpf`` of the box's ``/netftapi2.xml``), torque = counts / ``counts_per_torque``
(``cfgcpt``). The wrench is turned from the sensor's frame into {B} by ``rotation_rpy_deg``.

``connect`` biases the box (``bias_at_start``: hand off the handle), starts the stream and
waits for a record with status 0. ``fault()``: a non-zero status word, a stale stream.
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time

import numpy as np
import pinocchio as pin

from common.errors import SherTeleopError
from common.hardware_config import NetFtConfig
from common.readings import WrenchReading

log = logging.getLogger("sher.netft")

REQUEST = struct.Struct("!HHI")
RECORD = struct.Struct("!IIIiiiiii")
RDT_HEADER = 0x1234
CMD_STOP, CMD_START, CMD_BIAS = 0x0000, 0x0002, 0x0042


class NetFtError(SherTeleopError):
    """The Net F/T did not stream, or reported an error in its status word."""


def parse_rdt(data: bytes) -> tuple[int, int, int, np.ndarray]:
    """(RDT sequence, F/T sequence, status, 6 counts) of one record."""
    if len(data) != RECORD.size:
        raise NetFtError(f"RDT record of {len(data)} bytes (36 expected).")
    rdt_seq, ft_seq, status, *counts = RECORD.unpack(data)
    return rdt_seq, ft_seq, status, np.array(counts, dtype=float)


class NetFtHandle:
    name = "netft"

    def __init__(self, cfg: NetFtConfig, clock=time.monotonic) -> None:
        self.cfg = cfg
        self.clock = clock
        R = pin.rpy.rpyToMatrix(*np.radians(cfg.rotation_rpy_deg))
        self.R_body_sensor = R
        self.scale = np.array([1.0 / cfg.counts_per_force] * 3 + [1.0 / cfg.counts_per_torque] * 3)
        self.sock: socket.socket | None = None
        self._rx: threading.Thread | None = None
        self._stop = threading.Event()
        self._newest: tuple[float, np.ndarray, int] | None = None  # (arrival, counts, status)
        self.records = 0
        self.records_lost = 0
        self._fault: str | None = None
        self._since: float | None = None

    def connect(self) -> None:
        cfg = self.cfg
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.connect((cfg.address, cfg.port))
        sock.settimeout(0.1)
        self.sock = sock
        deadline = self.clock() + cfg.connect_timeout_s
        try:
            self._stop.clear()
            self._rx = threading.Thread(target=self._receive, name="netft-rdt", daemon=True)
            self._rx.start()
            last_request = -1.0
            while self._newest is None or self.records < cfg.bias_samples:
                if self._newest is None and self.clock() - last_request > 0.1:  # UDP: ask again until it streams
                    last_request = self.clock()
                    try:
                        if cfg.bias_at_start:
                            sock.send(REQUEST.pack(RDT_HEADER, CMD_BIAS, 0))
                        sock.send(REQUEST.pack(RDT_HEADER, CMD_START, 0))
                    except OSError:
                        pass  # nothing listens yet
                if self.clock() > deadline:
                    raise NetFtError(
                        f"{self.records} RDT records from the Net F/T at {cfg.address}:{cfg.port} within "
                        f"{cfg.connect_timeout_s:g} s ({cfg.bias_samples} needed); check the address and that "
                        "RDT is enabled on the box."
                    )
                time.sleep(0.002)
            if self._newest[2] != 0:
                raise NetFtError(f"the Net F/T reports status 0x{self._newest[2]:08x} (see its web page).")
        except Exception:
            self.close()
            raise
        log.info("Net F/T connected at %s:%d (biased: %s)", cfg.address, cfg.port, cfg.bias_at_start)

    def _receive(self) -> None:
        previous = None
        while not self._stop.is_set():
            try:
                data = self.sock.recv(512)
            except TimeoutError:
                continue
            except ConnectionRefusedError:  # nothing listens (yet): the connect timeout says so
                time.sleep(0.01)
                continue
            except OSError:
                return
            t = self.clock()
            try:
                rdt_seq, _, status, counts = parse_rdt(data)
            except NetFtError:
                continue
            if previous is not None:
                self.records_lost += max(rdt_seq - previous - 1, 0)
            previous = rdt_seq
            self.records += 1
            self._newest = (t, counts, status)

    def sync(self, t: float) -> None:
        if self._fault is not None or self._newest is None:
            return
        arrival, _, status = self._newest
        if self._since is None:
            self._since = t  # ages count from the first cycle (the node's start-up may pause the process)
        arrival = max(arrival, self._since)
        if status != 0:
            self._fault = f"the Net F/T reports status 0x{status:08x} (saturation or a gauge fault)"
        elif t - arrival > self.cfg.stale_ms * 1e-3:
            self._fault = f"no RDT record for {1e3 * (t - arrival):.0f} ms (hardware.netft.stale_ms)"
        if self._fault is not None:
            log.error("Net F/T fault: %s", self._fault)

    def fault(self) -> str | None:
        return self._fault

    def read_wrench(self) -> WrenchReading:
        t, counts, _ = self._newest
        w = counts * self.scale
        R = self.R_body_sensor
        return WrenchReading(t=t, wrench_body=np.concatenate([R @ w[:3], R @ w[3:]]))

    def close(self) -> None:
        self._stop.set()
        if self.sock is not None:
            try:
                self.sock.send(REQUEST.pack(RDT_HEADER, CMD_STOP, 0))
            except OSError:
                pass
        if self._rx is not None:
            self._rx.join(1.0)
            self._rx = None
        if self.sock is not None:
            self.sock.close()
            self.sock = None
