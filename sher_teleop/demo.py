"""``sher-teleop demo``: follower and leader as two processes over Zenoh on loopback.

Both run the simulated devices (SHER 2.1 and the eye phantom; the Omni and its surgeon).
This process watches the bus, records it with the rerun monitor (to ``demo.rrd`` by default;
``--viewer`` shows it live), prints progress, and at the end prints
the summary: round-trip latency p50/p99, one-way estimate, samples lost, sclera force max
and mean, percent of time above 120 mN, and the study's Table I metrics of the run
(``study.metrics.trial_metrics`` over its ``following`` window, as for a study trial). The
children are stopped with SIGTERM (then killed if they do not exit), whatever happens here.
"""

from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from pathlib import Path

import numpy as np

from bridge.monitor import attach
from bridge.recording import AXES3, WRENCH
from bridge.session import build_config, free_port, open_session, query_status, status_document
from common import jsonout
from common.codec import encode_reset
from common.config import Config, load_config
from common.errors import SherTeleopError
from common.keys import OPERATOR, Keys, Sender
from common.messages import FollowerMeasured
from common.phantom import eye_and_vessels
from common.signals import sigterm_exits
from sher_teleop.monitor import make_logger, open_recording
from sim.emulators.lab import SHARED_PC_BOUNDS as EMULATED_STALE_BOUNDS
from study.metrics import DISPLAY, METRICS, SAFETY_N, trial_metrics

METRIC_SAMPLES = 600_000  # the study metrics are over at most the first 10 minutes at 1 kHz (about 60 MB)
# per sample, for the study metrics: t, |Fs|, the handle wrench, the tip (NaN where the reading was refused)
_METRIC_FIELDS = ("t_s", "fs_norm_N", *(f"handle_{c}_{u}" for c, u in WRENCH), *(f"tip_{a}_m" for a in AXES3))
_NAN6, _NAN3 = (math.nan,) * 6, (math.nan,) * 3


STOPPED_AFTER_S = 0.2  # a fault's stop (zero command, drives off, the stages decelerating) is over within this
RESET_AFTER_S = 1.0  # the demo's operator resets this long after a dropped link came back (the driver reconnects)
RESET_EVERY_S = 0.5  # ... and again this often while the follower stays in fault ...
RESET_FOR_S = 10.0  # ... for at most this long


def _under_way(drop: dict) -> bool:
    return drop["phase"] in ("dropped", "restored") or (drop["phase"] == "cleared" and not drop["resumed"])


