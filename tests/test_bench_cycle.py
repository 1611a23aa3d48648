"""``sher-teleop bench cycle``'s instruction count (``--callgrind``), without valgrind."""

from __future__ import annotations

import subprocess
import sys

from tests.processes import ROOT


def test_bench_cycle_counts_the_calls_it_is_asked_to_count_and_reads_callgrinds_total():
    """``bench cycle --callgrind``'s pieces without valgrind (minutes under it): the counted run routes
    the one call it counts through ``operator.call`` (what callgrind's --toggle-collect collects), and
    the total is read from callgrind's output; asked for the Galil backend it refuses, clearly."""
    import operator

    from bench import cycle
    from common.config import load_config
    from sim.scripted import triangle_sweep

    routed = []
    real_call = operator.call

    def spy(f, *args):
        routed.append(getattr(f, "__name__", ""))
        return real_call(f, *args)

    operator.call = spy
    try:
        result = cycle.measure(load_config(), 150, triangle_sweep, verbose=False, counted="step")
    finally:
        operator.call = real_call
    assert routed == ["step"] * 150 and result["steps"] == 150
    assert cycle.TOTALS.search("events: Ir\nsummary: 123456\n").group(1) == "123456"
    out = subprocess.run([sys.executable, "-m", "sher_teleop", "bench", "cycle", "--callgrind", "--robot", "galil"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)  # fmt: skip
    assert out.returncode != 0 and "--callgrind counts the simulated robot's cycle only" in out.stderr
