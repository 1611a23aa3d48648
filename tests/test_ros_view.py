"""The ROS view's rings of one: only new samples are published, and a closed session neither blocks
nor raises (found by review: ticks raised ZError once the session closed)."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import pytest
import zenoh

from bridge.ros_view import RosView
from bridge.session import build_config
from common.codec import encode_measured
from common.keys import Keys
from tests.processes import free_port
from tests.test_codec import MEASURED


def session():
    port = free_port()
    return zenoh.open(build_config(listen=[f"tcp/127.0.0.1:{port}"], multicast=False)), port


@pytest.mark.network
def test_new_samples_only_then_a_closed_session_neither_blocks_nor_raises():
    s, port = session()
    keys = Keys("sher21")
    view = RosView(s, keys, "sher21", rate_hz=100.0)
    pub = zenoh.open(build_config(connect=[f"tcp/127.0.0.1:{port}"], multicast=False))
    try:
        deadline = time.monotonic() + 5
        seq = 0
        published = False
        while not published:  # the route takes a moment: put until the view sees one
            seq += 1
            pub.put(keys.measured, encode_measured(replace(MEASURED, seq=seq)))
            time.sleep(0.02)
            published = view.tick()
            assert time.monotonic() < deadline
        assert not view.tick()  # nothing new: nothing published
        assert not view.tick()
        rows = view.rows
        # several new samples between two ticks: one row, the newest
        for k in range(5):
            pub.put(keys.measured, encode_measured(replace(MEASURED, seq=seq + 1 + k)))
        time.sleep(0.2)
        assert view.tick() and view.rows == rows + 1 and view._last_seq == seq + 5
        assert not view.tick()
        # the session closed under the view: ticks neither block nor raise
        s.close()
        done = threading.Event()
        errors = []

        def ticks():
            try:
                for _ in range(20):
                    view.tick()
            except Exception as exc:  # noqa: BLE001
                errors.append(exc)
            done.set()

        threading.Thread(target=ticks, daemon=True).start()
        assert done.wait(5.0), "tick blocked on a closed session"
        assert not errors, errors
        view.close()  # and close after the session closed
        # run() on a closed session stops when asked
        stop = threading.Event()
        t = threading.Thread(target=view.run, args=(stop,), daemon=True)
        t.start()
        time.sleep(0.1)
        stop.set()
        t.join(2.0)
        assert not t.is_alive()
    finally:
        pub.close()
        if not s.is_closed():
            s.close()
