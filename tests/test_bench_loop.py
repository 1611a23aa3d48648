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
    assert all(math.isnan(x) for x in ros_view_stats([{"off": window(0), "on": window(0)}] * 4)["ci95"])
    assert math.isinf(ros_view_stats([{"off": window(0), "on": window(3)}])["ratio"])
    s = ros_view_stats([{"off": window(5, bare_misses=500), "on": window(5, bare_misses=500)}])
    assert s["quiet_pairs"] == 0 and "quiet_ratio" not in s


def test_an_interval_over_resamples_without_an_off_miss_reaches_infinity_not_nan():
    """Found by review: quiet windows often have no follower miss; resamples of only those give an
    infinite ratio, and the linear percentile between two of them is nan (inf - inf)."""
    pairs = [{"off": window(off), "on": window(on)} for off, on in zip((0, 0, 0, 0, 2, 1), (1, 0, 0, 2, 0, 0))]
    lo, hi = ros_view_stats(pairs)["ci95"]
    assert lo <= 1.0 and hi == math.inf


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


def _fake_bench(
    monkeypatch,
    tmp_path,
    view_start_s: float,
    bare_s: float | None = None,
    rows_per_s: float = 100.0,
    rows_for_s: float = math.inf,
):
    """``compare_ros_view`` against fakes: a follower missing nothing, a bare loop whose timeline
    ends after ``bare_s`` (its duration argument by default), a view switch up ``view_start_s``
    after it was switched on, publishing ``rows_per_s`` for ``rows_for_s`` after it was up."""
    import bench.loop as loop

    clock = _Clock()
    views: list[dict] = []  # per switching on: when it was asked and was up, and when it was switched off
    queries: list[float] = []

    class Kids:
        dir = tmp_path

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def start(self, name, *args, module="sher_teleop", pipes=False):
            assert name == "bare"
            log = tmp_path / f"{name}.log"
            t0, until = clock.t, clock.t + (float(args[1]) if bare_s is None else bare_s)
            log.write_text(f"{t0:.6f} 0 0\n")

            def stop():
                t, lines = t0, []
                while t <= min(clock.t, until):
                    lines.append(f"{t:.6f} {round(1000 * (t - t0))} 0\n")
                    t += 0.5
                log.write_text("".join(lines))

            return _Proc(clock, stop)

    class Switch:
        def __init__(self, kids, endpoint, rate_hz):
            pass

        def on(self):
            views.append({"asked": clock.t})
            clock.sleep(view_start_s)
            views[-1]["up"] = clock.t

        def rows(self):
            return round(rows_per_s * min(clock.t - views[-1]["up"], rows_for_s))

        def off(self):
            views[-1]["off"] = clock.t
            return self.rows()

    def status(session, keys, timeout):
        queries.append(clock.t)
        return {"follower": {"loop": {"cycles": round(1000 * clock.t), "deadline_misses": 0}}}

    monkeypatch.setattr(loop, "time", clock)
    monkeypatch.setattr(loop, "Children", Kids)
    monkeypatch.setattr(loop, "ViewSwitch", Switch)
    monkeypatch.setattr(loop, "start_nodes", lambda *a, **k: None)
    monkeypatch.setattr(loop, "open_session", lambda config: contextlib.nullcontext())
    monkeypatch.setattr(loop, "build_config", lambda *a, **k: None)
    monkeypatch.setattr(loop, "_wait_following", lambda *a: None)
    monkeypatch.setattr(loop, "query_status", status)
    return loop, views, queries


def test_each_window_is_settled_after_the_view_was_up_or_closed_and_none_spans_a_switch(monkeypatch, tmp_path):
    """Found by review (of the bench's first form): a window began SETTLE_S after the view was
    started, whether or not it was up (on a loaded machine its start takes longer)."""
    import bench.loop as loop

    slow = loop.SETTLE_S + 3.0
    loop, views, queries = _fake_bench(monkeypatch, tmp_path, view_start_s=slow)
    result = loop.compare_ros_view(5.0, False, (), 10.0, 3)
    assert result["pairs"] == 3 and len(views) == 3
    assert [w["view"] for w in result["windows"]] == ["off", "on", "on", "off", "off", "on"]  # counterbalanced
    for v in views:
        t0 = min(t for t in queries if t > v["asked"])  # the first status query after switching on opens its window
        assert t0 >= v["up"] + loop.SETTLE_S, (t0, v)
        t1 = max(t for t in queries if t <= v["off"])  # ... and the window closes before switching off
        assert t1 - t0 >= 5.0
    for v in views[:-1]:  # an off window after an on one starts SETTLE_S after the view was closed
        later = [t for t in queries if t > v["off"]]
        if later:
            assert min(later) >= v["off"] + loop.SETTLE_S


