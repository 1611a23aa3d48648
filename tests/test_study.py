"""The simulated study: a small one end to end, its numbers against `analyze`, the haptic mode,
determinism, and the surgeon model it rests on."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from bridge.recording import load
from common.config import load_config
from study.analyze import analyze_files
from study.metrics import METRICS
from study.modes import DEFAULT_SEED, PAPER_MODES
from study.runner import TrialSpec, run_study, run_trial, surgeon_params, trial_seed
from tests.processes import ROOT

pytestmark = pytest.mark.slow

SHORT = ("study.vessels=1",)  # one vessel per trial keeps the suite short
# One trial per mode. Its surgeon (the seed draws the vessel and the surgeon's variation) pushes the sclera past
# the 120 mN safety threshold (so past the adaptive law's 100 mN activation) in both plain modes, so that the
# adaptive modes have something to lower; the default seed's first trial does not in cooperative mode (its adaptive
# law never acts: the two modes are identical).
SMALL_SEED = DEFAULT_SEED + 1


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    summary = run_study(1, PAPER_MODES, SMALL_SEED, SHORT, out, jobs=2, progress=False)
    return out, summary


def read_trials(path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_small_study_writes_everything(small_study):
    out, summary = small_study
    assert summary["trials"] == 4 and summary["incomplete"] == 0
    rows = read_trials(out / "trials.csv")
    assert [(r["mode"], int(r["trial"])) for r in rows] == [(m, 1) for m in PAPER_MODES]
    assert set(rows[0]) >= {"mode", "trial", "seed", *METRICS}
    assert len(list((out / "recordings").glob("*.csv"))) == 4
    for name in ("table1.md", "table1.csv", "table2.md", "table2.csv"):
        assert (out / name).stat().st_size > 100
    for name in ("fig3_sclera_force", "fig4_insertion_depth", "fig5_mean_sclera_force"):
        png = (out / "figures" / f"{name}.png").read_bytes()
        assert png.startswith(b"\x89PNG") and len(png) > 10_000
    # trial k has the same seed (the same surgeon) in every mode (that trials differ: test_surgeon_parameters_...)
    assert {r["seed"] for r in rows} == {str(trial_seed(SMALL_SEED, 1))}


def test_analyze_of_the_recordings_matches_the_study(small_study):
    out, _ = small_study
    reported = {(r["mode"], r["trial"]): r for r in read_trials(out / "trials.csv")}
    found = analyze_files(sorted((out / "recordings").glob("*.csv")), load_config(SHORT))
    assert len(found) == len(reported)
    for t in found:
        r = reported[(t["mode"], t["trial"])]
        for metric in METRICS:
            assert float(r[metric]) == pytest.approx(t[metric], rel=1e-12, abs=1e-15), metric


def test_the_trials_are_plausible(small_study):
    out, summary = small_study
    for r in summary["results"]:
        cols = load(out / "recordings" / f"{r['mode']}-{r['trial']:03d}.csv")
        following = cols["state"] == "following"
        assert following.mean() > 0.8  # the surgeon engaged and stayed on task
        assert np.nanmax(cols["depth_m"]) > 0.02  # deep in the eye, near the retina
        assert 5.0 < r["completion_time_s"] < 60.0
        assert r["tracking_error_rms_m"] < 1e-3  # on the vessel while following it
        if r["mode"].endswith("teleoperation"):  # nobody holds the handle: it feels only the tool's reaction,
            assert r["mean_handle_force_N"] < r["mean_fs_N"] + 0.05, r  # the sclera force (plus the tip's, noise)
    # the surgeon of a cooperative trial pushes the handle
    coop = [r for r in summary["results"] if r["mode"] == "cooperative"]
    assert min(r["mean_handle_force_N"] for r in coop) > 0.05


def test_adaptive_modes_lower_the_sclera_force_in_the_small_study(small_study):
    """Deterministic (fixed seed); the full-size figures, and the stiffness sweep, are in docs/study.md."""
    _, summary = small_study
    by = {m: [r for r in summary["results"] if r["mode"] == m] for m in PAPER_MODES}

    def mean(mode, metric):
        return float(np.mean([r[metric] for r in by[mode]]))

    for plain in ("cooperative", "teleoperation"):
        adaptive = f"adaptive-{plain}"
        assert mean(adaptive, "max_fs_N") < mean(plain, "max_fs_N")
        assert mean(adaptive, "pct_time_above_120mN") < mean(plain, "pct_time_above_120mN")


def test_haptic_teleoperation_renders_the_force_and_teleoperation_does_not(tmp_path, small_study):
    out, summary = small_study  # its teleoperation trial 1: the same surgeon (seed), the same settings
    plain = next(r for r in summary["results"] if r["mode"] == "teleoperation" and r["trial"] == 1)
    seconds = 8.0  # the first 8 simulated s of the haptic trial: the contact and the force come within them
    spec = TrialSpec("haptic-teleoperation", 1, trial_seed(SMALL_SEED, 1), (*SHORT, f"study.timeout_s={seconds}"),
                     str(tmp_path))  # fmt: skip
    haptic = run_trial(spec)
    assert plain["completed"] and plain["seed"] == haptic["seed"] and haptic["simulated_s"] >= seconds
    h = load(tmp_path / "haptic-teleoperation-001.csv")
    p = load(out / "recordings" / "teleoperation-001.csv")
    force = lambda c: np.linalg.norm(np.column_stack([c[f"haptic_{a}_N"] for a in "xyz"]), axis=1)  # noqa: E731
    assert np.nanmax(force(h)) > 0.01 and np.nanmax(force(h)) <= load_config().leader.haptic_max_N + 1e-9
    assert np.nanmax(force(p)) == 0.0
    # the same surgeon, feeling the force, moves differently: the same until the force is first felt, then not
    n = min(len(h["t_s"]), len(p["t_s"]))
    felt = int(np.argmax(force(h)[:n] > 0.0))
    assert felt > 0 and np.array_equal(h["tip_x_m"][:felt], p["tip_x_m"][:felt])
    assert not np.allclose(h["tip_x_m"][felt:n], p["tip_x_m"][felt:n], atol=1e-6, equal_nan=True)


def test_a_teleoperation_trial_runs_the_live_nodes_with_their_statistics_filled(tmp_path):
    """The study's teleoperation trials run the classes ``sher-teleop follower`` and ``leader`` run
    (issue 15), over the simulated wire: the nodes' latency, phase lock and wire rejections fill
    as they do live, and the trial's samples are the ones they publish."""
    from follower.node import FollowerNode
    from leader.node import LeaderNode
    from study.runner import prepare, teleoperation_rig

    spec = TrialSpec("adaptive-teleoperation", 1, trial_seed(DEFAULT_SEED, 1), SHORT, str(tmp_path))
    config, order, params, seed = prepare(spec)
    rig = teleoperation_rig(config, spec.mode, order, params, seed)
    assert type(rig.follower) is FollowerNode and type(rig.leader) is LeaderNode
    for _ in range(2000):
        rig.step()
    rig.wire.put(rig.wire.keys.servo_cr_of("intruder"), b"\xc1")  # another publisher's bad sample
    for _ in range(2000):
        rig.step()
    status = rig.follower.status()
    assert status["state"] == "following" and status["leader"] == "sim-leader"
    rtt, one_way = status["latency"]["rtt_p50_ms"], config.study.delay_ms
    assert 2 * one_way <= rtt <= 2 * (one_way + config.study.jitter_ms) + 1.0, status["latency"]
    loop = status["loop"]
    assert loop["leader_sample_age_us_p50"] == pytest.approx(loop["phase_lock_lead_us"], abs=100), loop
    assert status["wire_rejected"]["counts"] == {"servo_cr": 1}
    assert rig.measured.rejected == 1 and rig.measured is rig.follower.last_measured
    assert rig.leader.status()["latency"]["rtt_p50_ms"] >= 2 * one_way
    assert rig.measured.cycle_us == 0.0  # compute time on a virtual clock: none, so trials stay reproducible


