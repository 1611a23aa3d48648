"""``sher-teleop bench loop``: deadline misses of the follower's 1 kHz loop, with the
leader running, against a bare sleep loop of the same period run at the same time.

A deadline miss is a cycle starting more than one period late (both loops count the same
way and resynchronise after a stall). The three processes (follower, leader, bare loop)
share this machine's cores for the same ``--duration``, under the same scheduling policy
(the nodes' default: all three SCHED_FIFO at priority 20; ``--no-realtime``: all three on
the normal scheduler); last line JSON with ``ratio`` = our
miss rate / the bare loop's miss rate.

``--ros-view HZ`` starts the nodes, the bare loop and a ROS view process once, then runs
``--rounds`` pairs of windows of ``--duration`` with the view switched off and on (``ViewSwitch``:
on, it runs ``sher-teleop ros``'s ``RosView`` at HZ in a Zenoh session of its own; off, it has
no session at all), the order counterbalanced (off-on, then on-off); each window begins
``SETTLE_S`` after the view was up, or closed. It reports the follower's miss rate with the view
on over off, pooled over the pairs, with a 95 % bootstrap interval over the pairs, and the same
over the quiet pairs only: those in which the bare loop, which runs through every window and sees
only the machine's load, missed at most ``QUIET_BARE_PCT`` in both windows (another process's
burst is then in neither).
"""

from __future__ import annotations

import json
import math
import os
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.procs import Children, free_port, start_nodes
from bridge.session import build_config, open_session, query_status
from common import jsonout
from common.clock import PeriodicLoop
from common.config import load_config
from common.keys import Keys

SETTLE_S = 1.0  # after the ROS view is up (its session and declarations) or closed, before a window
READY_S = 90.0  # the view process's imports, or its session and publishers, on a loaded machine, at most
QUIET_BARE_PCT = 0.2  # a window whose bare loop missed more than this was disturbed by something else


def bare_loop(seconds: float, rate_hz: float = 1000.0, timeline=None) -> tuple[int, int]:
    """(cycles, misses) of the nodes' own loop with nothing to do in its cycles; with
    ``timeline``, called with (monotonic s, cycles, misses) every 0.5 s."""
    loop = PeriodicLoop(rate_hz)
    if timeline is None:
        loop.run(lambda now: None, duration_s=seconds)
    else:
        marks = {"next": 0.0}

        def cycle(now: float) -> None:
            if now >= marks["next"]:
                timeline(now, loop.cycles, loop.misses)
                marks["next"] = now + 0.5

        loop.run(cycle, duration_s=seconds)
        timeline(time.monotonic(), loop.cycles, loop.misses)
    return loop.cycles, loop.misses


if __name__ == "__main__" and len(sys.argv) >= 3 and sys.argv[1] in ("bare", "bare-timeline"):
    if len(sys.argv) == 4:  # same scheduling as the nodes under test
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[3])))
    if sys.argv[1] == "bare":
        print(jsonout.dumps(dict(zip(("cycles", "misses"), bare_loop(float(sys.argv[2]))))))
    else:  # one line per half second: the windows are cut out of it afterwards (CLOCK_MONOTONIC is the host's)
        bare_loop(float(sys.argv[2]), timeline=lambda t, c, m: print(f"{t:.6f} {c} {m}", flush=True))
    sys.exit(0)


def serve_view(endpoint: str, rate_hz: float, commands=None, out=None, niced: bool = True) -> None:
    """The child of ``ViewSwitch``: a ROS view switched by the lines of ``commands`` (stdin).
    ``on``: a Zenoh session to ``endpoint`` and a ``RosView`` in it at ``rate_hz``, built and niced
    as ``sher-teleop ros`` does, publishing on a thread of its own; answered ``on`` once they are up.
    ``off``: the view and its session closed (the nodes then see nothing of it); answered ``off
    <rows published>``; ``rows``, while on: answered ``rows <published so far>``. Anything else is
    answered ``error ...``; the end of ``commands`` ends it. ``niced`` False: not niced (in a test's
    own process, whose later threads would inherit it)."""
    from bridge.ros_messages import default_namespace, typestore
    from bridge.ros_view import RosView

    commands = sys.stdin if commands is None else commands
    out = sys.stdout if out is None else out
    config = load_config()
    if niced and config.ros.view_nice:
        os.nice(config.ros.view_nice)  # as ``sher-teleop ros``: before any session, whose threads inherit it
    keys = Keys("sher21")
    typestore()  # ROS 2's message types (tens of seconds of a loaded core): before "ready", not in the first "on"
    running = None
    print("ready", file=out, flush=True)
    try:
        for line in commands:
            command = line.strip()
            if command == "on" and running is None:
                session = open_session(build_config(None, ["tcp/127.0.0.1:0"], [endpoint], multicast=False))
                offset_ns = time.time_ns() - time.monotonic_ns()
                view = RosView(session, keys, default_namespace(keys.robot), config.ros.domain_id, rate_hz, offset_ns)
                stop = threading.Event()
                thread = threading.Thread(target=view.run, args=(stop,), name="ros-view", daemon=True)
                thread.start()
                running = (session, view, stop, thread)
                print("on", file=out, flush=True)
            elif command == "rows" and running is not None:
                print(f"rows {running[1].rows}", file=out, flush=True)
            elif command == "off" and running is not None:
                print(f"off {_close_view(*running)}", file=out, flush=True)
                running = None
            else:
                print(f"error {command!r} with the view {'on' if running else 'off'}", file=out, flush=True)
    finally:
        if running is not None:
            _close_view(*running)


