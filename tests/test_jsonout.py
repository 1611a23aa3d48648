"""What the command line and the benchmarks print as JSON is JSON: no ``NaN``, which ``jq`` refuses."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from common import jsonout
from common.latency import LatencyWindow
from tests.processes import ROOT


def strict(text: str):
    def refuse(name):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_figures_that_do_not_exist_are_null_at_any_depth():
    value = {"p50": math.nan, "ratio": math.inf, "ok": 1.5, "n": 3, "interval": None, "name": "NaN",
             "rows": [(1.0, -math.inf), {"x": np.float64("nan")}]}  # fmt: skip
    expected = {"p50": None, "ratio": None, "ok": 1.5, "n": 3, "interval": None, "name": "NaN",
                "rows": [[1.0, None], {"x": None}]}  # fmt: skip
    assert strict(jsonout.dumps(value)) == expected
    assert strict(jsonout.dumps(np.float64(2.5))) == 2.5
    assert strict(jsonout.dumps({math.nan: 1, math.inf: 2, 1.5: 3})) == {"NaN": 1, "Infinity": 2, "1.5": 3}


@pytest.mark.parametrize("path", sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "bench").glob("*.py"))
                         + ["sher_teleop/cli.py", "sher_teleop/tools.py", "sher_teleop/demo.py"])  # fmt: skip
def test_no_command_prints_python_json(path):
    """Each JSON line a user reads goes through ``jsonout`` (the machine-read line of ``emulate`` to the
    demo holds only names and options)."""
    text = (ROOT / path).read_text()
    if path == "sher_teleop/cli.py":  # `config` prints settings as they read back: an override of inf included
        text = text.replace("print(json.dumps(dataclasses.asdict(config), indent=2))", "")
    assert "print(json.dumps(" not in text and "else json.dumps(" not in text and "json.dumps(summary" not in text


def test_a_latency_summary_before_any_sample_prints_as_nulls():
    """A leader's latency figures are NaN before its first echo; ``status --json`` printed them as NaN."""
    summary = dataclasses.asdict(LatencyWindow(16).summary())
    assert any(math.isnan(v) for v in summary.values() if isinstance(v, float))
    assert None in strict(jsonout.dumps(summary)).values()


def test_the_demo_bench_prints_a_run_without_some_figure():
    """``bench demo`` reads the demo's strict JSON: a figure that did not exist comes back null (review)."""
    from bench.demo import _f

    assert _f(None, ".2f") == "-" and _f(0.456, ".2f") == "0.46"