@pytest.mark.parametrize("mode", ["adaptive-cooperative", "adaptive-teleoperation"])
def test_a_trial_is_reproducible(tmp_path, mode):
    spec = TrialSpec(mode, 2, trial_seed(7, 2), (*SHORT, "study.timeout_s=1"), str(tmp_path))
    first = run_trial(spec)
    text = (tmp_path / f"{mode}-002.csv").read_text()
    second = run_trial(spec)
    assert first == second and (tmp_path / f"{mode}-002.csv").read_text() == text


def test_surgeon_parameters_vary_per_trial_within_bounds():
    base = load_config().sim.operator
    a = surgeon_params(base, np.random.default_rng(1), 0.15)
    b = surgeon_params(base, np.random.default_rng(2), 0.15)
    assert a != b
    for p in (a, b):
        for name in ("follow_speed_m_s", "tremor_rms_m", "reaction_s"):
            assert 0.5 * getattr(base, name) <= getattr(p, name) <= 1.5 * getattr(base, name)
    assert surgeon_params(base, np.random.default_rng(1), 0.0) == base


def test_cooperative_surgeon_tremor_becomes_force_not_motion():
    """The steady hand: the hand's 182 um tremor reaches the tip attenuated by the admittance law."""
    from common.modes import Mode
    from sim.hand import HandSurgeon
    from study.rigs import InProcessRig

    config = load_config(["sim.operator.follow_speed_m_s=1e-9"])
    surgeon = HandSurgeon(config, vision=lambda: None, seed=3)
    rig = InProcessRig(config, Mode.COOPERATIVE, hand=surgeon.wrench)
    tips = []
    for _ in range(3000):
        surgeon.pedal = True  # pressed, nothing seen yet: only tremor on the handle
        rig.cycle(pedal=True)
        tips.append(rig.trace.tip[-1])
    tips = np.array(tips[1000:])
    tip_motion_rms = float(np.sqrt(((tips - tips.mean(axis=0)) ** 2).sum(axis=1).mean()))
    assert tip_motion_rms < 0.1 * config.sim.operator.tremor_rms_m


