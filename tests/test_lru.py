"""The per-sender tables are filled by Zenoh's threads while the control loop reads them."""

from __future__ import annotations

import sys
import threading
import time

from common.lru import LruDict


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

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: the race shows in well under a second
    try:
        threads = [guarded(flood), guarded(loop)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not stop.is_set():
            time.sleep(0.01)
        stop.set()
        for t in threads:
            t.join(5)
    finally:
        sys.setswitchinterval(interval)
    assert not errors, errors
    assert len(table) <= 4
