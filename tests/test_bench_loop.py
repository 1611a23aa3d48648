"""The statistics of ``bench loop --ros-view``: pooled ratio, its interval, the quiet pairs."""

import math

from bench.loop import ros_view_stats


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