def test_study_command_help_and_bad_mode():
    r = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "study", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and "--trials" in r.stdout and "haptic-teleoperation" in r.stdout
    r = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "study", "--modes", "telepathy"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and "invalid choice" in r.stderr


def test_bench_study_reports_a_speedup(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "sher_teleop", "bench", "study", "--trials", "1", "--jobs", "2", "--breakdown-s", "0.5",
         "--set", "study.vessels=1", "--set", "study.timeout_s=1"],  # 1 simulated s a trial: a speed, not a result
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert result["trials"] == 4 and result["speedup"] > 0 and math.isfinite(result["speedup"])
    assert result["speedup_per_core"] == pytest.approx(result["speedup"] / min(2, os.cpu_count()), abs=0.01)
    parts = result["us_per_simulated_ms"]
    assert parts["total"] > 0 and parts["node shells, wire and codec"] > 0


@pytest.mark.network  # a Dask LocalCluster: worker processes on loopback ports
def test_a_dask_cluster_gives_the_local_results_bit_for_bit(tmp_path):
    from distributed import LocalCluster

    modes, overrides = ["teleoperation", "adaptive-cooperative"], (*SHORT, "study.timeout_s=3")
    local = run_study(1, modes, 11, overrides, tmp_path / "local", jobs=1, progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        remote = run_study(1, modes, 11, overrides, tmp_path / "dask", jobs=None, progress=False,
                           scheduler=cluster.scheduler_address)  # fmt: skip
    assert remote["jobs"] == 2 and remote["scheduler"] == cluster.scheduler_address
    assert remote["results"] == local["results"]
    assert (tmp_path / "dask" / "trials.csv").read_bytes() == (tmp_path / "local" / "trials.csv").read_bytes()
    names = sorted(p.name for p in (tmp_path / "local" / "recordings").glob("*.csv"))
    assert len(names) == 2
    for name in names:
        local_bytes = (tmp_path / "local" / "recordings" / name).read_bytes()
        assert (tmp_path / "dask" / "recordings" / name).read_bytes() == local_bytes


@pytest.mark.network  # a Dask LocalCluster: worker processes on loopback ports
def test_a_cluster_without_workers_or_with_other_code_is_refused(tmp_path, monkeypatch):
    from distributed import LocalCluster

    from common.errors import SherTeleopError
    from study import cluster as study_cluster

    with pytest.raises(SherTeleopError, match="could not reach the Dask scheduler"):
        study_cluster.connect("tcp://127.0.0.1:1", timeout_s=1)
    with LocalCluster(n_workers=0, processes=False, dashboard_address=None) as empty:
        with pytest.raises(SherTeleopError, match="has no worker"):
            study_cluster.connect(empty.scheduler_address, timeout_s=1)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        # this process (only) sees another library version than the worker
        monkeypatch.setattr(study_cluster, "LIBRARIES", (*study_cluster.LIBRARIES, "a-library-the-worker-lacks"))
        with pytest.raises(SherTeleopError, match="other sher-teleop code"):
            study_cluster.connect(cluster.scheduler_address)