def _close_view(session, view, stop: threading.Event, thread: threading.Thread) -> int:
    """Stop and close a view and its session; the rows it published."""
    stop.set()
    thread.join(30)
    view.close()
    session.close()
    return view.rows


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "view":
    serve_view(sys.argv[2], float(sys.argv[3]))
    sys.exit(0)


class ViewSwitch:
    """A ROS view beside the nodes, switched on and off (``serve_view`` in a child process).

    Off, the view has no Zenoh session: the nodes send it nothing and it takes no CPU. Its
    process's imports (a core for a second or two) are paid once, before any window, so windows
    can be short and many: the follower's own miss rate drifts over minutes with the machine
    (the host's other load), and short windows side by side see the same drift."""

    def __init__(self, kids: Children, endpoint: str, rate_hz: float) -> None:
        self.proc = kids.start("view", "view", endpoint, f"{rate_hz:g}", module="bench.loop", pipes=True)
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, name="view-switch", daemon=True).start()
        self._answer("ready")

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put("")  # the view process ended

    def _answer(self, word: str) -> list[str]:
        try:
            line = self._lines.get(timeout=READY_S)
        except queue.Empty:
            raise RuntimeError(f"the ROS view did not answer {word!r} within {READY_S:g} s") from None
        fields = line.split()
        if not fields or fields[0] != word:
            raise RuntimeError(f"the ROS view answered {line.strip()!r} to {word!r} (exit code {self.proc.poll()})")
        return fields[1:]

    def _command(self, word: str) -> list[str]:
        try:
            self.proc.stdin.write(word + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError):
            raise RuntimeError(f"the ROS view exited (code {self.proc.poll()})") from None
        return self._answer(word)

    def on(self) -> None:
        """Once the view's session is open and its subscriptions, publishers and tokens declared."""
        self._command("on")

    def rows(self) -> int:
        """The rows the view has published since it was switched on."""
        return int(self._command("rows")[0])

    def off(self) -> int:
        """Once the view and its session are closed; the rows it published while on."""
        return int(self._command("off")[0])


def _wait_following(session, keys: Keys, kids: Children) -> dict:
    """The follower's status once it follows the leader (``RuntimeError`` after 90 s)."""
    deadline = time.monotonic() + 90  # a loaded machine takes long to import and connect
    while time.monotonic() < deadline:
        f = query_status(session, keys, 1.0)["follower"]
        if f and f["state"] == "following":
            return f
        time.sleep(0.2)
    raise RuntimeError(f"the nodes did not start; logs in {kids.dir}")