def test_a_view_that_did_not_publish_is_refused_not_counted_as_on(monkeypatch, tmp_path):
    """A view that never received the follower's samples would make "on" a second "off"; one that
    published fewer than asked (a busy machine: it runs at nice 10) is counted, at the rate it had."""
    loop, _, _ = _fake_bench(monkeypatch, tmp_path, view_start_s=0.1, rows_per_s=0.0)
    with pytest.raises(RuntimeError, match="published nothing"):
        loop.compare_ros_view(5.0, False, (), 100.0, 2)
    loop, _, _ = _fake_bench(monkeypatch, tmp_path, view_start_s=0.1, rows_per_s=100.0, rows_for_s=0.5)
    with pytest.raises(RuntimeError, match="published nothing"):  # only while settling, none in the window
        loop.compare_ros_view(5.0, False, (), 100.0, 2)
    loop, _, _ = _fake_bench(monkeypatch, tmp_path, view_start_s=0.1, rows_per_s=40.0)
    result = loop.compare_ros_view(5.0, False, (), 100.0, 2)
    assert 35.0 < result["view_published_hz"] <= 40.0  # inside the windows, not their settling


def test_a_window_the_bare_loop_did_not_cover_is_refused_not_counted_quiet(monkeypatch, tmp_path):
    """np.interp clamps past the timeline's end: a window after the bare loop ended read 0 of its
    misses in 0 cycles, and so a quiet pair."""
    loop, _, _ = _fake_bench(monkeypatch, tmp_path, view_start_s=1.0, bare_s=12.0)
    with pytest.raises(RuntimeError, match="does not cover"):
        loop.compare_ros_view(5.0, False, (), 10.0, 2)


@pytest.mark.network  # a Zenoh session
def test_the_view_switch_opens_a_view_and_closes_it_with_its_session(tmp_path):
    """``serve_view`` as the bench drives it: on, the view's node is on the bus (its liveliness
    token) and publishes the follower's samples; off, its session is gone; a wrong command is refused."""
    import io
    import threading
    import time
    from dataclasses import replace

    import zenoh

    from bench.loop import serve_view
    from bench.procs import bare_zenoh_config
    from bridge.session import free_port
    from common.codec import encode_measured
    from common.keys import Keys
    from tests.processes import wait_until
    from tests.test_codec import MEASURED

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    follower = zenoh.open(bare_zenoh_config(listen=[endpoint]))
    tokens = follower.liveliness().declare_subscriber("@ros2_lv/**", history=True)
    commands = _Commands()
    out = io.StringIO()
    server = threading.Thread(target=serve_view, args=(endpoint, 200.0, commands, out, False), daemon=True)
    try:
        server.start()
        commands.send("on")
        wait_until(lambda: "on\n" in out.getvalue(), 20, "the view on")
        seen = wait_until(tokens.try_recv, 20, "a liveliness token of the view")
        assert "/NN/" in str(seen.key_expr)  # the node's own token
        for seq in range(300):
            follower.put(Keys().measured, encode_measured(replace(MEASURED, seq=seq + 1)))
            time.sleep(0.002)
        commands.send("rows")
        wait_until(lambda: "rows " in out.getvalue(), 20, "the rows answer")
        commands.send("off")
        wait_until(lambda: "off " in out.getvalue(), 20, "the view off")
        rows = int(out.getvalue().split("off ")[1].split()[0])
        assert rows > 0
        wait_until(lambda: not list(follower.info.peers_zid()), 20, "the view's session closed")
        commands.send("off")  # already off
        wait_until(lambda: "error 'off'" in out.getvalue(), 20, "the refusal of a second off")
    finally:
        commands.close()
        server.join(10)
        tokens.undeclare()
        follower.close()
    assert out.getvalue().startswith("ready\n")


class _Commands:
    """Lines for ``serve_view``, as its stdin gives them."""

    def __init__(self) -> None:
        import queue

        self._q = queue.Queue()

    def send(self, line: str) -> None:
        self._q.put(line + "\n")

    def close(self) -> None:
        self._q.put(None)

    def __iter__(self):
        while (line := self._q.get()) is not None:
            yield line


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


def test_cpu_seconds_counts_a_process_s_own_work():
    """``bench loop``'s CPU share: user plus system time of a process from /proc, growing with work."""
    import os
    import time

    from bench.loop import cpu_seconds

    before, t0 = cpu_seconds(os.getpid()), time.process_time()
    while time.process_time() - t0 < 0.2:  # 0.2 s of this process's CPU
        pass
    spent = cpu_seconds(os.getpid()) - before
    assert 0.15 <= spent <= 1.0, spent
