"""The demo's study metrics: the same ``trial_metrics`` as a study trial's recording of the
same samples, bit for bit (the demo keeps its own columns rather than a CSV file)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from bridge.recording import RowWriter, load, row
from common.phantom import eye_and_vessels
from sher_teleop.demo import _METRIC_FIELDS, METRIC_SAMPLES, Watch, _summary
from study.metrics import METRICS, trial_metrics
from study.modes import DEFAULT_SEED
from study.runner import TrialSpec, prepare, teleoperation_rig, trial_seed


@pytest.mark.slow  # 1.8 simulated s of the live nodes
def test_the_demo_metrics_are_the_study_metrics_of_the_same_samples(tmp_path):
    mode = "adaptive-teleoperation"
    config, order, params, seed = prepare(TrialSpec(mode, 1, trial_seed(DEFAULT_SEED, 1), (), ""))
    rig = teleoperation_rig(config, mode, order, params, seed)
    watch = Watch()
    refused, engaged, fs = 0, False, []
    with RowWriter(tmp_path / "r.csv") as writer:
        while rig.t < 1.8:
            rig.step()
            m = rig.measured
            if rig.t > 1.5 and m.wrench is not None:  # a refused handle and FBG reading (null on the wire)
                m, refused = dataclasses.replace(m, wrench=None, fs_norm=None, fs=None), refused + 1
            watch(m)
            writer.write(row(m, None, None))
            engaged = engaged or m.state == "following"
            if engaged and m.fs_norm is not None:
                fs.append(m.fs_norm)
    assert refused > 0 and watch.states.get("following", 0) > 100
    eye, vessels = eye_and_vessels(config.sim.eye, config.sim.start)
    expected = trial_metrics(load(tmp_path / "r.csv"), eye, vessels)
    got = watch.study_metrics(config)
    assert set(got) == set(METRICS)
    for key in METRICS:
        assert got[key] == expected[key] or (math.isnan(got[key]) and math.isnan(expected[key])), key
    assert not math.isnan(got["tracking_error_rms_m"]) and got["completion_time_s"] > 0.5
    # the summary's force figures, kept as running figures (a demo of hours keeps no list of samples)
    summary = _summary(watch, {}, 0.0)
    assert summary["max_fs_mN"] == 1e3 * max(fs) and summary["mean_fs_mN"] == pytest.approx(1e3 * sum(fs) / len(fs))
    assert summary["pct_time_above_120mN"] == 100.0 * sum(f > 0.120 for f in fs) / len(fs)


def test_the_demo_keeps_at_most_its_bound_of_samples(monkeypatch):
    import sher_teleop.demo as demo

    monkeypatch.setattr(demo, "METRIC_SAMPLES", 3)
    mode = "teleoperation"
    config, order, params, seed = prepare(TrialSpec(mode, 1, trial_seed(DEFAULT_SEED, 1), (), ""))
    rig = teleoperation_rig(config, mode, order, params, seed)
    watch = Watch()
    for _ in range(10):
        rig.step()
        watch(rig.measured)
    assert watch.count == 10 and len(watch.metric_states) == 3 and len(watch.metric_values) == 3 * len(_METRIC_FIELDS)
    assert METRIC_SAMPLES >= 600_000  # ten minutes at 1 kHz


def test_the_demo_keeps_one_string_per_state_not_one_per_sample():
    """Found by review: every decoded sample's state is a string of its own (58 bytes): kept per
    sample, 35 MB more than METRIC_SAMPLES' 'about 60 MB' over ten minutes."""
    from common.codec import decode_measured, encode_measured
    from tests.test_codec import MEASURED

    watch = Watch()
    for k in range(1000):
        m = dataclasses.replace(MEASURED, seq=k, state=("idle", "following")[k % 2])
        watch(decode_measured(encode_measured(m)))
    assert len(watch.metric_states) == 1000 and len({id(s) for s in watch.metric_states}) == 2
