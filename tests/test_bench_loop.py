"""The statistics of ``bench loop --ros-view``: pooled ratio, its interval, the quiet pairs."""

import contextlib
import math
import os
import signal

import pytest

from bench.loop import ros_view_stats
from tests.helpers import alive


def window(misses, cycles=10_000, bare_misses=0, bare_cycles=10_000):
    return {"misses": misses, "cycles": cycles, "bare_misses": bare_misses, "bare_cycles": bare_cycles}


def test_pooled_ratio_weights_windows_by_their_cycles():
    pairs = [{"off": window(10), "on": window(20)}, {"off": window(30, 30_000), "on": window(20, 10_000)}]
    s = ros_view_stats(pairs)
    assert math.isclose(s["off_miss_pct"], 100 * 40 / 40_000)
    assert math.isclose(s["on_miss_pct"], 100 * 40 / 20_000)
    assert math.isclose(s["ratio"], 2.0)
    assert s["ci95"] is None  # too few pairs for an interval


def test_interval_covers_the_ratio_and_narrows_with_agreeing_pairs():
    agreeing = [{"off": window(50), "on": window(55)} for _ in range(6)]
    s = ros_view_stats(agreeing)
    assert s["ci95"][0] <= s["ratio"] <= s["ci95"][1]
    assert math.isclose(s["ci95"][0], 1.1) and math.isclose(s["ci95"][1], 1.1)  # every resample the same
    scattered = [{"off": window(m), "on": window(n)} for m, n in ((10, 80), (90, 20), (50, 50), (30, 70), (70, 30))]
    lo, hi = ros_view_stats(scattered)["ci95"]
    assert lo < 1.0 < hi and hi - lo > 0.5


def test_quiet_pairs_leave_out_a_window_disturbed_by_another_process():
    pairs = [{"off": window(20, bare_misses=1), "on": window(22, bare_misses=2)} for _ in range(4)]
    pairs.append({"off": window(20, bare_misses=0), "on": window(900, bare_misses=800)})  # a burst in one window
    s = ros_view_stats(pairs, quiet_bare_pct=0.2)
    assert s["ratio"] > 5  # pooled over all pairs, the burst dominates
    assert s["quiet_pairs"] == 4
    assert math.isclose(s["quiet_ratio"], 1.1)


def test_no_miss_at_all_is_no_ratio_and_off_without_misses_is_infinite():
    assert math.isnan(ros_view_stats([{"off": window(0), "on": window(0)}])["ratio"])
    assert math.isinf(ros_view_stats([{"off": window(0), "on": window(3)}])["ratio"])
    s = ros_view_stats([{"off": window(5, bare_misses=500), "on": window(5, bare_misses=500)}])
    assert s["quiet_pairs"] == 0 and "quiet_ratio" not in s


def test_an_interval_over_resamples_without_an_off_miss_reaches_infinity_not_nan():
    """Found by review: quiet windows often have no follower miss; resamples of only those give an
    infinite ratio, and the linear percentile between two of them is nan (inf - inf)."""
    pairs = [{"off": window(off), "on": window(on)} for off, on in zip((0, 0, 0, 0, 2, 1), (1, 0, 0, 2, 0, 0))]
    lo, hi = ros_view_stats(pairs)["ci95"]
    assert lo <= 1.0 and hi == math.inf


READY_LINE = "ROS 2 view of sher/sher21: node /sher_teleop_view, domain 0, 9 topics"  # as sher-teleop ros logs it


