"""``sher-teleop bench demo``: the demo through the emulated hardware against the simulated demo.

``--runs`` pairs of ``sher-teleop demo --json`` runs of ``--duration`` seconds each, the
simulated one (``sim`` backend) and the one through the real Galil, HYPERION and Net F/T drivers
against their emulators (``--emulated-hardware``), alternating which goes first so that a drift
in the machine's load falls on both. Per summary figure: mean and standard deviation of each,
and Welch's t-test of the two (``scipy.stats.ttest_ind``); the sclera force figures (the demo's
mean, maximum and share above 120 mN, the force metrics of the study's Table I over the run) are
"within noise" when no test rejects equality at 5 %; so are the study's Table I metrics of each
run (``study_metrics`` of the demo's summary: the metrics of a study trial over the run's
``following`` window, tested the same way). Latency is a ratio: emulated over simulated
round-trip p50 (the emulators share the machine's two cores with the nodes). Last line JSON.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from scipy import stats

from common import jsonout
from common.errors import SherTeleopError
from study.metrics import METRICS

FORCE = ("mean_fs_mN", "max_fs_mN", "pct_time_above_120mN")
LATENCY = ("rtt_p50_ms", "rtt_p99_ms")
ALPHA = 0.05


def run_demo(duration_s: float, emulated: bool, overrides: list[str]) -> dict:
    """One ``sher-teleop demo --json`` run; its summary (``SystemExit`` with its error if it failed)."""
    cmd = [sys.executable, "-m", "sher_teleop", "demo", "--duration", str(duration_s), "--json", "--no-rrd"]
    cmd += ["--emulated-hardware"] if emulated else []
    cmd += [a for o in overrides for a in ("--set", o)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 120)
    if done.returncode != 0:
        raise SystemExit(f"demo{' --emulated-hardware' if emulated else ''} failed: {done.stderr[-1500:]}")
    return json.loads(done.stdout)


def _f(value, spec: str) -> str:
    """A summary figure for the progress line; null (the demo had no such figure) as "-"."""
    return "-" if value is None else format(value, spec)


def compare(simulated: list[dict], emulated: list[dict]) -> dict:
    """The two groups of demo summaries, figure by figure (pure: the bench's judgment)."""
    if min(len(simulated), len(emulated)) < 2:
        raise ValueError("a t-test needs at least two runs of each")
    figures = {key: _figure([s[key] for s in simulated], [s[key] for s in emulated]) for key in (*FORCE, *LATENCY)}
    study = {
        key: _figure([s["study_metrics"][key] for s in simulated], [s["study_metrics"][key] for s in emulated])
        for key in METRICS
        if all(key in s.get("study_metrics", {}) for s in (*simulated, *emulated))
    }
    force_ok = all(figures[k]["p"] >= ALPHA for k in FORCE)
    return {
        "figures": figures,
        "force_within_noise": force_ok,
        "study_metrics": study,
        # a metric that is NaN in a run (no following window, no sample near a vessel) cannot be compared
        "study_within_noise": bool(study) and all(f["p"] >= ALPHA for f in study.values()),
        "rtt_p50_ratio": figures["rtt_p50_ms"]["emulated_mean"] / figures["rtt_p50_ms"]["simulated_mean"],
        "faults": sum("fault" in s.get("states", {}) for s in (*simulated, *emulated)),
        "all_engaged": all(s.get("engaged") for s in (*simulated, *emulated)),
    }


def _figure(simulated: list[float], emulated: list[float]) -> dict:
    """Means, standard deviations and Welch's p of one figure over the two groups of runs (p is
    NaN if a run has no value)."""
    a, b = np.array(simulated, dtype=float), np.array(emulated, dtype=float)
    if np.isnan(a).any() or np.isnan(b).any():
        p = float("nan")
    elif np.ptp(a) == 0.0 and np.ptp(b) == 0.0:  # the same in every run of each (e.g. 0 % above 120 mN)
        p = 1.0 if a[0] == b[0] else 0.0
    else:
        p = float(stats.ttest_ind(a, b, equal_var=False).pvalue)
    return {
        "simulated_mean": float(a.mean()), "simulated_sd": float(a.std(ddof=1)),
        "emulated_mean": float(b.mean()), "emulated_sd": float(b.std(ddof=1)), "p": p,
    }  # fmt: skip


def main(runs: int = 4, duration_s: float = 20.0, overrides: list[str] | None = None) -> dict:
    if runs < 2:
        raise SherTeleopError("--runs must be at least 2: Welch's t-test needs two runs of each.")
    overrides = list(overrides or [])
    groups: dict[str, list[dict]] = {"simulated": [], "emulated": []}
    for i in range(runs):
        order = ("simulated", "emulated") if i % 2 == 0 else ("emulated", "simulated")
        for which in order:
            s = run_demo(duration_s, which == "emulated", overrides)
            groups[which].append(s)
            print(f"run {i + 1}/{runs} {which:9s}: rtt p50 {_f(s['rtt_p50_ms'], '.2f')} ms, |Fs| mean "
                  f"{_f(s['mean_fs_mN'], '.1f')} max {_f(s['max_fs_mN'], '.1f')} mN, "
                  f"{_f(s['pct_time_above_120mN'], '.1f')} % above 120 mN, states {s['states']}",
                  file=sys.stderr, flush=True)  # fmt: skip
    result = {"bench": "demo", "runs": runs, "duration_s": duration_s,
              **compare(groups["simulated"], groups["emulated"])}  # fmt: skip
    for key, f in result["figures"].items():
        print(f"{key:22s} simulated {f['simulated_mean']:8.2f} +- {f['simulated_sd']:6.2f}   emulated "
              f"{f['emulated_mean']:8.2f} +- {f['emulated_sd']:6.2f}   Welch p {f['p']:.3f}")  # fmt: skip
    for key, f in result["study_metrics"].items():
        print(f"study {key:16s} simulated {f['simulated_mean']:8.4g} +- {f['simulated_sd']:8.2g}   emulated "
              f"{f['emulated_mean']:8.4g} +- {f['emulated_sd']:8.2g}   Welch p {f['p']:.3f}")  # fmt: skip
    print(f"sclera force figures within noise: {result['force_within_noise']}; study metrics within noise: "
          f"{result['study_within_noise']}; round trip p50 emulated / simulated {result['rtt_p50_ratio']:.2f}; "
          f"runs in fault {result['faults']}")  # fmt: skip
    print(jsonout.dumps(result))
    return result
