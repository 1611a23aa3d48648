"""``bench demo``'s judgment (``bench.demo.compare``) on summaries made up for the purpose: the
same forces within noise pass, a force that differs beyond it does not, a figure the same in
every run is no difference, and fewer than two runs of each is refused."""

from __future__ import annotations

import numpy as np
import pytest

from bench.demo import compare


def summaries(rng, n, mean_fs, rtt, above=1.0, fault=False):
    out = []
    for _ in range(n):
        fs = rng.normal(mean_fs, 3.0)
        out.append({
            "mean_fs_mN": fs, "max_fs_mN": fs + 60.0 + rng.normal(0, 5.0), "pct_time_above_120mN": above,
            "rtt_p50_ms": rng.normal(rtt, 0.02), "rtt_p99_ms": rng.normal(3 * rtt, 0.1), "engaged": True,
            "states": {"following": 1000, **({"fault": 3} if fault else {})},
        })  # fmt: skip
    return out


def test_the_same_forces_are_within_noise_and_the_latency_is_a_ratio():
    rng = np.random.default_rng(3)
    out = compare(summaries(rng, 6, 50.0, 0.4), summaries(rng, 6, 50.0, 0.9, fault=True))
    assert out["force_within_noise"] and out["all_engaged"] and out["faults"] == 6
    assert out["rtt_p50_ratio"] == pytest.approx(0.9 / 0.4, rel=0.05)
    assert out["figures"]["rtt_p50_ms"]["p"] < 0.05  # the latency differs, and it is said
    assert out["figures"]["pct_time_above_120mN"]["p"] == 1.0  # 1 % in every run of both: no difference


def test_a_force_beyond_the_noise_is_not_within_it():
    rng = np.random.default_rng(4)
    out = compare(summaries(rng, 6, 50.0, 0.4), summaries(rng, 6, 80.0, 0.4))
    assert not out["force_within_noise"] and out["figures"]["mean_fs_mN"]["p"] < 0.05


def test_one_run_of_each_is_not_enough():
    rng = np.random.default_rng(5)
    with pytest.raises(ValueError, match="at least two runs"):
        compare(summaries(rng, 1, 50.0, 0.4), summaries(rng, 3, 50.0, 0.4))


def with_metrics(rng, runs, completion_s, nan_tracking=False):
    for s in runs:
        s["study_metrics"] = {
            "mean_fs_N": s["mean_fs_mN"] / 1e3, "max_fs_N": s["max_fs_mN"] / 1e3, "mean_handle_force_N": 0.0,
            "mean_handle_torque_Nm": 0.0, "completion_time_s": rng.normal(completion_s, 0.2),
            "pct_time_above_120mN": s["pct_time_above_120mN"],
            "tracking_error_rms_m": float("nan") if nan_tracking else rng.normal(7e-4, 5e-5),
        }  # fmt: skip
    return runs


def test_the_study_metrics_are_compared_and_one_beyond_the_noise_is_said():
    rng = np.random.default_rng(6)
    same = compare(with_metrics(rng, summaries(rng, 5, 50.0, 0.4), 18.0),
                   with_metrics(rng, summaries(rng, 5, 50.0, 0.4), 18.0))  # fmt: skip
    assert same["study_within_noise"] and set(same["study_metrics"]) >= {"completion_time_s", "tracking_error_rms_m"}
    slower = compare(with_metrics(rng, summaries(rng, 5, 50.0, 0.4), 18.0),
                     with_metrics(rng, summaries(rng, 5, 50.0, 0.4), 14.0))  # fmt: skip
    assert not slower["study_within_noise"] and slower["study_metrics"]["completion_time_s"]["p"] < 0.05
    assert slower["force_within_noise"]  # the force figures alone do not say it


def test_a_metric_missing_in_a_run_is_not_within_noise():
    rng = np.random.default_rng(7)
    out = compare(with_metrics(rng, summaries(rng, 3, 50.0, 0.4), 18.0),
                  with_metrics(rng, summaries(rng, 3, 50.0, 0.4), 18.0, nan_tracking=True))  # fmt: skip
    assert np.isnan(out["study_metrics"]["tracking_error_rms_m"]["p"]) and not out["study_within_noise"]
    assert compare(summaries(rng, 3, 50.0, 0.4), summaries(rng, 3, 50.0, 0.4))["study_within_noise"] is False
