"""An emulated Galil DMC-4000-family controller driving the simulated SHER joints.

Real sockets on loopback: a TCP command server and a UDP port on the same port number (as
the controller's port 23). Each TCP connection and each UDP peer takes one of the handles
A-H. The data record (gclib's ``GDataRecord4000`` layout, packed here byte by byte from its
offsets) goes to a UDP handle every ``DR`` samples, or once in reply to ``QR``.

The motion model: per axis a jog profiler (``JG``/``BG``/``ST``/``AB``, ramps at ``AC``/``DC``)
whose reference velocity is handed to the simulated joint velocity loop (``sim.robot``)
every tick; ``SH``/``MO`` servo on/off; limit switches a little beyond the joint limits stop
an axis moving into them (stop code 2 or 3). Nothing stops a jog except these commands, a
limit, or a program: as on the real controller, a host that dies leaves the axes jogging.

Galil's conventions by default, each configurable to the other for the tests:
``switch_bit_active=False``: a limit switch bit of the record reads 1 while the switch is
inactive (``CN -1``, Galil's default; the Optima and DMC-1400 command references, TS; ``MG
_CN0`` answers -1, and 1 with ``switch_bit_active=True``); ``record_velocity_factor=64``: the
record's velocity field is 64 times the counts/s that ``TV`` returns (DMC-40x0 User Manual,
"Notes Regarding Velocity and Torque Information"). ``MG _BN`` answers ``serial``.
``drop_link``/``restore_link`` pull and plug back the Ethernet cable (the controller runs on:
its programs, its watchdog and the motion it was given).

Commands understood (the subset the backend and its tests use; anything else is refused
with ``?`` and ``TC1`` code 1 "Unrecognized command"): ``^R^V``, ``TM?``, ``WH``, ``DR``,
``QR``, ``TC0``/``TC1``, ``JG``, ``BG``, ``ST``, ``AB``, ``AB 1``, ``SH``, ``MO``, ``AC``, ``DC``,
``SP``, ``DL`` (program text up to a backslash), ``XQ #label,thread``, ``HX``, ``MG expr`` (with the
operands ``_BN`` and ``_CN0``) and ``name=expr``. Programs: labels, ``name=expr``, ``WT ms``, ``JP #label[,condition]``,
``ZA expr`` (axis A's user field), ``EN`` and the motion commands above; expressions with
numbers, variables, ``TIME`` (samples), ``+ - * /`` and parentheses evaluated left to right as
Galil does, conditions ``= <> < > <= >=``. Just enough for the backend's heartbeat watchdog.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.hardware_config import GalilConfig
from sim.emulators.loop import EmulatorLoop, accept
from sim.robot import SimRobot

log = logging.getLogger("sher.emulator.galil")

LETTERS = "ABCDEFGH"
ERRORS = {
    1: "Unrecognized command",
    6: "Number out of range",
    7: "Command not valid while running",
    20: "Begin not valid with motor off",
    22: "Begin not valid while running",
    23: "Undefined label",
    25: "Not a UDP handle",
}


class Refused(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(ERRORS[code])
        self.code = code


@dataclass
class Axis:
    servo: bool = False
    jogging: bool = False
    stopping: bool = False
    jog: float = 0.0  # counts/s asked by JG
    v_ref: float = 0.0  # profiled reference velocity, counts/s
    reference: float = 0.0  # counts
    accel: float = 256000.0  # counts/s^2 (AC)
    decel: float = 256000.0  # counts/s^2 (DC)
    stop_code: int = 1
    switches: int = 0
    za: int = 0


@dataclass
class ProgramThread:
    pc: int
    wait_until: float = -math.inf


@dataclass
class Handle:
    letter: str
    tcp: socket.socket | None = None
    udp_peer: tuple | None = None
    buffer: bytearray = field(default_factory=bytearray)
    downloading: bytearray | None = None


_TOKEN = re.compile(r"\s*(\d+\.?\d*|\.\d+|[A-Za-z_][A-Za-z0-9_]*|<>|<=|>=|[-+*/()=<>])")


class EmulatedGalil:
    def __init__(
        self,
        loop: EmulatorLoop,
        robot: SimRobot,
        cfg: GalilConfig,
        model: str = "DMC4060",
        n_axes: int = 6,
        tm_us: float = 1000.0,
        host: str = "127.0.0.1",
        port: int = 0,
        switch_margin: tuple[float, float] = (0.0005, 0.009),  # m, rad beyond the joint limits
        switch_bit_active: bool = False,  # Galil's CN -1: a limit bit reads 1 while its switch is inactive
        record_velocity_factor: float = 64.0,  # the record's velocity field per count/s (TV's unit)
        serial: int = 12345,  # MG _BN
    ) -> None:
        self.loop = loop
        self.robot = robot
        self.cfg = cfg
        self.model = model
        self.n_axes = n_axes
        self.tm_us = tm_us
        self.sample_s = tm_us / 1024.0 * 1e-3
        self.switch_bit_active = switch_bit_active
        self.record_velocity_factor = record_velocity_factor
        self.serial = serial
        self.host = host
        limits = robot.limits
        per_si = np.where(limits.prismatic, 1e3, 180.0 / math.pi)
        self.counts_per_si = np.array(cfg.counts_per_mm_or_deg) * per_si  # the encoders' physical resolution
        self.sign = np.array(cfg.sign, dtype=float)
        self.offset = np.array(cfg.offset_counts, dtype=float)
        margin = np.where(limits.prismatic, switch_margin[0], switch_margin[1])
        self.switch_low = limits.lower - margin
        self.switch_high = limits.upper + margin
        self.joint_of = {axis: j for j, axis in enumerate(cfg.axes)}
        self.axes = {letter: Axis(switches=self._switch_bits(False, False)) for letter in LETTERS[:n_axes]}
        for letter, j in self.joint_of.items():
            if letter not in self.axes:
                raise ValueError(f"the emulated {model} has no axis {letter}")
            self.axes[letter].reference = self._counts(j)
        self.variables: dict[str, float] = {}
        self.inputs = (1 << 80) - 1  # general inputs 1-80, bit n - 1; ASSUMPTION: an open opto input reads 1
        self.analog_counts = [0] * n_axes  # analog input per axis block (set by the lab's handle sensor model) ...
        self.sample_analog: Callable[[], None] | None = None  # ... by this, called for each record it goes into
        self.program: list[str] = []
        self.labels: dict[str, int] = {}
        self.threads: dict[int, ProgramThread] = {}
        self.error_code = 0
        self.amplifier_status = 0
        self.t = 0.0
        self._moving = False
        self.samples = 0
        self._dr: tuple[int, str] | None = None  # (samples between records, handle letter)
        self._next_record = 0
        self.handles: dict[str, Handle] = {}
        # fault injection and counters for the tests
        self.muted = False  # stop answering commands (the connection stays up)
        self.link_up = True  # False: the cable pulled (``drop_link``)
        self.fragment = False  # send replies one byte per segment
        self.drop_next_records = 0
        self.hb_changed_at: float | None = None  # monotonic time of the last change of the host's heartbeat
        self.stopped_at: float | None = None  # monotonic time (tick) the configured axes last came to rest
        self.records_sent = 0
        self.commands_seen: list[str] = []
        self.tcp = self._listen(port)
        self.port = self.tcp.getsockname()[1]
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind((host, self.port))
        self.udp.setblocking(False)
        loop.add_socket(self.udp, self._udp_readable)
        loop.add_tick(self.tick, physics=True)  # the lab adds the world's physics, then ``stream``

    def _switch_bits(self, forward: bool, reverse: bool) -> int:
        """The record's switch bits for the switches' states, in this controller's convention."""
        active = self.switch_bit_active
        return (0x08 if forward == active else 0) | (0x04 if reverse == active else 0)

    # ------------------------------------------------------------ sockets
    def _listen(self, port: int) -> socket.socket:
        tcp = socket.socket()
        tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        tcp.bind((self.host, port))
        tcp.listen(8)
        tcp.setblocking(False)
        self.loop.add_socket(tcp, self._accept)
        return tcp

    def drop_link(self, close_connections: bool = False) -> str:
        """The Ethernet cable pulled: nothing is answered or streamed any more and no connection
        is taken; the open ones stay, silent (``close_connections``: they are closed at once, as
        a switch that resets them would). Programs and motion go on. Returns what was done."""
        self.loop.call(lambda: self._cut(close_connections))
        return "cable pulled" + (", connections closed" if close_connections else "")

    def restore_link(self, serial: int | None = None, restarted: bool = False) -> str:
        """The cable plugged back: the connections of before are gone (the controller timed them
        out), every handle is free, the record stream stopped; connections are taken again.
        ``serial``: it is now another controller; ``restarted``: it was power-cycled meanwhile
        (programs, variables and threads gone, motors off). Returns what was done."""
        self.loop.call(lambda: self._restore(serial, restarted))
        return (
            "cable back" + (f", serial {serial}" if serial is not None else "") + (", restarted" if restarted else "")
        )

    def _cut(self, close_connections: bool) -> None:
        self.link_up = False
        self.loop.remove_socket(self.tcp)
        self.tcp.close()
        if close_connections:
            for handle in list(self.handles.values()):
                if handle.tcp is not None:
                    self._close_handle(handle)

    def _restore(self, serial: int | None, restarted: bool) -> None:
        for handle in list(self.handles.values()):
            self._close_handle(handle)
        self.handles.clear()
        self._dr = None
        if serial is not None:
            self.serial = serial
        if restarted:
            self.threads.clear()
            self.variables.clear()
            self.program, self.labels = [], {}
            for ax in self.axes.values():
                ax.servo = ax.jogging = ax.stopping = False
                ax.v_ref, ax.za = 0.0, 0
        self.tcp = self._listen(self.port)
        self.link_up = True

    def _free_letter(self) -> str | None:
        return next((c for c in LETTERS if c not in self.handles), None)

    def _accept(self) -> None:
        conn = accept(self.tcp)
        if conn is None:
            return
        letter = self._free_letter()
        if letter is None:
            conn.close()
            return
        handle = Handle(letter, tcp=conn)
        self.handles[letter] = handle
        self.loop.add_socket(conn, lambda: self._tcp_readable(handle))

    def _close_handle(self, handle: Handle) -> None:
        if handle.tcp is not None:
            self.loop.remove_socket(handle.tcp)
            handle.tcp.close()
        self.handles.pop(handle.letter, None)
        if self._dr is not None and self._dr[1] == handle.letter:
            self._dr = None

    def _tcp_readable(self, handle: Handle) -> None:
        try:
            data = handle.tcp.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._close_handle(handle)
            return
        if not self.link_up:
            return  # lost on the cable
        handle.buffer += data
        out = self._consume(handle)
        if out and not self.muted:
            self._send_tcp(handle, out)

    def _send_tcp(self, handle: Handle, data: bytes) -> None:
        try:
            if self.fragment:
                for i in range(len(data)):
                    handle.tcp.send(data[i : i + 1])
            else:
                handle.tcp.sendall(data)
        except OSError:
            self._close_handle(handle)

    def _udp_readable(self) -> None:
        try:
            data, peer = self.udp.recvfrom(2048)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # (an ICMP error from a peer gone)
            return
        if not self.link_up:
            return
        handle = next((h for h in self.handles.values() if h.udp_peer == peer), None)
        if handle is None:
            letter = self._free_letter()
            if letter is None:
                return
            handle = Handle(letter, udp_peer=peer)
            self.handles[letter] = handle
        handle.buffer += data
        out = self._consume(handle)
        if out and not self.muted:
            self.udp.sendto(out, peer)

    def _consume(self, handle: Handle) -> bytes:
        """Execute every complete command in the handle's buffer; the bytes to answer."""
        out = bytearray()
        buf = handle.buffer
        while buf:
            if handle.downloading is not None:
                end = buf.find(b"\\")
                if end < 0:
                    handle.downloading += buf
                    buf.clear()
                    break
                handle.downloading += buf[:end]
                del buf[: end + 1]
                self._load_program(handle.downloading.decode("ascii", "replace"))
                handle.downloading = None
                out += b":"
                continue
            ends = [i for i in (buf.find(b"\r"), buf.find(b";")) if i >= 0]
            if not ends:
                break
            end = min(ends)
            text = bytes(buf[:end]).decode("ascii", "replace").strip()
            del buf[: end + 1]
            if not text:
                continue
            out += self._execute_host(handle, text)
        return bytes(out)

    def _execute_host(self, handle: Handle, text: str) -> bytes:
        self.commands_seen.append(text)
        try:
            if text == "DL":
                if self.threads:
                    raise Refused(7)
                handle.downloading = bytearray()
                return b""
            data = self.execute(text, handle)
        except Refused as exc:
            self.error_code = exc.code
            return b"?"
        if isinstance(data, bytes):
            return data + b":"
        return (data + "\r\n:").encode() if data is not None else b":"

    # ------------------------------------------------------------ commands
    def _axis_list(self, arg: str) -> list[str]:
        arg = arg.strip()
        letters = list(arg) if arg else [a for a in self.joint_of]
        if any(a not in self.axes for a in letters):
            raise Refused(1)
        return letters

    def _values(self, arg: str) -> dict[str, float]:
        values = {}
        for i, field_ in enumerate(arg.split(",")):
            if field_.strip():
                if i >= self.n_axes:
                    raise Refused(6)
                values[LETTERS[i]] = self.evaluate(field_)
        return values

    def execute(self, text: str, handle: Handle | None = None):
        """One command (from a host handle or a program thread): reply data, bytes, or None."""
        if text == "\x12\x16":
            return f"{self.model} Rev 1.3a (sher-teleop emulator)"
        name, arg = text[:2], text[2:].strip()
        if "=" in text and not text.startswith(("JP", "MG")):
            var, _, expr = text.partition("=")
            var = var.strip()
            if not re.fullmatch(r"[A-Za-z][A-Za-z0-9]{0,7}", var):
                raise Refused(1)
            value = self.evaluate(expr)
            if var == "hb" and self.variables.get(var) != value:
                self.hb_changed_at = time.monotonic()
            self.variables[var] = value
            return None
        if name == "TM":
            if arg in ("?", ""):
                return f" {self.tm_us:.4f}"
            raise Refused(6)
        if name == "WH":
            return f"IH{handle.letter}" if handle is not None else None
        if name == "TC":
            code = self.error_code
            return f"{code} {ERRORS.get(code, '')}".strip() if arg == "1" else f"{code}"
        if name == "QR":
            return self.record(self.samples)
        if name == "DR":
            parts = [p.strip() for p in arg.split(",")]
            n = int(self.evaluate(parts[0]))
            if n == 0:
                self._dr = None
                return None
            if n < 2 or n > 30000:
                raise Refused(6)
            letter = LETTERS[int(parts[1])] if len(parts) > 1 and parts[1] else (handle.letter if handle else None)
            target = self.handles.get(letter)
            if target is None or target.udp_peer is None:
                raise Refused(25)
            self._dr = (n, letter)
            self._next_record = self.samples + n
            return None
        if name == "JG":
            for letter, v in self._values(arg).items():
                self.axes[letter].jog = v
            return None
        if name in ("AC", "DC", "SP"):
            for letter, v in self._values(arg).items():
                if v <= 0:
                    raise Refused(6)
                if name == "AC":
                    self.axes[letter].accel = v
                elif name == "DC":
                    self.axes[letter].decel = v
            return None
        if name == "BG":
            letters = self._axis_list(arg)
            for letter in letters:
                ax = self.axes[letter]
                if not ax.servo:
                    raise Refused(20)
                if ax.jogging or ax.stopping or ax.v_ref != 0.0:
                    raise Refused(22)
            for letter in letters:
                ax = self.axes[letter]
                ax.jogging, ax.stop_code = True, 0
            return None
        if name == "ST":
            for letter in self._axis_list(arg):
                ax = self.axes[letter]
                if ax.jogging:
                    ax.jogging, ax.stopping = False, True
            return None
        if name == "AB":
            for ax in self.axes.values():
                ax.jogging = ax.stopping = False
                ax.v_ref = 0.0
                ax.stop_code = 6
            if arg != "1":
                self.threads.clear()
            return None
        if name in ("SH", "MO"):
            for letter in self._axis_list(arg):
                ax = self.axes[letter]
                ax.servo = name == "SH"
                if not ax.servo:
                    ax.jogging = ax.stopping = False
                    ax.v_ref = 0.0
                elif letter in self.joint_of:
                    ax.reference = self._counts(self.joint_of[letter])
            return None
        if name == "XQ":
            label, _, thread = arg.partition(",")
            if label.strip() not in self.labels:
                raise Refused(23)
            self.threads[int(thread or 0)] = ProgramThread(self.labels[label.strip()])
            return None
        if name == "HX":
            if arg:
                self.threads.pop(int(arg), None)
            else:
                self.threads.clear()
            return None
        if name == "MG":
            return f" {self.evaluate(arg):.4f}"
        if name == "ZA":
            self.axes["A"].za = int(self.evaluate(arg))
            return None
        raise Refused(1)

    # ------------------------------------------------------------ expressions
    def evaluate(self, text: str) -> float:
        tokens = _TOKEN.findall(text)
        if "".join(tokens).replace(" ", "") != text.replace(" ", ""):
            raise Refused(1)
        value, rest = self._expr(tokens)
        if rest:
            raise Refused(1)
        return value

    def _expr(self, tokens: list[str]) -> tuple[float, list[str]]:
        """Left to right, no precedence (Galil's rule); a unary minus on the first term."""
        value, tokens = self._term(tokens)
        while tokens and tokens[0] in "+-*/":
            op, (rhs, tokens) = tokens[0], self._term(tokens[1:])
            value = {"+": value + rhs, "-": value - rhs, "*": value * rhs}.get(op, value / rhs if rhs else 0.0)
        return value, tokens

    def _term(self, tokens: list[str]) -> tuple[float, list[str]]:
        if not tokens:
            raise Refused(1)
        head, rest = tokens[0], tokens[1:]
        if head == "-":
            value, rest = self._term(rest)
            return -value, rest
        if head == "(":
            value, rest = self._expr(rest)
            if not rest or rest[0] != ")":
                raise Refused(1)
            return value, rest[1:]
        if head[0].isdigit() or head[0] == ".":
            return float(head), rest
        if head == "TIME":
            return float(self.samples), rest
        if head == "_BN":
            return float(self.serial), rest
        if head == "_CN0":
            return (1.0 if self.switch_bit_active else -1.0), rest
        if head in self.variables:
            return self.variables[head], rest
        raise Refused(1)

    def condition(self, text: str) -> bool:
        for op in ("<>", "<=", ">=", "=", "<", ">"):
            left, sep, right = text.partition(op)
            if sep:
                a, b = self.evaluate(left), self.evaluate(right)
                return {"<>": a != b, "<=": a <= b, ">=": a >= b, "=": a == b, "<": a < b, ">": a > b}[op]
        return self.evaluate(text) != 0

    # ------------------------------------------------------------ programs
    def _load_program(self, text: str) -> None:
        statements = []
        for line in text.replace("\n", "\r").split("\r"):
            for part in line.split(";"):
                part = part.strip()
                if part and not part.startswith(("'", "REM", "NO")):
                    statements.append(part)
        self.program = statements
        self.labels = {s.split()[0]: i for i, s in enumerate(statements) if s.startswith("#")}

    def _run_programs(self) -> None:
        for number, thread in list(self.threads.items()):
            budget = 64  # statements per thread per tick
            while budget > 0 and number in self.threads and self.samples >= thread.wait_until:
                budget -= 1
                if thread.pc >= len(self.program):
                    del self.threads[number]
                    break
                statement = self.program[thread.pc]
                thread.pc += 1
                try:
                    self._statement(number, thread, statement)
                except Refused as exc:
                    self.error_code = exc.code
                    log.warning("program thread %d stopped at %r: %s", number, statement, exc)
                    self.threads.pop(number, None)

    def _statement(self, number: int, thread: ProgramThread, s: str) -> None:
        if s.startswith("#"):
            return
        if s == "EN":
            del self.threads[number]
        elif s.startswith("WT"):
            thread.wait_until = self.samples + self.evaluate(s[2:]) * 1e-3 / self.sample_s
        elif s.startswith("JP"):
            label, _, cond = s[2:].strip().partition(",")
            if label.strip() not in self.labels:
                raise Refused(23)
            if not cond or self.condition(cond):
                thread.pc = self.labels[label.strip()]
        else:
            self.execute(s)

    # ------------------------------------------------------------ physics
    def _counts(self, joint: int) -> float:
        return self.offset[joint] + self.sign[joint] * self.robot.q[joint] * self.counts_per_si[joint]

    def tick(self, t: float, dt: float) -> None:
        """Programs, profilers and limit switches for ``dt``; the joint velocity loop's command."""
        self.t += dt
        self.samples = int(self.t / self.sample_s)
        self._run_programs()
        q = self.robot.q
        command = np.zeros(5)
        for letter, ax in self.axes.items():
            target = ax.jog if ax.jogging else 0.0
            rate = ax.accel if abs(target) > abs(ax.v_ref) and target * ax.v_ref >= 0 else ax.decel
            step = rate * dt
            ax.v_ref = target if abs(target - ax.v_ref) <= step else ax.v_ref + math.copysign(step, target - ax.v_ref)
            if ax.stopping and ax.v_ref == 0.0:
                ax.stopping, ax.stop_code = False, 4
            ax.reference += ax.v_ref * dt
            j = self.joint_of.get(letter)
            if j is None:
                ax.switches = self._switch_bits(False, False)  # no switch wired: inactive
                continue
            forward, reverse = bool(q[j] > self.switch_high[j]), bool(q[j] < self.switch_low[j])
            ax.switches = self._switch_bits(forward, reverse)
            direction = ax.v_ref * self.sign[j]
            if (forward and direction > 0) or (reverse and direction < 0):
                ax.jogging = ax.stopping = False
                ax.v_ref = 0.0
                ax.stop_code = 2 if forward else 3
            command[j] = ax.v_ref / (self.sign[j] * self.counts_per_si[j]) if ax.servo else 0.0
        self.robot.command_joint_velocity(command)
        moving = any(self.axes[a].v_ref != 0.0 for a in self.joint_of)
        if self._moving and not moving:
            self.stopped_at = t
        self._moving = moving

    def stream(self, t: float, dt: float) -> None:
        """Send the data records due (after the world advanced)."""
        if self._dr is None or not self.link_up:
            return
        n, letter = self._dr
        handle = self.handles.get(letter)
        if handle is None or handle.udp_peer is None:
            return
        if self._next_record + n <= self.samples:
            # this emulator's loop was late (a stalled PC) and the world advanced in one step: the state of
            # the samples in between is gone, so only the newest record is sent, with the state it holds;
            # records of past sample numbers carrying the present state would be false (a real controller
            # samples each in time), and their receiver counts the missing ones as lost
            self._next_record += n * ((self.samples - self._next_record) // n)
        while self._next_record <= self.samples:
            sample = self._next_record
            self._next_record += n
            if self.drop_next_records > 0:
                self.drop_next_records -= 1
                continue
            try:
                self.udp.sendto(self.record(sample), handle.udp_peer)
                self.records_sent += 1
            except OSError:
                return

    def record(self, sample: int) -> bytes:
        """The data record now, packed at gclib_record.h's byte offsets."""
        if self.sample_analog is not None:
            self.sample_analog()
        size = 82 + 36 * self.n_axes
        data = bytearray(size)
        data[0] = 0x87  # I, T and S blocks present
        data[1] = (1 << self.n_axes) - 1
        struct.pack_into("<H", data, 2, size)
        struct.pack_into("<H", data, 4, sample % 65536)
        data[6:16] = self.inputs.to_bytes(10, "little")
        data[50] = self.error_code
        data[51] = sum(1 << n for n in self.threads if n < 8)
        struct.pack_into("<I", data, 52, self.amplifier_status)
        for i, (letter, ax) in enumerate(self.axes.items()):
            base = 82 + 36 * i
            j = self.joint_of.get(letter)
            position = round(self._counts(j)) if j is not None else 0
            counts_s = self.sign[j] * self.robot.v[j] * self.counts_per_si[j] if j is not None else 0.0
            velocity = round(self.record_velocity_factor * counts_s)
            moving = ax.jogging or ax.stopping or ax.v_ref != 0.0
            status = (0x8000 if moving else 0) | (0 if ax.servo else 0x0001)
            struct.pack_into("<H", data, base, status)
            data[base + 2] = ax.switches
            data[base + 3] = ax.stop_code
            struct.pack_into("<i", data, base + 4, round(ax.reference))
            struct.pack_into("<i", data, base + 8, position)
            struct.pack_into("<i", data, base + 12, round(ax.reference) - position)
            struct.pack_into("<i", data, base + 20, velocity)
            struct.pack_into("<H", data, base + 28, self.analog_counts[i])
            struct.pack_into("<i", data, base + 32, ax.za)
        return bytes(data)

    # ------------------------------------------------------------ for the tests
    def set_input(self, n: int, level: bool) -> None:
        """General input ``n`` (1-80) reads ``level`` from the next record on (a switch wired to it)."""
        bit = 1 << (n - 1)
        self.inputs = self.inputs | bit if level else self.inputs & ~bit

    def axis_speeds(self) -> dict[str, float]:
        """Profiled reference velocity per configured axis (counts/s)."""
        return {a: self.axes[a].v_ref for a in self.joint_of}

    def close(self) -> None:
        for handle in list(self.handles.values()):
            self._close_handle(handle)
        for sock in (self.tcp, self.udp):
            self.loop.remove_socket(sock)
            sock.close()
