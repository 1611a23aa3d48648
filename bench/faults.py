"""``sher-teleop bench faults``: fault injection with real processes and a TCP relay, and the
simulated sensor, drive and loop faults (``sim.fault``) on real follower processes.

Simulated kinds (``SIM_KINDS``): one follower per kind started with ``--set
sim.fault.kind=K`` injecting every 3 s, a leader moving the tip in the teleoperation modes
(an injection that finds the leader re-engaging is not counted and the next one is taken).
Per injection: every ``measured`` sample decoded by the project's decoder; the first one in
``fault`` must name the expected kind within the kind's bound (its checks' cycle counts,
plus 5 ms for late scheduling); the true simulated tip motion from the injection (the
follower's status, ``sim_fault``) must stay under 0.1 mm plus the operator's own motion until the
fault (the tip's mean speed over the 200 ms before the injection times the detection time);
then ``follower/reset``.

Follower (teleoperation: no adaptive relief, so any motion in hold is a fault) listening on
loopback; the leader (simulated surgeon on a straight line back and forth) reaches it only
through ``bridge.relay.FaultRelay``. Per injection: wait until following, inject, wait for
``hold``, watch the tip while held, clear the fault, wait until the surgeon has re-engaged,
and check the first half second of motion. Faults: leader killed (SIGKILL, a new leader
process takes over), leader frozen (SIGSTOP, then SIGCONT), link stalled, link cut, delay
spike above the watchdog, follower restarted while the leader keeps sending.

Per injection: the age of the newest sample when the watchdog tripped must be at most the
watchdog plus two cycles (``halted_within_bound``; the logic itself must trip on the first
cycle after the deadline, however late the operating system ran that cycle: ``ok``); tip
motion while held (from the first ``hold`` sample, so the velocity loop's stop is
included) below 10 um; on resume, no cycle moves the tip more than
the tip speed limit allows; every process exits on SIGTERM. Last line JSON. The surgeon's
tip moves at 0.8 mm/s here; stopping from the 5 mm/s limit would take about 25 um with the
simulated stages' 0.5 m/s^2 acceleration limit (an assumption of the simulation).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from bench.procs import Children, free_port
from bridge.relay import FaultRelay
from common import jsonout
from common.config import load_config

KINDS = ("leader_killed", "leader_frozen", "link_stalled", "link_cut", "delay_spike", "follower_restarted")
WATCHDOG_MS = 50.0
CYCLE_MS = 1.0
HELD_S = 0.3  # how long each fault lasts
TIP_SPEED = 0.005

LEADER_CONFIG = """{
  mode: "peer",
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  listen: { endpoints: [] },
  connect: { retry: { period_init_ms: 50, period_max_ms: 200, period_increase_factor: 1.5 } },
}
"""


class Stream:
    """The follower's measured stream, seen directly (not through the relay)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[float, dict]] = []
        session.declare_subscriber("sher/sher21/measured", self._add)

    def _add(self, sample: zenoh.Sample) -> None:
        m = msgpack.unpackb(sample.payload.to_bytes())
        with self.lock:
            self.samples.append((time.monotonic(), m))
            if len(self.samples) > 200_000:
                del self.samples[:100_000]

    def last(self) -> dict | None:
        with self.lock:
            return self.samples[-1][1] if self.samples else None

    def since(self, t: float) -> list[dict]:
        with self.lock:
            return [m for tt, m in self.samples if tt >= t]


def wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return False


