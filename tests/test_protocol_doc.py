"""docs/protocol.md is enough to drive the follower: a raw Zenoh + msgpack client built from
the field names of its tables (no project code on the sending side) moves the tip."""

from __future__ import annotations

import re
import time

import msgpack
import numpy as np
import pytest
import zenoh

from tests.processes import ROOT, Procs, free_port, wait_until, zenoh_config

pytestmark = pytest.mark.network

DOC = (ROOT / "docs" / "protocol.md").read_text()


def table(key: str) -> dict[str, dict[str, str]]:
    """The field table under the heading of ``key``: name -> {type, unit, required}."""
    section = DOC.split(f"### `{key}`", 1)[1].split("\n#", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0].startswith("`"):
            name = cells[0].strip("`")
            rows[name] = {"type": cells[1], "unit": cells[2], "required": cells[3]}
    return rows


def test_the_doc_lists_every_field_the_issue_requires():
    servo, measured = table("sher/<robot>/servo_cr/<leader-id>"), table("sher/<robot>/measured")
    assert {"v", "leader", "epoch", "seq", "t", "engaged", "scale", "dp", "dr", "cp", "cr"} <= set(servo)
    assert {"v", "seq", "t", "mode", "state", "q", "tip", "fs", "fs_norm", "ftip", "depth", "adaptive", "echo",
            "rejected"} <= set(measured)  # fmt: skip
    assert re.search(r"`sher/<robot>/leader/scale/<leader-id>`.*msgpack float", DOC)
    assert re.search(r"`sher/<robot>/follower/mode/<leader-id>`, `sher/<robot>/follower/mode/operator/<name>`.*"
                     r"msgpack string", DOC)  # fmt: skip
    assert re.search(r"`sher/<robot>/follower/reset/<leader-id>`, `sher/<robot>/follower/reset/operator/<name>`", DOC)


@pytest.fixture
def follower(tmp_path):
    procs = Procs(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs.start("follower", "--listen", endpoint, "--no-multicast", "--mode", "teleoperation", name="follower")
    yield endpoint
    procs.cleanup()


def value_for(name: str, spec: dict, k: int, t0: int, epoch: int, x: float):
    """A value for each documented required field (semantics as the doc describes them)."""
    now = time.monotonic_ns()
    known = {
        "v": 3, "leader": "raw-client", "epoch": epoch, "seq": k + 1, "t": now, "t0": t0, "engaged": True,
        "scale": 1.0, "dp": [0.0, 0.0, 0.0], "dr": [0.0, 0.0, 0.0], "cp": [x, 0.0, 0.0], "cr": [0.0, 0.0, 0.0],
    }  # fmt: skip
    if name not in known:
        raise AssertionError(f"docs/protocol.md requires field {name!r} ({spec}) that this client does not know")
    return known[name]


def test_a_raw_client_drives_the_follower_from_the_doc_alone(follower):
    servo_fields = {n: s for n, s in table("sher/<robot>/servo_cr/<leader-id>").items() if s["required"] == "yes"}
    measured_fields = table("sher/<robot>/measured")
    assert "tip" in measured_fields and "state" in measured_fields
    got: list[dict] = []
    with zenoh.open(zenoh_config(connect=[follower])) as s:
        s.declare_subscriber("sher/sher21/measured", lambda m: got.append(msgpack.unpackb(m.payload.to_bytes())))
        wait_until(lambda: got, 30, "the follower's measured stream")
        start = np.array(got[-1]["tip"])
        pub = s.declare_publisher(
            "sher/sher21/servo_cr/raw-client", express=True, priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
        )  # fmt: skip
        # an epoch first seen more than 50 ms after it began is ignored (protocol.md): begin it
        # once the follower's subscription has reached this publisher, not before
        wait_until(lambda: pub.matching_status.matching, 10, "the follower's servo_cr subscription")

        # As the doc asks of a client: 1 mm along x as a 0.3 s ramp of the cumulative value,
        # then that value held; if the follower holds (its watchdog saw no sample for 50 ms:
        # this process stalled), begin a new epoch from where the tip is and ramp the rest.
        goal, k, engages, epoch = start[0] + 1e-3, 0, [], int(time.time() * 1000)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            now = time.monotonic()
            if not engages or (got[-1]["state"] == "hold" and now - engages[-1][0] > 0.2):
                assert len(engages) < 3, f"the follower held {len(engages)} times: {got[-1]}"
                epoch += 1
                engages.append((now, time.monotonic_ns(), got[-1]["tip"][0]))
            t_engage, t0, x_engage = engages[-1]
            x = min((now - t_engage) / 0.3, 1.0) * (goal - x_engage)
            k += 1
            pub.put(msgpack.packb({n: value_for(n, spec, k, t0, epoch, x) for n, spec in servo_fields.items()}))
            if got[-1]["state"] == "following" and abs(got[-1]["tip"][0] - goal) < 2e-5:
                break
            time.sleep(0.0005)
        else:
            raise AssertionError(f"the tip did not reach +1 mm along x in 15 s: {got[-1]}")
    assert got[-1]["leader"] == "raw-client"