def cpu_seconds(pid: int) -> float:
    """User plus system CPU time (s) of process ``pid`` so far, all its threads (proc(5): stat
    fields 14 and 15, in clock ticks)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(seconds: float, realtime: bool, overrides=()) -> dict:
    """One run: the nodes and the bare loop; the nodes' CPU share read from /proc over the window."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("sher21")
    with Children() as kids:
        start_nodes(kids, endpoint, realtime, follower_overrides=overrides)
        follower, leader = kids.procs[0].pid, kids.procs[1].pid
        with open_session(build_config(None, [], [endpoint], multicast=False)) as session:
            start = _wait_following(session, keys, kids)["loop"]
            bare = kids.start("bare", "bare", str(seconds), *(("20",) if realtime else ()), module="bench.loop")
            t0, cpu0 = time.monotonic(), (cpu_seconds(follower), cpu_seconds(leader))
            time.sleep(seconds)
            t1, cpu1 = time.monotonic(), (cpu_seconds(follower), cpu_seconds(leader))
            end = query_status(session, keys, 2.0)["follower"]["loop"]
            bare.wait(30)
        bare_result = json.loads((kids.dir / "bare.log").read_text().strip().splitlines()[-1])
    cycles = end["cycles"] - start["cycles"]
    misses = end["deadline_misses"] - start["deadline_misses"]
    result = {
        "bench": "loop",
        "realtime": realtime,
        "seconds": seconds,
        "ours_cycles": cycles,
        "ours_misses": misses,
        "ours_miss_pct": 100.0 * misses / max(cycles, 1),
        "baseline_cycles": bare_result["cycles"],
        "baseline_misses": bare_result["misses"],
        "baseline_miss_pct": 100.0 * bare_result["misses"] / max(bare_result["cycles"], 1),
        "follower_cpu_cores": (cpu1[0] - cpu0[0]) / (t1 - t0),  # target <= 0.30
        "leader_cpu_cores": (cpu1[1] - cpu0[1]) / (t1 - t0),  # target <= 0.20
        "cycle_us_p50": end["cycle_us_p50"],  # the follower's own window (its last 2000 cycles)
        "cycle_us_p99": end["cycle_us_p99"],  # target <= 400
    }
    # null (not Infinity, which is not JSON) when the bare loop missed nothing: no ratio to give
    result["ratio"] = result["ours_miss_pct"] / result["baseline_miss_pct"] if result["baseline_misses"] else None
    return result


def _print(result: dict, label: str = "") -> None:
    print(f"{label}follower loop   {result['ours_misses']} misses in {result['ours_cycles']} cycles "
          f"({result['ours_miss_pct']:.3f} %)")  # fmt: skip
    print(f"{label}bare sleep loop {result['baseline_misses']} misses in {result['baseline_cycles']} cycles "
          f"({result['baseline_miss_pct']:.3f} %)")  # fmt: skip
    ratio = result["ratio"]
    print(f"{label}ratio           " + (f"{ratio:.2f}" if ratio is not None else "none: the bare loop missed nothing")
          + "  (target <= 2)")  # fmt: skip
    if "follower_cpu_cores" in result:
        print(f"{label}CPU, from /proc: follower {result['follower_cpu_cores']:.2f} of a core (target <= 0.30), "
              f"leader {result['leader_cpu_cores']:.2f} (target <= 0.20); the follower's cycle p50 "
              f"{result['cycle_us_p50']:.0f} us, p99 {result['cycle_us_p99']:.0f} us (target <= 400)")  # fmt: skip


def ros_view_stats(pairs: list[dict], quiet_bare_pct: float = QUIET_BARE_PCT, resamples: int = 2000,
                   seed: int = 0) -> dict:  # fmt: skip
    """The view's effect from paired windows: each pair ``{"off": w, "on": w}`` with, per window,
    ``cycles``/``misses`` of the follower and ``bare_cycles``/``bare_misses`` of the bare loop.

    ``ratio``: the follower's pooled miss rate on over off; ``ci95``: its 2.5 and 97.5
    percentiles over ``resamples`` bootstrap draws of the pairs (None with fewer than 3 pairs);
    ``quiet_*``: the same over the pairs whose two windows' bare loops missed at most
    ``quiet_bare_pct``. A ratio whose off rate is zero is inf (nan if on is zero too)."""

    def pooled(ps: list[dict]) -> dict:
        out = {}
        for which in ("off", "on"):
            misses = sum(p[which]["misses"] for p in ps)
            cycles = sum(p[which]["cycles"] for p in ps)
            bare = sum(p[which]["bare_misses"] for p in ps), sum(p[which]["bare_cycles"] for p in ps)
            out[f"{which}_miss_pct"] = 100.0 * misses / max(cycles, 1)
            out[f"{which}_bare_miss_pct"] = 100.0 * bare[0] / max(bare[1], 1)
        off, on = out["off_miss_pct"], out["on_miss_pct"]
        out["ratio"] = on / off if off > 0 else (float("nan") if on == 0 else float("inf"))
        return out

    def interval(ps: list[dict]) -> list[float] | None:
        if len(ps) < 3:
            return None
        rng = np.random.default_rng(seed)
        draws = [pooled([ps[j] for j in rng.integers(len(ps), size=len(ps))])["ratio"] for _ in range(resamples)]
        if np.isnan(draws).all():  # no miss at all in any resample: no ratio, and no interval
            return [math.nan, math.nan]
        # not interpolated: between two infinite draws (no off miss in the resample) linear gives nan, not inf
        return [float(x) for x in np.nanpercentile(draws, [2.5, 97.5], method="inverted_cdf")]

    def bare_pct(w: dict) -> float:
        return 100.0 * w["bare_misses"] / max(w["bare_cycles"], 1)

    quiet = [p for p in pairs if max(bare_pct(p["off"]), bare_pct(p["on"])) <= quiet_bare_pct]
    result = {"pairs": len(pairs), **pooled(pairs), "ci95": interval(pairs), "quiet_bare_pct": quiet_bare_pct,
              "quiet_pairs": len(quiet)}  # fmt: skip
    if quiet:
        q = pooled(quiet)
        result.update({"quiet_ratio": q["ratio"], "quiet_off_miss_pct": q["off_miss_pct"],
                       "quiet_on_miss_pct": q["on_miss_pct"], "quiet_ci95": interval(quiet)})  # fmt: skip
    return result