def status(session: zenoh.Session) -> dict | None:
    for reply in session.get("sher/sher21/status/follower", timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return None


class Rig:
    def __init__(self, kids: Children) -> None:
        self.kids = kids
        self.f_port, self.r_port = free_port(), free_port()
        self.config = Path(tempfile.mkdtemp(prefix="sher-faults-")) / "leader.json5"
        self.config.write_text(LEADER_CONFIG)
        self.relay = FaultRelay(self.r_port, self.f_port).start()
        self.follower = self.start_follower()
        self.leader = self.start_leader(0)
        c = zenoh.Config()
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{self.f_port}"]))
        c.insert_json5("connect/retry", "{period_init_ms: 50, period_max_ms: 200, period_increase_factor: 1.5}")
        self.session = zenoh.open(c)
        self.stream = Stream(self.session)
        self.leaders = 0

    def start_follower(self) -> subprocess.Popen:
        return self.kids.start(
            "follower", "follower", "--listen", f"tcp/127.0.0.1:{self.f_port}", "--no-multicast",
            "--mode", "teleoperation", "--watchdog-ms", str(WATCHDOG_MS),
        )  # fmt: skip

    def start_leader(self, n: int) -> subprocess.Popen:
        return self.kids.start(
            f"leader{n}", "leader", "--zenoh", str(self.config), "--connect", f"tcp/127.0.0.1:{self.r_port}",
            "--device", "sim", "--leader-id", f"L{n}", "--set", "sim.operator.task=line",
            "--set", "sim.operator.line_m=[0.02, 0, 0]", "--set", "sim.operator.line_speed_m_s=0.004",
        )  # fmt: skip

    def following(self) -> bool:
        m = self.stream.last()
        return m is not None and m["state"] == "following"

    def steadily_following(self, seconds: float = 0.5) -> bool:
        """Following, without a break, for ``seconds`` (the surgeon is not re-engaging)."""
        recent = self.stream.since(time.monotonic() - seconds)
        return len(recent) > 200 and all(m["state"] == "following" for m in recent)

    def close(self) -> None:
        self.session.close()
        self.relay.close()


def inject(rig: Rig, kind: str):
    """Apply the fault; return the function that clears it."""
    if kind == "leader_killed":
        rig.leader.send_signal(signal.SIGKILL)

        def clear():
            rig.leader.wait(5)
            rig.leaders += 1
            rig.leader = rig.start_leader(rig.leaders)

        return clear
    if kind == "leader_frozen":
        rig.leader.send_signal(signal.SIGSTOP)
        return lambda: rig.leader.send_signal(signal.SIGCONT)
    if kind == "link_stalled":
        rig.relay.stall()
        return rig.relay.resume
    if kind == "link_cut":
        rig.relay.cut()
        return rig.relay.restore
    if kind == "delay_spike":
        rig.relay.delay(3 * WATCHDOG_MS / 1000)
        return lambda: rig.relay.delay(0.0)
    if kind == "follower_restarted":
        rig.follower.send_signal(signal.SIGTERM)
        rig.follower.wait(10)

        def clear():
            rig.follower = rig.start_follower()

        return clear
    raise ValueError(kind)


def one(rig: Rig, kind: str) -> dict:
    """One injection; returns what was measured."""
    if not wait(rig.steadily_following, 30):
        return {"ok": False, "why": "never following steadily before the fault"}
    before = status(rig.session)
    t_fault = time.monotonic()
    clear = inject(rig, kind)
    result: dict = {"kind": kind}
    if kind == "follower_restarted":
        time.sleep(HELD_S)
        clear()
        result["hold"] = True
        if not wait(
            lambda: rig.stream.last() and rig.stream.last()["state"] == "idle" and rig.stream.since(t_fault + HELD_S),
            30,
        ):
            return {**result, "ok": False, "why": "the restarted follower did not come back"}
        # the leader's old epoch must not be followed: idle until the surgeon engages anew
        t_back = time.monotonic()
        seen = rig.stream.since(t_back)
        result["followed_old_epoch"] = any(m["state"] == "following" and m["leader"] is None for m in seen)
        trip_ok, hold_motion = True, 0.0
    else:
        # a hold since the fault (this process may lag seconds behind real-time nodes on a loaded machine)
        if not wait(lambda: any(m["state"] == "hold" for m in rig.stream.since(t_fault)), 30):
            clear()
            return {**result, "ok": False, "why": "no hold"}
        held = [m for m in rig.stream.since(t_fault) if m["state"] == "hold"] or [rig.stream.last()]
        hold_tip = np.array(held[0]["tip"])
        time.sleep(HELD_S)
        during = [m for m in rig.stream.since(t_fault) if m["state"] == "hold"]
        hold_motion = max(np.linalg.norm(np.array(m["tip"]) - hold_tip) for m in during)
        clear()
        after = status(rig.session)
        trips = after["watchdog"]["trips"] - before["watchdog"]["trips"]
        age_ms = after["watchdog"]["last_trip_age_ms"]
        gap_ms = after["watchdog"]["last_trip_cycle_gap_ms"]
        trip_ok = trips >= 1 and age_ms is not None and age_ms <= WATCHDOG_MS + 2 * CYCLE_MS
        # the logic's own bound: it trips on the first cycle after the deadline, however late
        # the operating system ran that cycle
        first_cycle = trips >= 1 and age_ms is not None and age_ms <= WATCHDOG_MS + max(gap_ms or 0.0, CYCLE_MS) + 0.5
        result.update(trips=trips, trip_age_ms=age_ms, trip_gap_ms=gap_ms, first_cycle=first_cycle)
        if trips == 0:  # the hold came from something else (the surgeon re-engaging): inconclusive
            wait(rig.following, 30)
            return {**result, "ok": False, "retry": True, "why": "held by a release, not by the fault"}
    if not wait(rig.following, 30):
        return {**result, "ok": False, "why": "did not resume"}
    t_resume = time.monotonic()
    time.sleep(0.5)
    resumed = [m for m in rig.stream.since(t_resume - 0.05) if m["state"] == "following"]
    tips = np.array([m["tip"] for m in resumed])
    dts = np.diff([m["t"] for m in resumed]) * 1e-9
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1) if len(tips) > 1 else np.zeros(0)
    jump = bool((steps > TIP_SPEED * dts + 1e-6).any()) if steps.size else False
    problems = []
    if not result.get("first_cycle", True):  # the logic failed: it did not trip on the first late cycle
        problems.append(
            f"watchdog: {result.get('trips')} trips, newest sample {result.get('trip_age_ms')} ms old "
            f"after a {result.get('trip_gap_ms')} ms gap between cycles"
        )
    if hold_motion >= 10e-6:
        problems.append(f"moved {1e6 * hold_motion:.1f} um while held")
    if jump:
        problems.append("jump on resume")
    if result.get("followed_old_epoch"):
        problems.append("followed the old epoch after a restart")
    result.update(
        hold_motion_um=1e6 * hold_motion,
        jump=jump,
        within_bound=trip_ok,
        ok=not problems,
        why="; ".join(problems) or None,
    )
    return result