class DropScript:
    """``demo --drop DEVICE:AT:FOR``: the emulated lab cuts a device's link AT s into the run for
    FOR s (``sher-teleop emulate --commands``); once it is back the demo does what the operator
    would, the documented reset (``follower/reset``), again while the follower stays in fault.
    A drop waits, past its AT, until the outage before it is over (each is one fault to see).

    The follower's state comes from its status queryable, asked afresh at each look: the demo's
    ``measured`` subscription can lag seconds behind on a loaded machine, and a script reading it
    would reset a follower that left its fault long ago and start the next drop late."""

    def __init__(self, drops, lab_stdin, session, keys: Keys) -> None:
        self.drops = [
            {"device": d, "at_s": at, "for_s": span, "phase": "pending", "started_s": None, "resets": 0,
             "reset_at_s": None, "cleared_s": None, "resumed": False, "fault": None}
            for d, at, span in sorted(drops, key=lambda x: x[1])
        ]  # fmt: skip
        self.stdin, self.session, self.keys = lab_stdin, session, keys
        self._next_reset = 0.0

    def step(self, elapsed: float, watch: Watch, may_start: bool = True) -> None:
        """One look, ``elapsed`` s into the run; ``may_start``: a pending drop may begin (not once the
        run's duration is over)."""
        state = fault = None
        if self._wants_state(elapsed):
            asked = time.monotonic()
            state, fault = self._follower_state(watch)
            elapsed += time.monotonic() - asked  # (the answer may take up to a second on a loaded machine)
        busy = False  # an earlier drop's outage is not over yet
        for d in self.drops:
            start = d["started_s"]
            if d["phase"] in ("dropped", "restored") and state == "fault" and d["fault"] is None:
                d["fault"] = fault  # what the follower said, from its status (the stream may miss it all)
            if d["phase"] == "pending":
                # in an operator's session (following, or held: on a loaded machine a session flickers into
                # hold for a few cycles a second), or at last whatever the follower does
                ready = state in ("following", "hold") or elapsed >= d["at_s"] + RESET_FOR_S
                if may_start and not busy and elapsed >= d["at_s"] and ready:
                    self._say(f"drop {d['device']}")
                    d["phase"], d["started_s"] = "dropped", elapsed
                busy = True
            elif d["phase"] == "dropped" and elapsed >= start + d["for_s"]:
                self._say(f"restore {d['device']}")
                d["phase"] = "restored"
            elif d["phase"] == "restored" and elapsed >= start + d["for_s"] + RESET_AFTER_S:
                if state != "fault" and d["resets"]:
                    d["phase"], d["cleared_s"] = "cleared", elapsed
                elif elapsed > start + d["for_s"] + RESET_AFTER_S + RESET_FOR_S:
                    d["phase"] = "not cleared"
                elif state == "fault" and elapsed >= self._next_reset:
                    self.session.put(self.keys.follower_reset_of(Sender(OPERATOR, "demo")),
                                     encode_reset(f"demo: {d['device']} link back"))
                    d["resets"] += 1
                    d["reset_at_s"] = d["reset_at_s"] or elapsed
                    self._next_reset = elapsed + RESET_EVERY_S
            elif d["phase"] == "cleared" and state == "following":
                d["resumed"] = True
            busy = busy or _under_way(d)

    def _wants_state(self, elapsed: float) -> bool:
        """A look that decides something: a drop under way, or a pending one whose time has come."""
        return any(_under_way(d) or (d["phase"] == "pending" and elapsed >= d["at_s"]) for d in self.drops)

    def _follower_state(self, watch: Watch) -> tuple[str | None, str | None]:
        """The follower's state and fault now, from ``status/follower`` (its key, never the payload's
        word); the newest ``measured`` sample's if the follower did not answer within a second."""
        for reply in self.session.get(self.keys.status_follower, timeout=1.0):
            if reply.ok is None:
                continue
            key, doc, leader, why = status_document(reply.ok, self.keys)  # (query_status's rules)
            if why is None and leader is None and isinstance(state := doc.get("state"), str):
                fault = doc.get("fault")
                return state, fault if isinstance(fault, str) else None
        with watch.lock:  # the stream's state; not its fault, which may be an earlier outage's
            m = watch.last
        return (m.state if m is not None else None), None

    def outage_under_way(self) -> bool:
        """A drop made and not yet over (the follower following again, or given up on)."""
        return any(_under_way(d) for d in self.drops)

    def _say(self, line: str) -> None:
        self.stdin.write(line + "\n")
        self.stdin.flush()

    def report(self) -> list[dict]:
        return [dict(d) for d in self.drops]


