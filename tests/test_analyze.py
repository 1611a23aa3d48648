"""``analyze``: synthetic recordings with known statistics give those numbers; Table II is
scipy's equal-variance t-test."""

from __future__ import annotations

import csv
import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from bridge.recording import RowWriter, row
from common.config import load_config
from common.phantom import eye_and_vessels
from study.analyze import analyze_files
from study.metrics import segment_distance, split_trials
from study.tables import table1, table2
from tests.processes import ROOT
from tests.test_codec import MEASURED

DT = 0.001
MODES = ("cooperative", "adaptive-cooperative")


def synthetic_trial(writer: RowWriter, mode: str, trial: str, level_N: float, n: int, t0: float, vessel_point):
    """``n`` following samples at a constant |Fs| = level with one spike of 3x level, handle force
    (0.3, 0.4, 0) N (norm 0.5) and torque 2 mNm; idle samples before and after (outside the window)."""
    for k in range(n + 20):
        state = "following" if 10 <= k < n + 10 else "idle"
        fs = level_N * (3.0 if k == 15 else 1.0)
        m = dataclasses.replace(
            MEASURED,
            seq=k,
            t=int(round((t0 + k * DT) * 1e9)),
            mode=mode,
            state=state,
            fs=(fs, 0.0),
            fs_norm=fs,
            wrench=(0.3, 0.4, 0.0, 0.0, 0.002, 0.0),
            tip=tuple(vessel_point),
        )
        writer.write(row(m, None, None, trial))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    config = load_config()
    eye, vessels = eye_and_vessels(config.sim.eye, config.sim.start)
    # a point of the red vessel, 0.5 mm above the retina: tracking error 0
    p = vessels["red"][5]
    above = p + 0.0005 * (eye.center_spatial - p) / np.linalg.norm(eye.center_spatial - p)
    levels = {"cooperative": [0.20, 0.30, 0.25, 0.35], "adaptive-cooperative": [0.05, 0.06, 0.04]}
    lengths = {"cooperative": [1000, 1200, 1100, 900], "adaptive-cooperative": [1500, 1300, 1400]}
    paths = []
    for mode in MODES:
        path = d / f"{mode}.csv"  # several trials in one file, as `record` does with --trial
        with RowWriter(path) as w:
            t0 = 100.0
            for i, (level, n) in enumerate(zip(levels[mode], lengths[mode])):
                synthetic_trial(w, mode, str(i + 1), level, n, t0, above)
                t0 += 10.0
        paths.append(path)
    return paths, levels, lengths


def test_per_trial_metrics_are_the_known_values(recordings):
    paths, levels, lengths = recordings
    trials = analyze_files(paths, load_config())
    assert [(t["mode"], t["trial"]) for t in trials] == [(m, str(i + 1)) for m in MODES for i in range(len(levels[m]))]
    for t in trials:
        i = int(t["trial"]) - 1
        level, n = levels[t["mode"]][i], lengths[t["mode"]][i]
        assert t["max_fs_N"] == pytest.approx(3 * level)
        assert t["mean_fs_N"] == pytest.approx(level * (n + 2) / n)
        assert t["mean_handle_force_N"] == pytest.approx(0.5)
        assert t["mean_handle_torque_Nm"] == pytest.approx(0.002)
        assert t["completion_time_s"] == pytest.approx((n - 1) * DT)
        above = n if level > 0.12 else (1 if 3 * level > 0.12 else 0)  # the spike alone, or nothing
        assert t["pct_time_above_120mN"] == pytest.approx(100.0 * above / n)
        assert t["tracking_error_rms_m"] == pytest.approx(0.0, abs=1e-9)


def test_tables_are_mean_std_and_student_t(recordings):
    paths, levels, _ = recordings
    trials = analyze_files(paths, load_config())
    t1 = {r["mode"]: r for r in table1(trials)}
    for mode in MODES:
        maxima = 3 * np.array(levels[mode])
        assert t1[mode]["n"] == len(maxima)
        assert t1[mode]["max_fs_N_mean"] == pytest.approx(maxima.mean())
        assert t1[mode]["max_fs_N_std"] == pytest.approx(maxima.std(ddof=1))
    t2 = {(r["metric"], r["mode_a"], r["mode_b"]): r["p_value"] for r in table2(trials)}
    for metric in ("max_fs_N", "mean_fs_N", "completion_time_s"):
        a = [t[metric] for t in trials if t["mode"] == MODES[0]]
        b = [t[metric] for t in trials if t["mode"] == MODES[1]]
        assert t2[(metric, *MODES)] == stats.ttest_ind(a, b, equal_var=True).pvalue
    # an all-constant metric has no t statistic: NaN, not a crash
    assert math.isnan(t2[("mean_handle_force_N", *MODES)])


def test_segment_distance():
    a, b = np.array([[0.0, 0, 0], [0, 1, 0]]), np.array([[1.0, 0, 0], [0, 2, 0]])
    points = np.array([[0.5, 0.3, 0], [-1.0, 0, 0], [0, 1.5, 0.2], [2.0, 0, 0]])
    assert segment_distance(points, a, b) == pytest.approx([0.3, 1.0, 0.2, 1.0])


def test_split_trials_by_trial_and_mode():
    cols = {
        "t_s": np.arange(6.0),
        "trial": np.array(["1", "1", "2", "2", "2", "2"], dtype=object),
        "mode": np.array(["a", "a", "a", "b", "b", "a"], dtype=object),
    }
    parts = split_trials(cols)
    assert [(m, t, p["t_s"].tolist()) for m, t, p in parts] == [
        ("a", "1", [0, 1]), ("a", "2", [2]), ("b", "2", [3, 4]), ("a", "2", [5]),
    ]  # fmt: skip


@pytest.mark.slow
def test_analyze_command_writes_the_tables(recordings, tmp_path):
    paths, _, _ = recordings
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "analyze", *map(str, paths), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "Table I" in r.stdout and "adaptive-cooperative" in r.stdout
    for name in ("trials.csv", "table1.csv", "table1.md", "table2.csv", "table2.md"):
        assert (out / name).stat().st_size > 0
    with open(out / "table1.csv") as f:
        rows = {r["mode"]: r for r in csv.DictReader(f)}
    assert float(rows["cooperative"]["max_fs_N_mean"]) == pytest.approx(3 * 0.275)
    bad = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "analyze", str(tmp_path / "missing.csv")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert bad.returncode == 2 and "cannot read" in bad.stderr