class _Clock:
    """Virtual time for ``compare_ros_view``: ``sleep`` advances it and writes what fell due."""

    def __init__(self) -> None:
        self.t = 1000.0
        self.due: list[tuple[float, object, str]] = []  # (time, path, text appended then)

    def monotonic(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt
        for item in [d for d in self.due if d[0] <= self.t]:
            self.due.remove(item)
            with open(item[1], "a") as f:
                f.write(item[2])


class _Proc:
    def __init__(self, clock: _Clock, stop=None) -> None:
        self.clock, self.stop, self.returncode = clock, stop, None

    def poll(self):
        return self.returncode

    def terminate(self) -> None:
        if self.returncode is None and self.stop is not None:
            self.stop()
        self.returncode = 0

    def wait(self, timeout=None) -> int:
        return 0


def _fake_bench(monkeypatch, tmp_path, view_start_s: float, bare_s: float | None = None):
    """``compare_ros_view`` against fakes: a follower missing nothing, a bare loop whose timeline
    ends after ``bare_s`` (its duration argument by default), a view up ``view_start_s`` after it started."""
    import bench.loop as loop

    clock = _Clock()
    views: list[dict] = []  # per view: when it was started and said it runs
    queries: list[float] = []

    class Kids:
        dir = tmp_path

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def start(self, name, *args, module="sher_teleop"):
            log = tmp_path / f"{name}.log"
            log.write_text("")
            if name == "bare":
                t0, until = clock.t, clock.t + (float(args[1]) if bare_s is None else bare_s)
                log.write_text(f"{t0:.6f} 0 0\n")

                def stop():
                    t, lines = t0, []
                    while t <= min(clock.t, until):
                        lines.append(f"{t:.6f} {round(1000 * (t - t0))} 0\n")
                        t += 0.5
                    log.write_text("".join(lines))

                return _Proc(clock, stop)
            views.append({"started": clock.t, "ready": clock.t + view_start_s})
            clock.due.append((clock.t + view_start_s, log, f"INFO sher: {READY_LINE}\n"))
            return _Proc(clock)

    def status(session, keys, timeout):
        queries.append(clock.t)
        return {"follower": {"loop": {"cycles": round(1000 * clock.t), "deadline_misses": 0}}}

    monkeypatch.setattr(loop, "time", clock)
    monkeypatch.setattr(loop, "Children", Kids)
    monkeypatch.setattr(loop, "start_nodes", lambda *a, **k: None)
    monkeypatch.setattr(loop, "open_session", lambda config: contextlib.nullcontext())
    monkeypatch.setattr(loop, "build_config", lambda *a, **k: None)
    monkeypatch.setattr(loop, "_wait_following", lambda *a: None)
    monkeypatch.setattr(loop, "query_status", status)
    return loop, views, queries


def test_a_ros_view_slower_to_start_than_the_settling_time_is_in_no_window(monkeypatch, tmp_path):
    """Found by review: the window began SETTLE_S after the view was started, whether or not it
    was up (on a loaded machine its imports take longer): its start-up was counted as the view's cost."""
    import bench.loop as loop

    slow = loop.SETTLE_S + 3.0
    loop, views, queries = _fake_bench(monkeypatch, tmp_path, view_start_s=slow)
    result = loop.compare_ros_view(5.0, False, (), 10.0, 2)
    assert result["pairs"] == 2 and len(views) == 2
    for v in views:  # the first status query after each view started opens its window
        t0 = min(t for t in queries if t > v["started"])
        assert t0 >= v["ready"] + loop.SETTLE_S, (t0, v)


def test_a_window_the_bare_loop_did_not_cover_is_refused_not_counted_quiet(monkeypatch, tmp_path):
    """np.interp clamps past the timeline's end: a window after the bare loop ended read 0 of its
    misses in 0 cycles, and so a quiet pair."""
    loop, _, _ = _fake_bench(monkeypatch, tmp_path, view_start_s=1.0, bare_s=12.0)
    with pytest.raises(RuntimeError, match="does not cover"):
        loop.compare_ros_view(5.0, False, (), 10.0, 2)


@pytest.mark.network  # starts processes
def test_a_bench_stopped_with_sigterm_stops_its_children():
    """Found by review: SIGTERM (a timeout, the lead's kill) ended a bench without its ``with
    Children()`` exit, leaving the nodes, the bare loop and any ROS view running."""
    import subprocess
    import sys
    import time

    script = (
        "import time\nfrom bench.procs import Children\nwith Children() as kids:\n"
        "    p = kids.start('sleeper', '-n', '1', 'import time; time.sleep(60)', module='timeit')\n"
        "    print(p.pid, flush=True)\n    time.sleep(60)\n"
    )
    bench = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(bench.stdout.readline())
    try:
        assert alive(child)
        bench.terminate()
        bench.wait(30)
        deadline = time.monotonic() + 10  # Children.stop: SIGTERM, then SIGKILL after 10 s
        while alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(child), "the bench's child outlived it"
    finally:
        bench.kill()
        if alive(child):
            os.kill(child, signal.SIGKILL)
