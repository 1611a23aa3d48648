"""The recording format: one CSV row per follower sample, with the newest leader fields.

Columns are SI with the unit in the name (``tip_x_m``, ``fs_x_N``); booleans are 0/1, a
missing value is an empty cell, so MATLAB ``readtable`` and pandas ``read_csv`` load a file
as is. The same code writes the live recordings of ``sher-teleop record`` and the
per-trial recordings of the study, and ``load`` reads both back for ``analyze``.

Writing is crash-safe: the header goes to the operating system at once, whole rows
only after, and ``RowWriter`` hands what it holds to the operating system at least every
``flush_s`` (50 ms by default). A killed writer process therefore leaves a file that parses,
complete up to at most the last ``flush_s`` plus one row being written.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from common.errors import SherTeleopError
from common.messages import FollowerMeasured, LeaderMeasured, ServoCr

AXES3 = ("x", "y", "z")
JOINTS = (("x", "m"), ("y", "m"), ("z", "m"), ("rot", "rad"), ("tilt", "rad"))
WRENCH = (("fx", "N"), ("fy", "N"), ("fz", "N"), ("tx", "Nm"), ("ty", "Nm"), ("tz", "Nm"))

COLUMNS: tuple[str, ...] = (
    "t_s",  # follower monotonic clock
    "seq",
    "trial",
    "mode",
    "state",
    *(f"q_{j}_{u}" for j, u in JOINTS),
    *(f"qdot_{j}_{u}_s" for j, u in JOINTS),
    *(f"tip_{a}_m" for a in AXES3),
    *(f"rot_{a}_rad" for a in AXES3),
    "fs_x_N",
    "fs_y_N",
    "fs_norm_N",
    "ftip_N",
    "depth_m",
    *(f"handle_{c}_{u}" for c, u in WRENCH),
    "adaptive_x",
    "adaptive_y",
    "fdes_x_N",
    "fdes_y_N",
    "alpha_x_m_per_N",
    "alpha_y_m_per_N",
    "rejected",
    "servo_lost",
    "cycle_time_s",
    "deadline_misses",
    "fault",
    # the newest servo_cr taken before this follower sample
    "leader_id",
    "leader_epoch",
    "leader_seq",
    "leader_t_s",
    "leader_engaged",
    "scale",
    *(f"dp_{a}_m" for a in AXES3),
    *(f"cp_{a}_m" for a in AXES3),
    *(f"cr_{a}_rad" for a in AXES3),
    # the newest leader/measured
    "clutch",
    *(f"haptic_{a}_N" for a in AXES3),
    "rtt_p50_s",
    "one_way_p50_s",
)
TEXT_COLUMNS = frozenset({"trial", "mode", "state", "fault", "leader_id"})
N_FOLLOWER = COLUMNS.index("leader_id")
N_SERVO = COLUMNS.index("clutch") - N_FOLLOWER


def _ms_to_s(x: float) -> float | str:
    return x / 1e3 if math.isfinite(x) else ""


def _cells(value, n: int):
    """A reading's field, or ``n`` empty cells when it was null (refused that cycle)."""
    if value is None:
        return ("",) * n
    return value if isinstance(value, tuple) else (value,)


def follower_cells(m: FollowerMeasured, trial: str) -> list:
    return [
        m.t / 1e9, m.seq, trial, m.mode, m.state, *_cells(m.q, 5), *m.q_dot, *_cells(m.tip, 3), *_cells(m.rot, 3),
        *_cells(m.fs, 2), *_cells(m.fs_norm, 1), *_cells(m.ftip, 1), *_cells(m.depth, 1), *_cells(m.wrench, 6),
        int(m.adaptive[0]), int(m.adaptive[1]), *m.f_des, *m.alpha, m.rejected, m.lost,
        m.cycle_us / 1e6, m.misses, m.fault or "",
    ]  # fmt: skip


def servo_cells(s: ServoCr | None) -> list:
    if s is None:
        return [""] * N_SERVO
    return [s.leader, s.epoch, s.seq, s.t / 1e9, int(s.engaged), s.scale, *s.dp, *s.cp, *s.cr]


def leader_cells(lm: LeaderMeasured | None) -> list:
    if lm is None:
        return [""] * (len(COLUMNS) - COLUMNS.index("clutch"))
    return [int(lm.clutch), *lm.haptic, _ms_to_s(lm.latency.rtt_p50), _ms_to_s(lm.latency.one_way_p50)]


def row(m: FollowerMeasured, servo: ServoCr | None, lm: LeaderMeasured | None, trial: str = "") -> list:
    return follower_cells(m, trial) + servo_cells(servo) + leader_cells(lm)


class RowWriter:
    """Appends rows to a CSV file crash-safely (see the module docstring)."""

    def __init__(self, path: str | Path, flush_s: float = 0.05, clock=time.monotonic) -> None:
        self.path = Path(path)
        if self.path.parent and not self.path.parent.is_dir():
            raise SherTeleopError(f"cannot write {self.path}: the directory {self.path.parent} does not exist.")
        try:
            self._file = open(self.path, "w", newline="", encoding="utf-8", buffering=1 << 16)
        except OSError as exc:
            raise SherTeleopError(f"cannot write {self.path}: {exc.strerror}.") from exc
        self._buffer = io.StringIO()
        self._csv = csv.writer(self._buffer, lineterminator="\n")
        self.flush_s = flush_s
        self._clock = clock
        self.rows = 0
        self._csv.writerow(COLUMNS)
        self._last_flush = -math.inf
        self.flush()

    def write(self, cells: Iterable) -> None:
        # csv writes floats (numpy's too) with repr, which round-trips exactly; NaN (x != x) is a missing value
        self._csv.writerow([x if x == x else "" for x in cells])
        self.rows += 1
        if self._clock() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Hand every complete row to the operating system (survives a SIGKILL of this process)."""
        text = self._buffer.getvalue()
        if text:
            self._file.write(text)
            self._buffer.seek(0)
            self._buffer.truncate()
        self._file.flush()
        self._last_flush = self._clock()

    def close(self) -> None:
        if self._file.closed:
            return
        self.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def __enter__(self) -> RowWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def load(path: str | Path) -> dict[str, np.ndarray]:
    """A recording as columns: floats (NaN where empty) and, for the text columns, strings."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            rows = [r for r in reader if len(r) == len(header or ())]
    except OSError as exc:
        raise SherTeleopError(f"cannot read {path}: {exc.strerror}.") from exc
    if header is None or "t_s" not in header or "fs_norm_N" not in header:
        raise SherTeleopError(f"{path} is not a sher-teleop recording (no t_s / fs_norm_N header).")
    out: dict[str, np.ndarray] = {}
    for i, name in enumerate(header):
        values = [r[i] for r in rows]
        if name in TEXT_COLUMNS:
            out[name] = np.array(values, dtype=object)
        else:
            try:
                out[name] = np.array([float(v) if v != "" else math.nan for v in values], dtype=float)
            except ValueError as exc:
                raise SherTeleopError(f"{path}: column {name!r} holds a value that is not a number ({exc}).") from None
    return out
