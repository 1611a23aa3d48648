"""Every simulated fault kind through the command line, on a real follower process.

``sher-teleop follower --set sim.fault.kind=K --set sim.fault.at_s=T ...``; a raw Zenoh
subscriber decodes every ``measured`` sample (none may fail to decode: a fault is always
visible on the wire) and waits for ``state`` fault with the expected reason; the process
stays up and answers status (which reports the true simulated tip motion since the
injection, < 0.1 mm), and a reset on ``follower/reset`` clears the fault once the injected
fault is over.
"""

from __future__ import annotations

import threading
import time

import msgpack
import pytest
import zenoh

from common.codec import decode_measured
from common.errors import InvalidInput
from tests.processes import Procs, free_port, status, wait_until, zenoh_config

pytestmark = [pytest.mark.network, pytest.mark.slow]

# kind -> (mode, fault kinds accepted, needs a leader moving the tip, extra settings)
KINDS = {
    "encoder-freeze": ("adaptive-cooperative", ("joints_stale",), False, ()),
    "encoder-jump": ("adaptive-cooperative", ("velocity_mismatch",), False, ()),
    "drive-stall": ("teleoperation", ("tracking_error", "encoder_frozen"), True, ()),
    "drive-runaway": ("adaptive-cooperative", ("tracking_error",), False, ()),
    "fbg-freeze": ("adaptive-cooperative", ("fbg_frozen",), False, ()),
    "fbg-nan": ("adaptive-cooperative", ("fbg",), False, ()),
    "fbg-drift": ("adaptive-teleoperation", ("fbg_mismatch",), False, ()),
    "handle-freeze": ("cooperative", ("handle_frozen",), False, ()),
    "handle-saturate": ("cooperative", ("handle_saturated",), False, ()),
    "loop-stall": ("adaptive-cooperative", ("loop_stalled",), False, ()),
    "cycle-exception": ("adaptive-cooperative", ("exception",), False, ()),
}
MAX_TRUE_MOTION_M = 1e-4


class Decoded:
    """Every measured sample, decoded by the project's decoder; counts what fails. The Zenoh
    callback only keeps the bytes (a slow callback delays the status replies behind it on a
    loaded machine); they are decoded, all of them, when the test looks."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.lock = threading.Lock()
        self._raw: list[bytes] = []
        self.samples = []
        self.failures: list[str] = []
        self._sub = session.declare_subscriber(f"sher/{robot}/measured", self._add)

    def _add(self, sample) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            self._raw.append(payload)

    def _decode(self) -> None:
        with self.lock:
            raw, self._raw = self._raw, []
        for payload in raw:
            try:
                self.samples.append(decode_measured(payload))
            except InvalidInput as exc:
                self.failures.append(f"{exc}: {msgpack.unpackb(payload)!r:.300}")

    def since(self, seq: int):
        self._decode()
        return [m for m in self.samples if m.seq > seq]

    def last(self):
        self._decode()
        return self.samples[-1] if self.samples else None


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_each_simulated_fault_from_the_command_line_faults_the_follower_visibly(kind, tmp_path):
    mode, reasons, moving, extra = KINDS[kind]
    procs = Procs(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot = f"f-{kind}"
    # the fault begins 1 s after the follower started and comes back every 2 s (0.5 s each), so
    # that one injection comes after this test's subscriber sees the follower running normally
    # (and, with a leader, finds the tip moving), however slow the start
    timing = ["sim.fault.at_s=1.0", f"sim.fault.every_s={EVERY_S}"]
    if kind not in ("loop-stall", "cycle-exception"):  # these act once per injection
        timing.append(f"sim.fault.duration_s={LASTS_S}")
    sets = [arg for s in (f"sim.fault.kind={kind}", *timing, *extra) for arg in ("--set", s)]
    try:
        follower = procs.start(
            "follower", "--listen", endpoint, "--no-multicast", "--mode", mode, "--robot-id", robot, *sets,
            name="follower",
        )  # fmt: skip
        if moving:
            procs.start(
                "leader", "--device", "sim", "--leader-id", "L1", "--listen", "tcp/127.0.0.1:0", "--connect",
                endpoint, "--no-multicast", "--robot-id", robot, name="leader",
            )  # fmt: skip
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            seen = Decoded(session, robot)
            wait_until(seen.last, 60, "the follower's samples")
            if seen.last().state == "fault":  # an injection came before this subscriber: clear it
                _reset_when_quiet(session, robot)
            healthy = wait_until(lambda: (m := seen.last()) is not None and m.state != "fault" and m, 30, "no fault")
            m = wait_until(lambda: next((x for x in seen.since(healthy.seq) if x.state == "fault"), None), 60,
                           f"the follower in fault after {kind}")  # fmt: skip
            assert m.fault is not None and m.fault.split(":")[0] in reasons, m.fault
            assert m.q_dot == (0.0,) * 5
            assert follower.poll() is None  # it stays up ...
            doc = wait_until(lambda: status(session, robot)["follower"], 10, "status")  # ... and answers
            assert doc["state"] == "fault" and doc["fault"].split(":")[0] in reasons, doc["fault"]
            assert doc["drives_powered"] is False
            injections = doc["sim_fault"]["injections"]
            assert injections and all(i["max_true_motion_m"] < MAX_TRUE_MOTION_M for i in injections), injections
            # once the injected fault is over, a reset clears the fault
            doc = _reset_when_quiet(session, robot)
            assert doc["last_reset_request"]["accepted"], doc["last_reset_request"]
            if not moving:
                wait_until(lambda: (seen.last() or m).state != "fault", 10, "a sample out of fault")
            time.sleep(0.2)  # samples in flight
            seen.last()
            assert not seen.failures, seen.failures[:3]
        assert procs.stop(follower) == 0
        if kind == "cycle-exception":
            log = procs.log(follower)
            assert log.count("Traceback") == 1 and "SimulatedFault" in log, log[-2000:]
    finally:
        procs.cleanup()


EVERY_S, LASTS_S = 2.0, 0.5


def _reset_when_quiet(session, robot) -> dict:
    """Put a reset between two injections (the schedule is known: from the first injection's
    start on the follower's clock, the same monotonic clock as this host's), and return the
    status that shows it taken."""

    def quiet():
        doc = status(session, robot)["follower"]
        if doc is None or not doc["sim_fault"]["injections"]:
            return None
        phase = (time.monotonic() - doc["sim_fault"]["injections"][0]["at_s"]) % EVERY_S
        return doc if LASTS_S + 0.2 < phase < EVERY_S - 0.6 else None

    before = wait_until(quiet, 30, "a pause between injections")
    n = (before.get("last_reset_request") or {"n": 0})["n"]
    session.put(f"sher/{robot}/follower/reset/operator/test", msgpack.packb("test"))
    return wait_until(
        lambda: (d := status(session, robot)["follower"]) is not None
        and (d.get("last_reset_request") or {"n": 0})["n"] > n and d,
        10, "the reset",
    )  # fmt: skip