class Watch:
    """Accumulates the follower's ``measured`` stream."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.t_stop_ns: int | None = None  # samples taken after this (follower clock, ns) are not counted
        self.newest_t_ns = 0
        self.fs_count = 0  # |Fs| of the samples since the first engage: count, sum, max, count above 120 mN
        self.fs_sum = 0.0
        self.fs_max = -math.inf
        self.fs_above = 0
        self.states: dict[str, int] = {}
        self.last = None
        self.count = 0
        self.engaged_once = False
        self.metric_values = array("d")  # len(_METRIC_FIELDS) per sample, the first METRIC_SAMPLES samples
        self.metric_states: list[str] = []
        self.fault_episodes: list[dict] = []  # each stretch of samples in fault: what, how long, how far the tip went

    def __call__(self, m: FollowerMeasured) -> None:
        with self.lock:
            self.newest_t_ns = max(self.newest_t_ns, m.t)
            if self.t_stop_ns is not None and m.t > self.t_stop_ns:
                return
            self.count += 1
            self.last = m
            self.states[m.state] = self.states.get(m.state, 0) + 1
            self.engaged_once = self.engaged_once or m.state == "following"
            if self.engaged_once and m.fs_norm is not None:  # running figures: a demo of hours keeps no list
                self.fs_count += 1
                self.fs_sum += m.fs_norm
                self.fs_max = max(self.fs_max, m.fs_norm)
                self.fs_above += m.fs_norm > SAFETY_N
            self._fault_episode(m)
            if len(self.metric_states) < METRIC_SAMPLES:
                fs = m.fs_norm if m.fs_norm is not None else math.nan
                self.metric_values.extend((m.t / 1e9, fs, *(m.wrench or _NAN6), *(m.tip or _NAN3)))
                self.metric_states.append(sys.intern(m.state))  # one string per state, not one per sample (40 MB)

    def _fault_episode(self, m: FollowerMeasured) -> None:
        """While in fault: the tip's largest distance from where it was when the fault began, and
        from where it was ``STOPPED_AFTER_S`` later (the drives off and the stages stopped: any
        motion after that is motion in fault)."""
        episodes = self.fault_episodes
        current = episodes[-1] if episodes and episodes[-1]["end_s"] is None else None
        if m.state != "fault":
            if current is not None:
                current["end_s"] = m.t * 1e-9
            return
        tip = m.tip or _NAN3
        if current is None:
            current = {"fault": m.fault, "start_s": m.t * 1e-9, "end_s": None, "tip": tip, "moved_mm": 0.0,
                       "tip_stopped": None, "moved_after_stop_mm": 0.0}  # fmt: skip
            episodes.append(current)
        current["moved_mm"] = max(current["moved_mm"], 1e3 * math.dist(tip, current["tip"]))
        if current["tip_stopped"] is None and m.t * 1e-9 - current["start_s"] >= STOPPED_AFTER_S:
            current["tip_stopped"] = tip
        if current["tip_stopped"] is not None:
            moved = 1e3 * math.dist(tip, current["tip_stopped"])
            current["moved_after_stop_mm"] = max(current["moved_after_stop_mm"], moved)

    def study_metrics(self, config: Config) -> dict[str, float]:
        """The study's Table I metrics of the samples watched (``trial_metrics``, as a trial's)."""
        with self.lock:
            values = np.frombuffer(self.metric_values, dtype=float).reshape(-1, len(_METRIC_FIELDS)).copy()
            states = np.array(self.metric_states, dtype=object)
        cols = {name: values[:, i] for i, name in enumerate(_METRIC_FIELDS)}
        cols["state"] = states
        eye, vessels = eye_and_vessels(config.sim.eye, config.sim.start)
        return trial_metrics(cols, eye, vessels)


def child(command: list[str], log_path: Path) -> subprocess.Popen:
    log = open(log_path, "w")
    return subprocess.Popen(
        [sys.executable, "-m", "sher_teleop", *command], stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )


def stop_children(children: list[subprocess.Popen], timeout_s: float = 5.0) -> None:
    for p in children:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout_s
    for p in children:
        try:
            p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def start_emulated_lab(
    overrides: list[str], logs: Path, children: list, timeout_s: float = 30.0, commands: bool = False
) -> list[str]:
    """``sher-teleop emulate`` as a child; returns the follower options it prints. ``commands``:
    its standard input takes ``drop``/``restore`` lines (``DropScript``)."""
    sets = [a for o in overrides for a in ("--set", o)]
    p = subprocess.Popen(
        [sys.executable, "-m", "sher_teleop", "emulate", *sets, *(["--commands"] if commands else [])],
        stdout=subprocess.PIPE, stdin=subprocess.PIPE if commands else None,
        stderr=open(logs / "emulate.log", "w"), start_new_session=True, text=True,
    )  # fmt: skip
    children.append(p)
    ready, _, _ = select.select([p.stdout], [], [], timeout_s)
    line = p.stdout.readline() if ready else ""
    if not line:
        stop_children([p])
        raise SherTeleopError(f"the emulated lab did not start; see {logs / 'emulate.log'}")
    return json.loads(line)["follower_args"]


def run_demo(args, overrides: list[str]) -> int:
    with sigterm_exits():  # a SIGTERM stops the children too (they run in sessions of their own)
        return _run_demo(args, overrides)


def _run_demo(args, overrides: list[str]) -> int:
    keys = Keys(args.robot_id)
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = Path(tempfile.mkdtemp(prefix="sher-demo-"))
    common = ["--robot-id", keys.robot, "--no-multicast"]
    for o in overrides:
        common += ["--set", o]
    children: list[subprocess.Popen] = []
    hardware: list[str] = []
    drops = getattr(args, "drop", None) or []
    if drops and not getattr(args, "emulated_hardware", False):
        raise SherTeleopError("--drop needs --emulated-hardware (it cuts an emulated device's link)")
    if getattr(args, "emulated_hardware", False):
        hardware = start_emulated_lab(overrides, logs, children, commands=bool(drops))
        hardware += [a for o in EMULATED_STALE_BOUNDS for a in ("--set", o)]
    follower_cmd = ["follower", "--listen", endpoint, "--mode", args.mode, *common, *hardware]
    # the leader listens on a known port that the demo connects to: gossip alone may not have
    # linked the demo to the leader when the closing status query goes out
    leader_endpoint = f"tcp/127.0.0.1:{free_port()}"
    leader_cmd = ["leader", "--device", "sim", "--listen", leader_endpoint, "--connect", endpoint, *common]
    if args.scale is not None:
        leader_cmd += ["--scale", str(args.scale)]
    watch = Watch()
    settings = load_config(overrides)  # the nodes' configuration: the monitor's layout, the phantom for the metrics
    lab = children[:]
    try:
        children.append(child(follower_cmd, logs / "follower.log"))
        children.append(child(leader_cmd, logs / "leader.log"))
        config = build_config(args.config, [], [endpoint, leader_endpoint], multicast=False)
        rec = None
        if args.rrd is not None or args.viewer:
            rec, told = open_recording(args.rrd, spawn=args.viewer, application="sher-teleop-demo")
            for line in told:
                print(f"demo: {line}", file=sys.stderr)
        logger = make_logger(rec, settings, 100.0, 20.0) if rec is not None else None
        # status is asked on a session of its own: with both nodes on SCHED_FIFO on a 2-core
        # machine the demo's 1 kHz measured subscription can fall behind by a second or more,
        # and a reply on the same session waits behind that backlog (seen as a missing status)
        with open_session(config) as session, open_session(config) as status_session:
            sub = attach(session, keys, logger, also_measured=(watch,))
            t_start = time.monotonic()
            if not _wait_for(lambda: watch.count > 0, 20.0, children):
                raise SherTeleopError(f"the follower did not start; see {logs / 'follower.log'}")
            t_run = time.monotonic()
            script = DropScript(drops, lab[0].stdin, status_session, keys) if drops else None
            next_check = t_run
            # the run ends at --duration, or, with --drop, once the outage under way then is over (at most
            # RESET_FOR_S more): a demo never stops in the middle of an outage it made
            while (elapsed := time.monotonic() - t_run) < args.duration or (
                script is not None and script.outage_under_way() and elapsed < args.duration + RESET_FOR_S
            ):
                if time.monotonic() >= next_check:
                    for p, name in zip(children, ("emulate",) * len(lab) + ("follower", "leader")):
                        if p.poll() is not None:
                            raise SherTeleopError(
                                f"the {name} exited early (status {p.returncode}); see {logs / (name + '.log')}"
                            )
                    _progress(watch, time.monotonic() - t_run, args.duration)
                    next_check += 0.5
                if script is not None:
                    script.step(time.monotonic() - t_run, watch, may_start=elapsed < args.duration)
                time.sleep(0.05 if script is not None else max(next_check - time.monotonic(), 0.0))
            if sys.stderr.isatty():
                print(file=sys.stderr)
            # what the follower sent during the run and is still on its way (on a loaded machine the
            # subscription may lag by a second or more) is counted before the summary
            with watch.lock:
                watch.t_stop_ns = time.monotonic_ns()
            _wait_for(lambda: watch.newest_t_ns >= watch.t_stop_ns, 10.0, children)
            status = query_status(status_session, keys, 2.0)
            for _ in range(2):  # a node that did not answer in time is asked again, not reported missing
                if status["follower"] is not None and status["leaders"]:
                    break
                status = query_status(status_session, keys, 2.0)
            sub.undeclare()
            if logger is not None:
                logger.close()
                rec.flush()
                rec.disconnect()
        summary = _summary(watch, status, time.monotonic() - t_start)
        summary["study_metrics"] = watch.study_metrics(settings)
        summary["study_metrics_samples"] = len(watch.metric_states)
        summary["backend"] = (status.get("follower") or {}).get("backend")
        summary["widened_bounds"] = list(EMULATED_STALE_BOUNDS) if hardware else []
        summary["drops"] = script.report() if script is not None else []
        with watch.lock:
            summary["fault_episodes"] = [{k: v for k, v in e.items() if k not in ("tip", "tip_stopped")}
                                         for e in watch.fault_episodes]  # fmt: skip
        summary["logs"] = str(logs)
        summary["rrd"] = str(args.rrd) if args.rrd is not None else None
    finally:
        # the emulated lab only once the nodes have exited: the follower stops its robot first
        stop_children([p for p in children if p not in lab][::-1])
        stop_children(lab)
    print(format_summary(summary) if not args.json else jsonout.dumps(summary, indent=2))
    return 0 if summary["engaged"] else 1


def _wait_for(predicate, timeout_s: float, children) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        if any(p.poll() is not None for p in children):
            return False
        time.sleep(0.1)
    return False


def _progress(watch: Watch, elapsed: float, total: float) -> None:
    """One status line, rewritten in place on a terminal, every 5 s otherwise."""
    with watch.lock:
        m = watch.last
    tty = sys.stderr.isatty()
    if m is None or (not tty and int(elapsed * 2) % 10 != 0):
        return
    adaptive = ("x" if m.adaptive[0] else "-") + ("y" if m.adaptive[1] else "-")
    fs = "   -  " if m.fs_norm is None else f"{1e3 * m.fs_norm:6.1f}"
    depth = "  -  " if m.depth is None else f"{1e3 * m.depth:5.1f}"
    line = f"{elapsed:5.1f}/{total:.0f} s  {m.state:9s}  |Fs| {fs} mN  depth {depth} mm  adaptive {adaptive}"
    if m.fault:
        line += f"  FAULT: {m.fault}"
    print(f"\r{line}" if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)


def _summary(watch: Watch, status: dict, wall_s: float) -> dict:
    n = watch.fs_count
    follower = status.get("follower") or {}
    leaders = status.get("leaders") or []
    leader = leaders[0] if leaders else {}
    lat = leader.get("latency", {})
    flat = follower.get("latency", {})
    return {
        "engaged": watch.engaged_once,
        "samples": watch.count,
        "states": watch.states,
        "rtt_p50_ms": lat.get("rtt_p50_ms"),
        "rtt_p99_ms": lat.get("rtt_p99_ms"),
        "rtt_max_ms": lat.get("rtt_max_ms"),
        "one_way_ms": lat.get("one_way_p50_ms"),
        "clock_offset_ms": lat.get("offset_ms"),
        "servo_lost": flat.get("lost"),
        "servo_received": flat.get("received"),
        "measured_lost": lat.get("lost"),
        "measured_received": lat.get("received"),
        "max_fs_mN": 1e3 * watch.fs_max if n else math.nan,
        "mean_fs_mN": 1e3 * watch.fs_sum / n if n else math.nan,
        "pct_time_above_120mN": 100.0 * watch.fs_above / n if n else math.nan,
        "follower_mode": follower.get("mode"),
        "follower_deadline_misses": (follower.get("loop") or {}).get("deadline_misses"),
        "wall_s": wall_s,
    }


def format_summary(s: dict) -> str:
    def f(x, d=3):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{d}f}"

    return "\n".join(
        [
            f"demo: follower mode {s['follower_mode']}, backend {s.get('backend')}, "
            f"{s['samples']} follower samples watched",
            f"round trip (leader -> follower -> leader)  p50 {f(s['rtt_p50_ms'])} ms   p99 {f(s['rtt_p99_ms'])} ms"
            f"   max {f(s['rtt_max_ms'])} ms",
            f"one-way estimate                          {f(s['one_way_ms'])} ms"
            f" (clock offset {f(s['clock_offset_ms'])} ms)",
            f"samples lost                              servo_cr {s['servo_lost']} of {s['servo_received']},"
            f" measured {s['measured_lost']} of {s['measured_received']}",
            f"sclera force                              max {f(s['max_fs_mN'], 1)} mN"
            f"   mean {f(s['mean_fs_mN'], 1)} mN",
            f"time above 120 mN                         {f(s['pct_time_above_120mN'], 1)} %",
            f"follower loop deadline misses             {s['follower_deadline_misses']}",
            *_metric_lines(s.get("study_metrics") or {}, f),
            *_drop_lines(s.get("drops") or [], s.get("fault_episodes") or []),
            *(
                [f"widened for the emulators (same PC)      {', '.join(s['widened_bounds'])}"]
                if s.get("widened_bounds")
                else []
            ),
            f"logs                                      {s['logs']}",
            f"rerun recording                           {s['rrd'] or '-'}"
            + ("  (open it with: rerun " + s["rrd"] + ")" if s["rrd"] else ""),
        ]
    )


def _metric_lines(metrics: dict, f) -> list[str]:
    """The study's Table I metrics of the run, one line each, in the study's display units."""
    lines = []
    for key in METRICS:
        if key in metrics:
            heading, unit, factor = DISPLAY[key]
            lines.append(f"{'study: ' + heading:42s}{f(factor * metrics[key], 3)} {unit}")
    return lines


def _drop_lines(drops: list[dict], episodes: list[dict]) -> list[str]:
    """``--drop``: per outage, what the follower said, the reset, and the tip's motion in fault."""
    lines = []
    for d in drops:
        what = f"drop {d['device']} at {d['at_s']:g} s for {d['for_s']:g} s"
        line = f"{what:42s}{d['phase']} after {d['resets']} reset(s)" + (", following again" if d["resumed"] else "")
        lines.append(line + (f"; the follower said: {d['fault']}" if d.get("fault") else ""))
    for e in episodes:
        lines.append(f"{'  fault ' + format(e['start_s'], '.1f') + ' s':42s}{e['fault']}; tip moved "
                     f"{e['moved_mm']:.3f} mm, {e['moved_after_stop_mm']:.4f} mm after its stop")  # fmt: skip
    return lines
