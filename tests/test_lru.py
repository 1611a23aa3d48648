"""The per-sender tables are filled by Zenoh's threads while the control loop reads them."""

from __future__ import annotations

import contextlib
import sys
import threading
import time

from common.lru import LruDict


@contextlib.contextmanager
def switching_threads_often():
    """Switch threads as often as the interpreter can: a race shows in well under a second."""
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        yield
    finally:
        sys.setswitchinterval(interval)


def test_a_table_filled_by_a_flood_on_one_thread_and_read_on_another_never_raises():
    """Found by the flood test: in hold (no protected entry), 100,000 ids evicted the leader's
    loss counter between the loop's membership test and its read: KeyError in the control
    cycle, and the follower faulted."""
    table: LruDict[str, int] = LruDict(4)
    errors: list[str] = []
    stop = threading.Event()

    def guarded(body):
        def run():
            try:
                while not stop.is_set():
                    body()
            except Exception as exc:  # what the control loop would have raised
                errors.append(repr(exc))
                stop.set()

        return threading.Thread(target=run, daemon=True)

    counter = iter(range(10**9))

    def flood():
        i = next(counter)
        table[f"x{i}"] = i

    def loop():
        table["L1"] = 1
        table.get("L1")
        table.setdefault("L2", 2)
        table.get("L2")
        table.items()
        list(table)

    with switching_threads_often():
        threads = [guarded(flood), guarded(loop)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not stop.is_set():
            time.sleep(0.01)
        stop.set()
        for t in threads:
            t.join(5)
    assert not errors, errors
    assert len(table) <= 4


def test_rejection_counts_read_by_the_loop_while_zenoh_threads_add_kinds_never_raise():
    """Found by a review: the follower's ``measured`` iterated the counts while a callback added a
    new kind (RuntimeError in 230 of 300 forced-switching trials: an exception in the cycle faults
    the follower)."""
    import logging

    from bridge.receivers import Rejections

    rejections = Rejections(logging.getLogger("test.rejections"))
    rejections.logger.disabled = True
    errors: list[str] = []
    stop = threading.Event()

    def adder():
        k = 0
        while not stop.is_set() and k < 200_000:
            rejections.tally(f"kind{k % 5000}", lambda k=k: f"reason {k}")
            k += 1

    with switching_threads_often():
        thread = threading.Thread(target=adder, daemon=True)
        thread.start()
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline and thread.is_alive():
            try:
                {f"wire:{k}": v for k, v in rejections.snapshot().items()}  # what measured() does
                rejections.as_dict()
            except Exception as exc:
                errors.append(repr(exc))
                break
        stop.set()
        thread.join(5)
    assert not errors, errors
    assert sum(rejections.snapshot().values()) > 0


def test_the_protected_callback_may_read_its_own_table():
    """The callback runs under the table's lock: a non-reentrant lock deadlocked here."""
    table: LruDict[str, int] = LruDict(2, lambda: "a" if table.get("a") is not None else None)
    done = threading.Event()

    def fill():
        for k in ("a", "b", "c", "d"):
            table[k] = 1
        done.set()

    threading.Thread(target=fill, daemon=True).start()
    assert done.wait(5), "deadlocked"
    assert "a" in table and len(table) == 2


def test_swap_returns_the_old_value_stores_the_new_and_keeps_the_protected_entry():
    table = LruDict(2, lambda: "engaged")
    assert table.swap("engaged", 1) is None and table.swap("engaged", 2) == 1
    assert table.swap("a", 3) is None and table.swap("b", 4) is None  # full: drops "a", never "engaged"
    assert "a" not in table and table.peek("engaged") == 2 and table.peek("b") == 4 and table.dropped == 1