def main(injections: int = 20, kinds: tuple[str, ...] = KINDS, sim_kinds: tuple[str, ...] | None = None) -> dict:
    """The fault kinds of the network and processes (``kinds``) and the simulated ones
    (``sim_kinds``, default all of ``SIM_KINDS``), ``injections`` each; last line JSON."""
    sim_kinds = tuple(SIM_KINDS) if sim_kinds is None else sim_kinds
    results: dict[str, list[dict]] = {k: [] for k in kinds}
    started = time.monotonic()
    hung = 0
    retried: dict[str, int] = {}
    sim_results: dict[str, list[dict]] = {}
    with Children() as kids:
        for kind in sim_kinds:
            sim_results[kind] = sim_kind(kids, kind, injections)
    with Children() as kids:
        rig = Rig(kids)
        try:
            for kind in kinds:
                for i in range(injections):
                    for _attempt in range(3):  # an inconclusive injection is done again
                        try:
                            r = one(rig, kind)
                        except Exception as exc:  # record and go on: one broken injection is a figure too
                            r = {"kind": kind, "ok": False, "why": f"error: {exc!r}"}
                        if not r.get("retry"):
                            break
                        retried[kind] = retried.get(kind, 0) + 1
                    results[kind].append(r)
                    print(f"\r{kind:20s} {i + 1:3d}/{injections}  {'ok' if r['ok'] else r.get('why', 'FAILED')}",
                          end="", file=sys.stderr, flush=True)  # fmt: skip
                print(file=sys.stderr)
        finally:
            rig.close()
            for p in kids.procs:  # everything must stop on SIGTERM
                if p.poll() is None:
                    p.send_signal(signal.SIGCONT)
                    p.terminate()
            for p in kids.procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    hung += 1
    summary = {}
    for kind, rs in results.items():
        ages = [r["trip_age_ms"] for r in rs if r.get("trip_age_ms") is not None]
        summary[kind] = {
            "injections": len(rs),
            "ok": sum(r["ok"] for r in rs),
            "halted_within_bound": sum(bool(r.get("within_bound", r.get("hold"))) for r in rs),
            "halted_on_first_late_cycle": sum(bool(r.get("first_cycle", r.get("hold"))) for r in rs),
            "max_trip_cycle_gap_ms": max(
                (r["trip_gap_ms"] for r in rs if r.get("trip_gap_ms") is not None), default=None
            ),
            "max_trip_age_ms": max(ages) if ages else None,
            "max_hold_motion_um": max((r.get("hold_motion_um", 0.0) for r in rs), default=None),
            "jumps": sum(bool(r.get("jump")) for r in rs),
            "redone_inconclusive": retried.get(kind, 0),
            "failures": [r.get("why") for r in rs if not r["ok"]][:5],
        }
        s = summary[kind]
        print(f"{kind:20s} {s['ok']:3d}/{s['injections']} ok, halted within {WATCHDOG_MS:.0f}+2 ms: "
              f"{s['halted_within_bound']}, max trip age {s['max_trip_age_ms']} ms, "
              f"max motion in hold {s['max_hold_motion_um']:.2f} um, jumps {s['jumps']}")  # fmt: skip
    for kind, rs in sim_results.items():
        summary[kind] = s = sim_summary(kind, rs, injections)
        print(f"{kind:20s} {s['ok']:3d}/{s['asked']} ok ({s['mode']}), in fault {s['ended_in_fault']}, "
              f"worst detection {s['max_detect_ms']} ms, {s['max_detect_cycles']} cycles "
              f"(bound {s['bound_ms']:g} + {SCHEDULING_MS:g}), "
              f"worst true motion {s['max_true_motion_um']} um")  # fmt: skip
    out = {
        "bench": "faults",
        "kinds": summary,
        "injections": sum(s["injections"] for s in summary.values()),
        "ok": sum(s["ok"] for s in summary.values()),
        "hung_processes": hung,
        "seconds": time.monotonic() - started,
    }
    print(jsonout.dumps(out))
    return out


