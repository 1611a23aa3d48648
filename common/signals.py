"""SIGTERM as a normal exit, for processes that start children (the demo, the benchmarks).

Python's default for SIGTERM ends the process at once, without ``finally`` blocks or context
managers' exits: children started in their own sessions (so that a terminal's Ctrl-C does not
reach them before their parent has stopped them in order) would keep running. Inside
``sigterm_exits()`` a SIGTERM raises ``SystemExit(143)`` in the main thread instead, so the
caller's clean-up runs.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


def _exit(signum, frame) -> None:
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def sigterm_exits() -> Iterator[None]:
    """SIGTERM raises ``SystemExit`` while inside (only the main thread can set a handler;
    elsewhere this does nothing). The handler before is restored on the way out."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
