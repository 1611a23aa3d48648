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

import bisect
import csv
import errno
import io
import math
import os
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from common.errors import SherTeleopError
from common.messages import (  # noqa: F401 - AXES3, JOINTS, WRENCH: the columns' parts, from here as before
    AXES3,
    JOINTS,
    LEADER_MEASURED,
    MEASURED,
    SERVO_CR,
    WRENCH,
    FollowerMeasured,
    LeaderMeasured,
    ServoCr,
)

# The columns are the messages' own (common.messages declares each field's columns and cells, or why it
# has none): the follower's sample, then the newest servo_cr taken before it, then the newest leader/measured.
COLUMNS: tuple[str, ...] = ("trial", *MEASURED.columns, *SERVO_CR.columns, *LEADER_MEASURED.columns)
TEXT_COLUMNS = frozenset({"trial"} | MEASURED.text_columns | SERVO_CR.text_columns | LEADER_MEASURED.text_columns)
N_FOLLOWER = 1 + len(MEASURED.columns)
N_SERVO = len(SERVO_CR.columns)
_follower_cells, _servo_cells, _leader_cells = MEASURED.cells, SERVO_CR.cells, LEADER_MEASURED.cells
UNRECORDED = {FollowerMeasured: MEASURED.unrecorded(), ServoCr: SERVO_CR.unrecorded(),
              LeaderMeasured: LEADER_MEASURED.unrecorded()}  # fmt: skip
_NO_SERVO, _NO_LEADER = [""] * N_SERVO, [""] * len(LEADER_MEASURED.columns)


def follower_cells(m: FollowerMeasured, trial: str) -> list:
    return [trial, *_follower_cells(m)]


def servo_cells(s: ServoCr | None) -> list:
    return list(_NO_SERVO) if s is None else _servo_cells(s)


def leader_cells(lm: LeaderMeasured | None) -> list:
    return list(_NO_LEADER) if lm is None else _leader_cells(lm)


def row(m: FollowerMeasured, servo: ServoCr | None, lm: LeaderMeasured | None, trial: str = "") -> list:
    return follower_cells(m, trial) + servo_cells(servo) + leader_cells(lm)


class RecordingWriteError(SherTeleopError):
    """Writing a recording failed (disk full, I/O error): says which file, why, and how many
    rows are in it."""


class RowWriter:
    """Appends rows to a CSV file crash-safely (see the module docstring), and never lies about
    what it kept.

    ``rows`` counts the rows handed to ``write``, ``rows_written`` the complete rows handed to
    the operating system, ``rows_synced`` those it confirmed on the disk (``os.fsync`` at least
    every ``fsync_s``, and on close; None: only on close). On a write error (``ENOSPC``, ``EIO``)
    the file is cut back to its last complete row, ``error`` holds a ``RecordingWriteError``
    naming the file, the error and the rows in it, and that error is raised once; later rows
    are counted in ``rows_lost`` and dropped (nothing piles up in memory). ``close`` always
    closes the file.
    """

    def __init__(
        self, path: str | Path, flush_s: float = 0.05, clock=time.monotonic, fsync_s: float | None = 1.0
    ) -> None:
        self.path = Path(path)
        if self.path.parent and not self.path.parent.is_dir():
            raise SherTeleopError(f"cannot write {self.path}: the directory {self.path.parent} does not exist.")
        try:
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise SherTeleopError(f"cannot write {self.path}: {exc.strerror}.") from exc
        self._buffer = io.StringIO()
        self._csv = csv.writer(self._buffer, lineterminator="\n")
        self._ends: list[int] = []  # character offset in the buffer where each pending row ends
        self.flush_s = flush_s
        self.fsync_s = fsync_s
        self._clock = clock
        self.rows = 0
        self.rows_written = 0
        self.rows_synced = 0
        self.rows_lost = 0
        self.error: RecordingWriteError | None = None
        self._offset = 0  # bytes of the header and the complete rows in the file
        self._last_flush = -math.inf
        self._last_sync = clock()
        header = io.StringIO()
        csv.writer(header, lineterminator="\n").writerow(COLUMNS)
        try:
            self._write_all(header.getvalue().encode("utf-8"), [])
        except RecordingWriteError:
            os.close(self._fd)
            self._fd = None
            raise
        self.flush()

    def write(self, cells: Iterable) -> None:
        if self.error is not None:
            self.rows += 1
            self.rows_lost += 1
            return
        # csv writes floats (numpy's too) with repr, which round-trips exactly; NaN (x != x) is a missing value
        self._csv.writerow([x if x == x else "" for x in cells])
        self._ends.append(self._buffer.tell())
        self.rows += 1
        if self._clock() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Hand every complete row to the operating system (survives a SIGKILL of this process),
        and fsync when ``fsync_s`` has passed. Raises ``RecordingWriteError`` on the first failure."""
        if self.error is not None or self._fd is None:
            return
        text = self._buffer.getvalue()
        ends = self._ends
        self._buffer.seek(0)
        self._buffer.truncate()
        self._ends = []
        if text:
            data = text.encode("utf-8")
            if len(data) != len(text):  # not ASCII: byte offsets of the row ends
                ends = [len(text[:e].encode("utf-8")) for e in ends]
            self._write_all(data, ends)
        self._last_flush = self._clock()
        if self.fsync_s is not None and self._last_flush - self._last_sync >= self.fsync_s:
            self.sync()

    def _write_all(self, data: bytes, ends: list[int]) -> None:
        """Write ``data``, rows ending at byte offsets ``ends``; on an error keep the complete rows only."""
        done = 0
        view = memoryview(data)
        try:
            while done < len(data):
                done += os.write(self._fd, view[done:])
        except OSError as exc:
            complete = bisect.bisect_right(ends, done)
            self._cut(self._offset + (ends[complete - 1] if complete else 0))
            self.rows_written += complete
            self.rows_lost += len(ends) - complete
            self._fail(exc)
        self._offset += done
        self.rows_written += len(ends)

    def _cut(self, size: int) -> None:
        """Drop a partly written row at the end of the file."""
        try:
            os.ftruncate(self._fd, size)
            os.lseek(self._fd, size, os.SEEK_SET)
            self._offset = size
        except OSError:  # a device (/dev/full) or a broken disk: nothing more to do
            pass

    def _fail(self, exc: OSError) -> None:
        self.error = RecordingWriteError(
            f"writing {self.path} failed: {exc.strerror or exc} ({self.rows_written} rows are in the file, "
            f"{self.rows_synced} confirmed on disk; {self.rows_lost} rows received were not written)."
        )
        raise self.error from exc

    def sync(self) -> None:
        """Ask the operating system to put what it holds on the disk (``os.fsync``)."""
        if self.error is not None or self._fd is None:
            return
        try:
            os.fsync(self._fd)
        except OSError as exc:
            if exc.errno != errno.EINVAL:  # a device that cannot sync (a pipe, /dev/null) holds nothing to lose
                self._fail(exc)
        self.rows_synced = self.rows_written
        self._last_sync = self._clock()

    def close(self) -> None:
        """Flush and sync what is left, then close the file, whatever happened before (a write
        error is raised only once: the first time it happens)."""
        if self._fd is None:
            return
        try:
            self.flush()
            self.sync()
        finally:
            os.close(self._fd)
            self._fd = None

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