# ----------------------------------------------------------------------------- simulated faults
# kind -> (mode, fault kinds that may answer it, bound on the time from the injection to the
# first sample in fault, ms, at 1 kHz: the checks' own cycle counts and bounds, see docs/faults.md)
_CONTROL = load_config().control
_CONTROL_QP = load_config().qp
GUARD_MS = _CONTROL.loop_guard_ms
_RUN_MS = _CONTROL.sensor_fault_cycles * 1e3 / _CONTROL.rate_hz  # a run of refused readings
SIM_KINDS: dict[str, tuple[str, tuple[str, ...], float]] = {
    "encoder-freeze": ("teleoperation", ("joints_stale",), _CONTROL.readings.joint_stale_ms + _RUN_MS + 2),
    "encoder-jump": ("teleoperation", ("velocity_mismatch",), 2.0),
    "drive-stall": ("teleoperation", ("tracking_error", "encoder_frozen"), 100.0),
    # the velocity check needs 5 readings 1 mm/s off; when the operator speeds up with the runaway it stays under
    # that, and the displacement check (tracking_error_m, at the 2 mm/s runaway less that 1 mm/s) answers
    "drive-runaway": ("teleoperation", ("tracking_error",), max(
        5 + 3.0, 1e3 * _CONTROL.readings.tracking_error_m / (2e-3 - _CONTROL.readings.velocity_error_m_s) + 3.0)),
    "fbg-freeze": ("adaptive-teleoperation", ("fbg_frozen",), 20 + 2.0),
    "fbg-nan": ("adaptive-teleoperation", ("fbg",), _RUN_MS + 2.0),
    "fbg-drift": ("adaptive-teleoperation", ("fbg_mismatch",), 80.0),
    "handle-freeze": ("cooperative", ("handle_frozen",), 20 + 2.0),
    "handle-saturate": ("cooperative", ("handle_saturated",), _RUN_MS + 2.0),
    "loop-stall": ("teleoperation", ("loop_stalled",), 1.25 * GUARD_MS + 2.0),  # the guard looks every bound / 4
    "cycle-exception": ("teleoperation", ("exception",), 2.0),
}
SIM_EVERY_S = 3.0  # one injection every 3 s ...
SIM_DURATION_S = 1.0  # ... lasting 1 s (the one-shot kinds act once)
WALL_CLOCK_KINDS = ("loop-stall",)  # bounds on time itself (the loop guard's); the others' bounds are cycles
SCHEDULING_MS = 5.0  # allowance for the operating system running the cycles late (a shared 2-core machine)
MAX_TRUE_MOTION_M = 1e-4