def _bare_at(timeline: list[tuple[float, int, int]], t: float) -> tuple[float, float]:
    """The bare loop's (cycles, misses) at monotonic time ``t``, interpolated in its timeline."""
    times = [row[0] for row in timeline]
    return (float(np.interp(t, times, [row[1] for row in timeline])),
            float(np.interp(t, times, [row[2] for row in timeline])))  # fmt: skip


def _loop_counters(session, keys: Keys, tries: int = 5) -> tuple[float, dict]:
    """(monotonic s, the follower's ``loop`` status); asked again if a reply is late (a loaded machine)."""
    for _ in range(tries):
        t = time.monotonic()
        follower = query_status(session, keys, 2.0)["follower"]
        if follower is not None:  # read by the follower between the query and its reply (seconds when loaded)
            return (t + time.monotonic()) / 2, follower["loop"]
    raise RuntimeError(f"the follower did not answer its status {tries} times in a row")


def _timeline(text: str) -> list[tuple[float, ...]]:
    """The bare loop's timeline in its log: (monotonic s, cycles, misses) lines, anything else skipped."""
    rows = []
    for line in text.splitlines():
        try:
            row = tuple(float(x) for x in line.split())
        except ValueError:
            continue
        if len(row) == 3:
            rows.append(row)
    return rows


def _wait_logged(proc, log: Path, ready, name: str) -> None:
    """Until ``ready`` (of the text) holds for what ``proc`` logged (the bare loop its first line)."""
    deadline = time.monotonic() + READY_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{name} exited; its log: {log}")
        if log.exists() and ready(log.read_text(errors="replace")):
            return
        time.sleep(0.1)
    raise RuntimeError(f"{name} did not start within {READY_S:g} s; its log: {log}")


