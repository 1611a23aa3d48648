"""SHER's joints on a Galil DMC-4000-family controller: the follower's ``RobotBackend``.

At ``connect``: the model (``^R^V``) must be of the DMC-4000 family; a UDP handle is opened
(``WH`` names it) and the data record is streamed to it with ``DR``; the first record must
hold every configured axis. Then the controller-side heartbeat watchdog (``WATCHDOG_PROGRAM``)
is downloaded and started in thread 1, and motion is enabled (``SH``) only once its loop
counter is seen advancing in the record's ``ZA`` field of axis A.

Per cycle, ``command_joint_velocity`` sends one line and never waits for it: the heartbeat
``hb=<n>``, then ``JG`` with the jog speeds (plus ``BG`` when the axes are not jogging yet),
or ``ST`` when the command is exactly zero (hold). The replies of a line are read at the
next cycle (the controller answers within a cycle): a refusal (``?``, with ``TC1``'s code) or
no reply within ``reply_timeout_ms`` faults the backend. Positions and velocities come from
the streamed record, stamped with their arrival time; limit switches and limit stop codes,
off-on-error stops, motors found off, amplifier faults, a tripped or dead watchdog, a stale
record stream and a broken connection are faults (``fault()`` names the first one). On a
fault and at ``close`` the backend sends ``AB 1`` (abort motion, not the programs) and
``MO`` (motors off).

If this process stops (crash, SIGSTOP, a stalled loop, a cut cable) the heartbeat stops
changing and the controller's own program aborts the motion within ``watchdog_ms``.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time
from pathlib import Path

import numpy as np

from common.hardware_config import GalilConfig
from common.kinematics import JOINT_NAMES, JointLimits
from common.readings import JointReading
from follower.backends.galil_protocol import (
    AXIS_LETTERS,
    STATUS_MOTOR_OFF,
    STATUS_MOVING,
    STOP_FORWARD_LIMIT,
    STOP_OFF_ON_ERROR,
    STOP_REVERSE_LIMIT,
    SWITCH_FORWARD,
    SWITCH_REVERSE,
    CommandChannel,
    DataRecord,
    GalilError,
    RecordClock,
    amplifier_faults,
    parse_record,
)
from follower.backends.stamps import ClockPair

log = logging.getLogger("sher.galil")

FAMILY = re.compile(r"DMC\s*-?\s*(40|41|42|500)\d*")
HEARTBEAT_WRAP = 1_000_000
SETUP_REPLY_S = 1.0  # replies during connect and close
WATCHDOG_ALIVE_S = 0.1  # the watchdog's loop counter must advance at least this often (or twice its timeout)
WATCHDOG_PROGRAM = """\
#SHERWD
wdn=0
wdold=hb
wdt0=TIME
ZA 0
#SHERWL
WT 2
wdn=wdn+1
JP #SHERWC,wdn<1000000
wdn=1
#SHERWC
JP #SHERWF,hb<>wdold
JP #SHERWF,wdarm=0
JP #SHERWT,(TIME-wdt0)>wdlim
ZA wdn
JP #SHERWL
#SHERWF
wdold=hb
wdt0=TIME
ZA wdn
JP #SHERWL
#SHERWT
AB 1
ZA -1
#SHERWH
WT 100
JP #SHERWH
EN
"""
"""The controller-side heartbeat watchdog, run in thread 1. Every 2 ms it compares the
host's heartbeat variable ``hb`` with the last value seen; once armed (``wdarm=1``, sent
with the first cycle's command, before any jog can begin) it aborts the motion (``AB 1``) if
``hb`` has not changed for ``wdlim`` samples, reports -1 in ``ZA`` of axis A and stays there
(a new ``connect`` downloads and starts it anew). While armed, ``ZA`` of axis A
carries its loop counter, so the host sees in every data record that it runs."""


REFUSED_RUN_MAX = 50  # records in a row older than the last taken: a counter that went back, not reordering


def _monotonic_raw() -> float:
    return time.clock_gettime(time.CLOCK_MONOTONIC_RAW)


class GalilRobot:
    """``RobotBackend`` over a Galil controller (see the module docstring)."""

    name = "galil"

    def __init__(self, cfg: GalilConfig, limits: JointLimits, clock=time.monotonic, raw_clock=None) -> None:
        """``raw_clock``: what records are timed on (default CLOCK_MONOTONIC_RAW with the default
        ``clock``, else ``clock`` itself)."""
        self.cfg = cfg
        self.limits = limits
        self.clock = clock
        self.command_timeout_s = cfg.watchdog_ms * 1e-3  # the controller-side watchdog aborts the jog then
        # records are timed on a clock NTP does not slew (the monotonic clock may run 500 ppm off
        # while the controller's crystal does not), then placed on ``clock`` by their age
        if raw_clock is None:
            raw_clock = _monotonic_raw if clock is time.monotonic else clock
        self._raw_clock = raw_clock
        self._clocks = ClockPair(clock, self._raw_clock)
        self.axes = cfg.axes
        per_si = np.where(limits.prismatic, 1e3, 180.0 / math.pi)  # mm per m, deg per rad
        self.counts_per_si = np.array(cfg.counts_per_mm_or_deg) * per_si  # counts per m or rad
        self.sign = np.array(cfg.sign, dtype=float)
        self.offset = np.array(cfg.offset_counts, dtype=float)
        self._scale = self.sign / self.counts_per_si  # SI per count, signed
        self.channel = CommandChannel(cfg.address, cfg.port, cfg.reply_timeout_ms * 1e-3)
        self.model = ""
        self.sample_s = 0.0
        self.record_samples = 0
        self.handle = ""
        self._udp: socket.socket | None = None
        self._rx: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._newest: tuple[float, DataRecord] | None = None  # (sample time, record): replaced whole
        self.records = 0
        self.records_lost = 0
        self.records_bad = 0
        self.records_late = 0
        self._refused_run = 0  # consecutive records refused as duplicates or older than the last taken
        self._heartbeat = 0
        self._jogging = False
        self._enabled = False
        self._armed = False
        self._since: float | None = None
        self._fault: str | None = None
        self._wd_seen: tuple[int, float] | None = None  # (counter, time first seen)
        self._zero = np.zeros(5)

    # ------------------------------------------------------------ lifecycle
    def connect(self) -> None:
        """Connect, check, start the record stream and the watchdog, enable the motors.
        Raises ``GalilError`` with what is missing or wrong; motion stays disabled then."""
        cfg = self.cfg
        deadline = self.clock() + cfg.connect_timeout_s
        self.channel.connect(cfg.connect_timeout_s)
        try:
            self._check_model()
            self.sample_s = float(self._setup("TM?")) / 1024.0 * 1e-3  # gclib: TM / 1024 ms per sample
            if not 1e-5 < self.sample_s < 1e-2:
                raise GalilError(f"the Galil's sample time TM = {1024e3 * self.sample_s:g} us is implausible.")
            self._open_record_stream(deadline)
            self._start_watchdog(deadline)
            self._enable(deadline)
        except Exception:
            self._shutdown_stream()
            self.channel.close()
            raise
        log.info(
            "Galil %s connected: axes %s, record every %.2f ms on handle %s, watchdog %g ms running",
            self.model, self.axes, 1e3 * self.record_samples * self.sample_s, self.handle, cfg.watchdog_ms,
        )  # fmt: skip

    def _setup(self, command: str) -> str:
        """A command of the start-up sequence (a longer timeout than a cycle's reply)."""
        return self.channel.command(command, SETUP_REPLY_S)

    def _check_model(self) -> None:
        revision = self._setup("\x12\x16")
        match = FAMILY.search(revision)
        if match is None and re.search(r"DMC\s*-?\s*3\d{4}", revision):
            raise GalilError(
                f"the controller says it is {revision.strip()!r}: a DMC-30000-series controller drives one axis, and "
                "SHER 2.1 has five joints on one controller. Use a DMC-40x0, 41x3, 42x0 or 500x0 with at least five "
                "axes (this backend reads their data record, gclib's GDataRecord4000)."
            )
        if match is None:
            raise GalilError(
                f"the controller says it is {revision.strip()!r}; this backend reads the data record of the "
                "DMC-40x0, 41x3, 42x0 and 500x0 only (gclib's GDataRecord4000)."
            )
        self.model = match.group(0).replace(" ", "").replace("-", "")
        self._min_record_samples = 8 if match.group(1) == "41" else 2  # gclib GRecordRate's lowest DR

    def _open_record_stream(self, deadline: float) -> None:
        cfg = self.cfg
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.connect((cfg.address, cfg.port))
        udp.settimeout(max(deadline - self.clock(), 0.05))
        self._udp = udp
        try:
            udp.send(b"WH\r")
            reply = udp.recv(512).decode("ascii", "replace")
        except OSError as exc:
            raise GalilError(
                f"no answer to WH on a UDP handle of the Galil at {cfg.address}:{cfg.port} ({exc})."
            ) from exc
        match = re.search(r"IH([A-H])", reply)
        if match is None:
            raise GalilError(f"the Galil's answer to WH on UDP was {reply!r}, not a handle (IHA-IHH).")
        self.handle = match.group(1)
        samples = max(self._min_record_samples, round(cfg.record_period_ms * 1e-3 / self.sample_s))
        self.record_samples = samples
        self._setup(f"DR {samples},{AXIS_LETTERS.index(self.handle)}")
        self._rx_stop.clear()
        self._rx = threading.Thread(target=self._receive, name="galil-dr", daemon=True)
        self._rx.start()
        first = self._wait(lambda: self._newest is not None, deadline)
        if not first:
            raise GalilError(
                f"no data record arrived on UDP handle {self.handle} within {cfg.connect_timeout_s:g} s of DR "
                f"{samples},{AXIS_LETTERS.index(self.handle)}; check that UDP from the controller reaches this PC."
            )
        record = self._newest[1]
        missing = [a for a in self.axes if a not in record.axes]
        if missing:
            raise GalilError(
                f"the {self.model} reports axes {''.join(record.axes)}; hardware.galil.axes = {self.axes!r} "
                f"needs {''.join(missing)} as well."
            )

    def _program(self) -> str:
        text = ""
        if self.cfg.program_file:
            path = Path(self.cfg.program_file)
            try:
                text = path.read_text()
            except OSError as exc:
                raise GalilError(f"hardware.galil.program_file {path}: {exc}") from exc
            if "#SHERWD" in text:
                raise GalilError(f"{path} already holds a #SHERWD label; the watchdog program is appended to it.")
            text = text.rstrip() + "\n"
        return text + WATCHDOG_PROGRAM

    def _start_watchdog(self, deadline: float) -> None:
        cfg = self.cfg
        lines = [line.strip() for line in self._program().splitlines() if line.strip()]
        self._setup("HX")  # halt programs: a watchdog of an earlier session; DL is refused while running
        self.channel.download(lines)
        limit = math.ceil(cfg.watchdog_ms * 1e-3 / self.sample_s)
        self._heartbeat = 1
        self._setup(f"wdlim={limit}")
        self._setup("wdarm=0")
        self._setup(f"hb={self._heartbeat}")
        self._wd_last = self._newest[1].axes["A"].variable
        self._wd_count_changes = 0
        self._setup("XQ #SHERWD,1")

        def advancing() -> bool:
            self._beat()
            return self._wd_count_changes >= 2 and self._newest[1].axes["A"].variable > 0

        if not self._wait(advancing, min(deadline, self.clock() + max(1.0, 20 * cfg.watchdog_ms * 1e-3))):
            raise GalilError(
                "the heartbeat watchdog program did not start on the controller (its loop counter in ZA of axis A "
                "did not advance); motion stays disabled. Check that the program downloaded (DL) and runs (XQ)."
            )

    def _beat(self) -> None:
        """While waiting at start: keep the heartbeat changing, and count the watchdog's loops."""
        self._heartbeat = self._heartbeat % HEARTBEAT_WRAP + 1
        try:
            self._setup(f"hb={self._heartbeat}")
        except GalilError:
            pass
        if self._newest is not None:
            value = self._newest[1].axes["A"].variable
            if value != self._wd_last and value > 0:
                self._wd_last = value
                self._wd_count_changes += 1

    def _enable(self, deadline: float) -> None:
        cfg = self.cfg
        accel = (
            np.array(cfg.accel_mm_s2_or_deg_s2)
            * self.counts_per_si
            / np.where(self.limits.prismatic, 1e3, 180.0 / math.pi)
        )  # counts/s^2
        values = self._axis_fields(np.round(accel).astype(int).tolist())
        self._setup(f"AC {values}")
        self._setup(f"DC {values}")
        self._setup(f"SH {self.axes}")
        t_sent = self.clock()

        def motors_on() -> bool:
            self._beat()
            arrival, record = self._newest
            return arrival > t_sent and all(not record.axes[a].status & STATUS_MOTOR_OFF for a in self.axes)

        if not self._wait(motors_on, deadline):
            raise GalilError(f"the motors of axes {self.axes} did not turn on after SH; check the amplifiers and ELO.")
        self._enabled = True
        self._wd_seen = None

    def close(self) -> None:
        """Abort motion and turn the motors off, stop the record stream, close the sockets."""
        if self.channel.sock is not None:
            try:
                self.channel.collect()
            except GalilError:
                pass
            try:
                self._setup("AB 1")
                self._setup(f"MO {self.axes}")
                self._setup(f"DR 0,{AXIS_LETTERS.index(self.handle)}" if self.handle else "DR 0")
            except GalilError as exc:
                log.warning("could not stop the Galil cleanly: %s", exc)
        self._enabled = False
        self._shutdown_stream()
        self.channel.close()

    def _shutdown_stream(self) -> None:
        self._rx_stop.set()
        if self._rx is not None:
            self._rx.join(1.0)
            self._rx = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    def _wait(self, predicate, deadline: float) -> bool:
        while self.clock() < deadline:
            if predicate():
                return True
            time.sleep(0.002)
        return bool(predicate())

    # ------------------------------------------------------------ record stream
    def _receive(self) -> None:
        udp = self._udp
        udp.settimeout(0.1)
        clock = RecordClock(self.sample_s)
        while not self._rx_stop.is_set():
            try:
                data = udp.recv(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            t, t_raw = self._clocks.read()  # one instant on both clocks, whatever preempts this thread
            try:
                record = parse_record(data)
            except GalilError as exc:
                self.records_bad += 1
                if self.records_bad == 1:
                    log.warning("dropped a data record: %s", exc)
                continue
            taken = clock.take(record.sample, t_raw)
            if taken is None:
                self.records_late += 1  # a duplicate, or overtaken on the way by a newer record
                self._refused_run += 1
                continue
            self._refused_run = 0
            stamp_raw, step = taken
            stamp = t - (t_raw - stamp_raw)  # the record's age, on the node's clock
            if step and self.record_samples:
                self.records_lost += max(round(step / self.record_samples) - 1, 0)
            self.records += 1
            self._newest = (stamp, record)

    # ------------------------------------------------------------ per cycle
    def _axis_fields(self, values_per_joint: list) -> str:
        """``v_x,v_y,,v_z,...``: one field per axis letter from A to the last configured axis."""
        last = max(AXIS_LETTERS.index(a) for a in self.axes)
        fields = [""] * (last + 1)
        for joint, axis in enumerate(self.axes):
            fields[AXIS_LETTERS.index(axis)] = str(values_per_joint[joint])
        return ",".join(fields)

    def read_joints(self) -> JointReading:
        t, record = self._newest
        counts = np.array([record.axes[a].position for a in self.axes], dtype=float)
        velocity = np.array([record.axes[a].velocity for a in self.axes], dtype=float)
        q = (counts - self.offset) * self._scale
        q_dot = velocity * (self.cfg.record_velocity_scale * self._scale)
        return JointReading(t=t, q=q, q_dot=q_dot)

    def pedal(self) -> bool:
        """The operator-present pedal on general input ``pedal_input``, from the newest data
        record: released without a pedal, a record, or a fresh one (``record_timeout_ms``), and
        in fault."""
        cfg, newest = self.cfg, self._newest
        if cfg.pedal_input == 0 or newest is None or self._fault is not None:
            return False
        arrival, record = newest
        if self.clock() - arrival > cfg.record_timeout_ms * 1e-3:
            return False
        level = bool(record.inputs >> (cfg.pedal_input - 1) & 1)
        return level != cfg.pedal_active_low

    def fault(self) -> str | None:
        """The first fault seen (latched until a new ``connect``), or None."""
        return self._fault

    def sync(self, t: float) -> None:
        """Check the newest record at node time ``t``; a fault aborts the motion."""
        if self._fault is not None or not self._enabled:
            return
        reason = self._check(t)
        if reason is not None:
            self._fail(reason)

    def _check(self, t: float) -> str | None:
        if self._refused_run >= REFUSED_RUN_MAX:
            return (f"{self._refused_run} Galil data records in a row numbered before the last one taken: the "
                    "controller's sample counter went back (a reset?); reconnect")  # fmt: skip
        arrival, record = self._newest
        if self._since is None:
            self._since = t  # ages count from the first cycle (the node's start-up may pause the process)
        age = t - max(arrival, self._since)
        if age > self.cfg.record_timeout_ms * 1e-3:
            return f"no Galil data record for {1e3 * age:.0f} ms (hardware.galil.record_timeout_ms)"
        watchdog = record.axes["A"].variable
        if watchdog < 0:
            return "the controller's watchdog aborted the motion (no heartbeat within hardware.galil.watchdog_ms)"
        if self._wd_seen is None or self._wd_seen[0] != watchdog:
            self._wd_seen = (watchdog, arrival)
        elif arrival - self._wd_seen[1] > max(WATCHDOG_ALIVE_S, 2e-3 * self.cfg.watchdog_ms):
            return f"the controller's watchdog program stopped running (ZA of axis A frozen at {watchdog})"
        for joint, axis in zip(JOINT_NAMES, self.axes):
            a = record.axes[axis]
            where = f"joint {joint} (axis {axis})"
            active = (a.switches & SWITCH_FORWARD, a.switches & SWITCH_REVERSE)
            if not self.cfg.switch_bit_active:
                active = (not active[0], not active[1])
            if active[0] or a.stop_code == STOP_FORWARD_LIMIT:
                return f"{where} at its forward limit (switch or FL)"
            if active[1] or a.stop_code == STOP_REVERSE_LIMIT:
                return f"{where} at its reverse limit (switch or BL)"
            if a.stop_code == STOP_OFF_ON_ERROR:
                return f"{where} stopped by off-on-error (position error or amplifier fault)"
            if a.status & STATUS_MOTOR_OFF:
                return f"the motor of {where} is off"
        amp = amplifier_faults(record.amplifier_status, self.axes)
        if amp:
            return "; ".join(amp)
        return None

    def _fail(self, reason: str) -> None:
        self._fault = reason
        self._jogging = False
        log.error("Galil fault: %s; aborting motion (AB 1) and turning the motors off (MO)", reason)
        try:
            self.channel.collect(0.005)
        except GalilError:
            pass
        try:
            self.channel.send(["AB 1", f"MO {self.axes}"])
            self.channel.collect()
        except GalilError as exc:
            log.error("could not send AB 1 / MO to the Galil: %s (the controller's watchdog stops it)", exc)

    def command_joint_velocity(self, q_dot: np.ndarray) -> np.ndarray:
        """Send the jog speeds (counts/s) with the heartbeat; returns what was applied (SI)."""
        if self._fault is not None or not self._enabled:
            return self._zero
        try:
            self.channel.poll()  # the replies received so far; never waits
        except GalilError as exc:
            self._fail(str(exc))
            return self._zero
        self._heartbeat = self._heartbeat % HEARTBEAT_WRAP + 1
        commands = [f"hb={self._heartbeat}"]
        if not self._armed:  # the first cycle arms the controller's watchdog, before any jog
            commands.append("wdarm=1")
            self._armed = True
        q_dot = np.asarray(q_dot, dtype=float)
        applied = self._zero
        if not np.isfinite(q_dot).all():
            q_dot = self._zero
        if not q_dot.any():  # exactly zero: hold
            if self._jogging:
                commands.append(f"ST {self.axes}")
                self._jogging = False
        else:
            clipped = np.clip(q_dot, -self.limits.velocity, self.limits.velocity)
            counts = np.round(clipped / self._scale)  # counts/s, signed by the encoder direction
            record = self._newest[1]
            moving = any(record.axes[a].status & STATUS_MOVING for a in self.axes)
            if self._jogging:
                commands.append(f"JG {self._axis_fields(counts.astype(int).tolist())}")
                applied = counts * self._scale
            elif not moving:  # BG only once the axes stopped (BG while running is refused)
                commands.append(f"JG {self._axis_fields(counts.astype(int).tolist())}")
                commands.append(f"BG {self.axes}")
                self._jogging = True
                applied = counts * self._scale
        try:
            self.channel.send(commands)
        except GalilError as exc:
            self._fail(str(exc))
            return self._zero
        return applied