def _speed(samples: list) -> float:
    """Mean tip speed (m/s) over ``samples`` (the operator's motion before an injection)."""
    tips = [(m.t, np.array(m.tip)) for m in samples if m.tip is not None]
    if len(tips) < 2 or tips[-1][0] <= tips[0][0]:
        return 0.0
    path = sum(float(np.linalg.norm(b[1] - a[1])) for a, b in zip(tips, tips[1:]))
    return path / ((tips[-1][0] - tips[0][0]) * 1e-9)


class Decoded:
    """Every ``measured`` sample, through the project's decoder (a sample that does not decode
    is counted: a fault must always be visible on the wire). The Zenoh callback only keeps the
    bytes; they are decoded, all of them, when looked at."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        from common.codec import decode_measured

        self._decode_one = decode_measured
        self.lock = threading.Lock()
        self._raw: list[bytes] = []
        self.samples: list = []
        self.undecodable = 0
        self._sub = session.declare_subscriber(key, self._add)

    def _add(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            self._raw.append(payload)

    def _decode(self) -> None:
        with self.lock:
            raw, self._raw = self._raw, []
        for payload in raw:
            try:
                self.samples.append(self._decode_one(payload))
            except Exception:
                self.undecodable += 1
        if len(self.samples) > 100_000:
            del self.samples[:50_000]

    def between(self, t0_ns: int, t1_ns: int) -> list:
        self._decode()
        return [m for m in self.samples if t0_ns <= m.t < t1_ns]

    def last(self):
        self._decode()
        return self.samples[-1] if self.samples else None


def sim_kind(kids: Children, kind: str, injections: int) -> list[dict]:
    """``injections`` of a simulated fault kind on a follower process started with
    ``--set sim.fault.kind=...`` (a leader moving the tip in the teleoperation modes)."""
    mode, reasons, bound_ms = SIM_KINDS[kind]
    port = free_port()
    robot = f"bench-{kind}"
    timing = [f"sim.fault.kind={kind}", "sim.fault.at_s=2.0", f"sim.fault.every_s={SIM_EVERY_S}"]
    if kind not in ("loop-stall", "cycle-exception"):
        timing.append(f"sim.fault.duration_s={SIM_DURATION_S}")
    sets = [arg for s in timing for arg in ("--set", s)]
    follower = kids.start(f"follower-{kind}", "follower", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast",
                          "--mode", mode, "--robot-id", robot, *sets)  # fmt: skip
    leader = None
    if mode.endswith("teleoperation"):
        leader = kids.start(f"leader-{kind}", "leader", "--connect", f"tcp/127.0.0.1:{port}", "--listen",
                            "tcp/127.0.0.1:0", "--no-multicast", "--device", "sim", "--leader-id", "B1",
                            "--robot-id", robot)  # fmt: skip
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    results: list[dict] = []
    try:
        with zenoh.open(c) as session:
            stream = Decoded(session, f"sher/{robot}/measured")

            def doc():
                for reply in session.get(f"sher/{robot}/status/follower", timeout=2.0):
                    if reply.ok is not None:
                        return json.loads(reply.ok.payload.to_string())
                return None

            seen = 0
            deadline = time.monotonic() + 60 + injections * SIM_EVERY_S * 3
            while len(results) < injections and time.monotonic() < deadline:
                d = doc()
                done = d["sim_fault"]["injections"] if d else []
                if len(done) <= seen:  # wait for the next injection
                    time.sleep(0.05)
                    continue
                k = seen
                seen = len(done)
                at_ns = int(done[k]["at_s"] * 1e9)
                # the stream first (this process may lag behind real-time nodes): then what came before
                wait(lambda: stream.last() is not None and stream.last().t > at_ns + 1e9 * SIM_EVERY_S / 2, 30)
                before = stream.between(at_ns - 200_000_000, at_ns)
                moving = bool(before) and all(m.state == "following" for m in before)
                if (leader is not None and not moving) or not before or before[-1].state == "fault":
                    # the leader was re-engaging, or the last fault not yet cleared: not a fair test
                    states = sorted({m.state for m in before})
                    print(f"\r{kind:20s} injection {k + 1} not counted: the follower was {states or 'silent'}",
                          file=sys.stderr, flush=True)  # fmt: skip
                    session.put(f"sher/{robot}/follower/reset/operator/bench", msgpack.packb("bench faults"))
                    continue
                window = stream.between(at_ns, at_ns + int(1e9 * SIM_EVERY_S / 2))
                first = next((m for m in window if m.state == "fault"), None)
                d = doc()
                motion = d["sim_fault"]["injections"][k]["max_true_motion_m"] if d else None
                detect_ms = None if first is None else (first.t - at_ns) * 1e-6
                # cycles from the injection to the first sample in fault (seq counts the follower's cycles)
                detect_cycles = None if first is None else first.seq - window[0].seq + 1
                r = {
                    "kind": kind,
                    "fault": first.fault if first is not None else None,
                    "detect_ms": detect_ms,
                    "detect_cycles": detect_cycles,
                    "true_motion_um": None if motion is None else 1e6 * motion,
                    "moving_before": moving,
                }
                named = first is not None and first.fault.split(":")[0] in reasons
                allowed_ms = bound_ms + SCHEDULING_MS
                if kind in WALL_CLOCK_KINDS:
                    in_time = detect_ms is not None and detect_ms <= allowed_ms
                else:  # the checks count cycles: a machine that runs them late delays them, not the count
                    # (the same allowance, in cycles at the nominal rate)
                    in_time = detect_cycles is not None and detect_cycles <= allowed_ms * _CONTROL.rate_hz * 1e-3
                # the tip may move for as long as those cycles took: a stall of the machine in between
                # (SCHED_FIFO throttling on a saturated 2-core PC: up to 50 ms) widens the bound with it
                period_ms = 1e3 / _CONTROL.rate_hz
                late = (detect_ms or 0.0) / (detect_cycles * period_ms) if detect_cycles else 1.0
                stretch = max(1.0, late if kind not in WALL_CLOCK_KINDS else (detect_ms or 0.0) / allowed_ms)
                # a drive that runs away moves the tip at up to the tip limit plus its runaway for the bound's time
                runaway = (_CONTROL_QP.tip_speed_max_m_s + 2e-3) * allowed_ms * 1e-3 if kind == "drive-runaway" else 0.0
                # the operator keeps moving the tip until the fault is found: that motion is asked for
                operator = _speed(before) * (detect_ms if detect_ms is not None else allowed_ms) * 1e-3
                r["operator_motion_um"] = 1e6 * operator
                motion_bound = (max(MAX_TRUE_MOTION_M, runaway) + operator) * stretch
                still = motion is not None and motion < motion_bound
                r["ok"] = named and in_time and still
                r["why"] = None if r["ok"] else (
                    f"fault {r['fault']!r} after {detect_ms} ms, {detect_cycles} cycles (bound {bound_ms} + "
                    f"{SCHEDULING_MS}), true motion {r['true_motion_um']} um (bound {1e6 * motion_bound:.0f}, "
                    f"of which {1e6 * operator:.0f} the operator's own motion)"
                )  # fmt: skip
                results.append(r)
                print(f"\r{kind:20s} {len(results):3d}/{injections}  {'ok' if r['ok'] else r['why']}",
                      end="", file=sys.stderr, flush=True)  # fmt: skip
                # clear it once the injection is over (the one-shot kinds at once)
                session.put(f"sher/{robot}/follower/reset/operator/bench", msgpack.packb("bench faults"))
            stream.last()
            if stream.undecodable:
                for r in results:
                    r["ok"] = False
                    r["why"] = f"{stream.undecodable} measured samples did not decode"
    finally:
        for p in (leader, follower):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
    print(file=sys.stderr)
    return results


def sim_summary(kind: str, rs: list[dict], injections: int) -> dict:
    mode, reasons, bound_ms = SIM_KINDS[kind]
    detects = [r["detect_ms"] for r in rs if r.get("detect_ms") is not None]
    cycles = [r["detect_cycles"] for r in rs if r.get("detect_cycles") is not None]
    motions = [r["true_motion_um"] for r in rs if r.get("true_motion_um") is not None]
    return {
        "injections": len(rs),
        "asked": injections,
        "mode": mode,
        "ok": sum(r["ok"] for r in rs),
        "ended_in_fault": sum(r.get("fault") is not None for r in rs),
        "bound_ms": bound_ms,
        "max_detect_ms": max(detects) if detects else None,
        "max_detect_cycles": max(cycles) if cycles else None,
        "max_true_motion_um": max(motions) if motions else None,
        "failures": [r.get("why") for r in rs if not r["ok"]][:5],
    }