def compare_ros_view(seconds: float, realtime: bool, overrides, ros_view_hz: float, rounds: int) -> dict:
    """The nodes, the bare loop and a ``ViewSwitch`` started once; ``rounds`` pairs of windows with the
    view off and on (off-on, then on-off, ...); ``ros_view_stats`` of them, with every window listed."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("sher21")
    windows: list[dict] = []
    with Children() as kids:
        start_nodes(kids, endpoint, realtime, follower_overrides=overrides)
        with open_session(build_config(None, [], [endpoint], multicast=False)) as session:
            _wait_following(session, keys, kids)
            total = READY_S + 2 * rounds * (seconds + SETTLE_S + READY_S) + 30.0  # stopped below, after the windows
            bare = kids.start("bare", "bare-timeline", str(total), *(("20",) if realtime else ()), module="bench.loop")
            _wait_logged(bare, kids.dir / "bare.log", _timeline, "the bare loop")  # its timeline begins (imports first)
            switch = ViewSwitch(kids, endpoint, ros_view_hz)  # its imports, before any window
            time.sleep(2.0)
            for i in range(rounds):
                for which in ("off", "on") if i % 2 == 0 else ("on", "off"):
                    if which == "on":
                        switch.on()
                    time.sleep(SETTLE_S)
                    rows0 = switch.rows() if which == "on" else 0
                    t0, start = _loop_counters(session, keys)
                    time.sleep(seconds)
                    t1, end = _loop_counters(session, keys)
                    window = {"round": i + 1, "view": which, "t0": t0, "t1": t1,
                              "cycles": end["cycles"] - start["cycles"],
                              "misses": end["deadline_misses"] - start["deadline_misses"]}  # fmt: skip
                    if which == "on":
                        window["view_rows"] = switch.rows() - rows0  # published inside the window itself
                        window["view_hz"] = window["view_rows"] / (t1 - t0)
                        switch.off()
                        if window["view_rows"] == 0:  # no follower sample in the window: "on" would be a second "off"
                            raise RuntimeError(
                                f"the ROS view published nothing in round {i + 1}'s window; see {kids.dir}"
                            )
                    windows.append(window)
            time.sleep(1.0)  # the bare loop's timeline (a line every 0.5 s) past the last window's end
            bare.terminate()
            bare.wait(10)
        timeline = _timeline((kids.dir / "bare.log").read_text(errors="replace"))
    if len(timeline) < 2:
        raise RuntimeError(f"the bare loop reported nothing; its log: {kids.dir}/bare.log")
    pairs: dict[int, dict] = {}
    for w in windows:
        if not timeline[0][0] <= w["t0"] < w["t1"] <= timeline[-1][0]:  # np.interp would clamp: 0 misses, "quiet"
            raise RuntimeError(f"the bare loop's timeline does not cover round {w['round']}; see {kids.dir}/bare.log")
        (c0, m0), (c1, m1) = _bare_at(timeline, w["t0"]), _bare_at(timeline, w["t1"])
        w["bare_cycles"], w["bare_misses"] = round(c1 - c0), round(m1 - m0)
        pairs.setdefault(w["round"], {})[w["view"]] = w
        rate = f", the view at {w['view_hz']:.0f} Hz" if "view_hz" in w else ""
        print(f"round {w['round']} ROS view {w['view']:3} follower {w['misses']:4} misses in {w['cycles']} cycles "
              f"({100 * w['misses'] / max(w['cycles'], 1):.3f} %), bare loop {w['bare_misses']} in "
              f"{w['bare_cycles']}{rate}")  # fmt: skip
    stats = ros_view_stats(list(pairs.values()))
    on = [w for w in windows if w["view"] == "on"]
    stats["view_published_hz"] = float(np.mean([w["view_hz"] for w in on])) if on else None
    return {"bench": "loop", "realtime": realtime, "seconds": seconds, "rounds": rounds, "ros_view_hz": ros_view_hz,
            **stats, "windows": [{k: v for k, v in w.items() if k not in ("t0", "t1")} for w in windows]}  # fmt: skip


def main(seconds: float = 30.0, realtime: bool = True, overrides=(), ros_view_hz: float | None = None,
         rounds: int = 2) -> dict:  # fmt: skip
    """The follower's deadline misses against the bare loop; with ``ros_view_hz``, ``rounds`` pairs
    of windows without and with the ROS 2 view beside the nodes (``compare_ros_view``)."""
    if ros_view_hz is None:
        result = measure(seconds, realtime, overrides)
        _print(result)
        print(jsonout.dumps(result))
        return result
    if rounds < 1:
        raise ValueError(f"--rounds {rounds}: at least one pair of windows")
    result = compare_ros_view(seconds, realtime, overrides, ros_view_hz, rounds)
    ci = result["ci95"]
    print(
        f"follower misses, ROS view off {result['off_miss_pct']:.3f} % (bare loop {result['off_bare_miss_pct']:.3f} "
        f"%), on at {ros_view_hz:g} Hz {result['on_miss_pct']:.3f} % (bare loop {result['on_bare_miss_pct']:.3f} %)"
    )
    print(f"the view published {result['view_published_hz']:.0f} rows a second while on (asked {ros_view_hz:g})")
    print(f"ratio on / off  {result['ratio']:.2f}  (target <= 1.2)"
          + (f", 95 % interval over the pairs {ci[0]:.2f}-{ci[1]:.2f}" if ci else ""))  # fmt: skip
    if result["quiet_pairs"]:
        qci = result["quiet_ci95"]
        print(
            f"quiet pairs (bare loop <= {QUIET_BARE_PCT} % in both): {result['quiet_pairs']} of {result['pairs']}, "
            f"ratio {result['quiet_ratio']:.2f}" + (f", 95 % interval {qci[0]:.2f}-{qci[1]:.2f}" if qci else "")
        )
    else:
        print(f"no quiet pair (bare loop <= {QUIET_BARE_PCT} % in both windows): the machine was busy throughout")
    print(jsonout.dumps(result))
    return result
