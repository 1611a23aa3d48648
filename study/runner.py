"""``sher-teleop study``: the paper's comparative study, in simulation.

Each trial is one simulated surgeon following the four vessels in a random order, in one
mode, with the live follower node (and, in the teleoperation modes, the live leader node,
joined to it by ``bridge.simlink.SimWire``: the real codec, delay, jitter and loss) on a
virtual clock at the follower's rate. Every follower sample is written to ``recordings/``
in the recorder's CSV format, and the trial's metrics are computed from that file with the
same code as ``analyze``: the study's numbers are what ``analyze`` finds in its recordings.

Per trial ``k`` the surgeon's parameters (speed, gains, reaction time, tremor, pivot
error) are drawn around the configuration's values with a spread of ``study.variation``,
the vessel order is shuffled, and the sensors get their own noise, all from a seed derived
from (study seed, k): trial ``k`` has the same surgeon in every mode (common random numbers,
which sharpens the comparison between modes). Nothing here knows the paper's results.

Modes: the four of the paper, and ``haptic-teleoperation`` (teleoperation with the sclera
force rendered on the Omni, which the simulated hand gives way to; the paper's future
work). The paper's teleoperation had no force feedback, so the other teleoperation modes
run with the leader's haptic gain at 0.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import sys
import tempfile
import time
import zlib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from bridge.recording import RowWriter, load, row
from common.config import Config, SimOperatorConfig, load_config
from common.errors import SherTeleopError
from common.modes import Mode
from common.phantom import VESSEL_COLORS, eye_and_vessels
from common.threads import single_threaded_math
from study.cluster import connect
from study.metrics import METRICS, trial_metrics
from study.modes import HAPTIC, RECORDINGS, STUDY_MODES, recording_path

TRIAL_COLUMNS = ("mode", "trial", "seed", *METRICS, "completed", "simulated_s")
VARIED = ("follow_speed_m_s", "reaction_s", "position_gain_per_s", "orientation_gain_per_s", "tip_speed_m_s",
          "tremor_rms_m", "pivot_error_m")  # fmt: skip
AFTER_DONE_S = 0.5  # the recording runs on this long after the surgeon let go


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    mode: str
    trial: int  # 1-based
    seed: int
    overrides: tuple[str, ...]
    recordings: str  # directory


def follower_mode(study_mode: str) -> Mode:
    return Mode.TELEOPERATION if study_mode == HAPTIC else Mode(study_mode)


def trial_seed(seed: int, trial: int) -> int:
    """The seed of trial ``trial`` (the same in every mode)."""
    return int(np.random.SeedSequence([seed, trial]).generate_state(1)[0])


def surgeon_params(base: SimOperatorConfig, rng: np.random.Generator, variation: float) -> SimOperatorConfig:
    """The configured surgeon with each varied parameter scaled by 1 + variation x N(0, 1), within [0.5, 1.5]."""
    factors = np.clip(1.0 + variation * rng.standard_normal(len(VARIED)), 0.5, 1.5)
    return dataclasses.replace(base, **{k: getattr(base, k) * float(f) for k, f in zip(VARIED, factors)})


def prepare(spec: TrialSpec) -> tuple[Config, list[str], SimOperatorConfig, int]:
    """A trial's configuration, vessel order, surgeon parameters and surgeon seed, all from its seed."""
    config = load_config(spec.overrides)
    rng = np.random.default_rng(spec.seed)
    params = surgeon_params(config.sim.operator, rng, config.study.variation)
    order = [str(c) for c in rng.permutation(VESSEL_COLORS)][: config.study.vessels]
    config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, seed=int(rng.integers(2**31))))
    if spec.mode != HAPTIC and follower_mode(spec.mode).is_teleoperation:
        config = dataclasses.replace(config, leader=dataclasses.replace(config.leader, haptic_gain=0.0))
    return config, order, params, int(rng.integers(2**31))


def teleoperation_rig(config: Config, mode: str, order, params, seed: int):
    """The live leader and follower nodes with the simulated surgeon, Omni and SHER, joined by the
    study's simulated wire, on a virtual clock (``study.rigs.NodeRig``)."""
    from study.rigs import NodeRig

    study = config.study
    return NodeRig(
        config, follower_mode(mode), delay_s=study.delay_ms / 1e3, jitter_s=study.jitter_ms / 1e3, loss=study.loss,
        operator={"seed": seed, "order": order, "vessels": len(order), "params": params},
    )  # fmt: skip


def run_trial(spec: TrialSpec) -> dict:
    """Run one trial, write its recording, and return its row of ``trials.csv``."""
    config, order, params, surgeon_seed = prepare(spec)
    path = recording_path(spec.recordings, spec.mode, spec.trial)
    trial = str(spec.trial)
    with RowWriter(path, flush_s=1.0) as writer:
        if follower_mode(spec.mode).is_teleoperation:
            done, t = _teleoperation(config, spec.mode, order, params, surgeon_seed, writer, trial)
        else:
            done, t = _cooperative(config, spec.mode, order, params, surgeon_seed, writer, trial)
    eye, vessels = eye_and_vessels(config.sim.eye, config.sim.start)
    metrics = trial_metrics(load(path), eye, vessels)
    return {"mode": spec.mode, "trial": spec.trial, "seed": spec.seed, **metrics, "completed": int(done),
            "simulated_s": t}  # fmt: skip


def run_trial_shipped(spec: TrialSpec) -> tuple[dict, bytes]:
    """``run_trial`` on a cluster worker, which need not share the client's disk: the recording
    is written to a temporary directory and comes back zlib-compressed with the trial's row."""
    single_threaded_math()
    with tempfile.TemporaryDirectory(prefix="sher-trial-") as tmp:
        result = run_trial(dataclasses.replace(spec, recordings=tmp))
        data = recording_path(tmp, spec.mode, spec.trial).read_bytes()
    return result, zlib.compress(data, 1)


def _teleoperation(config: Config, mode: str, order, params, seed: int, writer: RowWriter, trial: str):
    rig = teleoperation_rig(config, mode, order, params, seed)

    def step() -> None:
        rig.step()
        writer.write(row(rig.measured, rig.servo, rig.leader_measured, trial))

    return _until_done(lambda: rig.t, rig.operator, config.study.timeout_s, step)


def _cooperative(config: Config, mode: str, order, params, seed: int, writer: RowWriter, trial: str):
    from sim.hand import HandSurgeon
    from study.rigs import FollowerNodeRig

    held: dict = {}
    surgeon = HandSurgeon(config, vision=lambda: held["rig"].measured, seed=seed, order=order, vessels=len(order),
                          params=params)  # fmt: skip
    rig = held["rig"] = FollowerNodeRig(config, Mode(mode), surgeon)

    def step() -> None:
        rig.step()
        writer.write(row(rig.measured, None, None, trial))

    return _until_done(lambda: rig.t, surgeon, config.study.timeout_s, step)


def _until_done(now, surgeon, timeout_s: float, step) -> tuple[bool, float]:
    """Step until the surgeon is done (and ``AFTER_DONE_S`` more) or ``timeout_s``: (done, simulated s)."""
    t_done = math.inf
    while now() < min(timeout_s, t_done + AFTER_DONE_S):
        step()
        if surgeon.done and math.isinf(t_done):
            t_done = now()
    return surgeon.done, now()


# ----------------------------------------------------------------------------- the study
def plan(trials: int, modes: Sequence[str], seed: int, overrides: Sequence[str], out: Path) -> list[TrialSpec]:
    recordings = out / RECORDINGS
    recordings.mkdir(parents=True, exist_ok=True)
    # trial-major order: with fewer workers than trials, every mode progresses together
    return [
        TrialSpec(mode, k, trial_seed(seed, k), tuple(overrides), str(recordings))
        for k in range(1, trials + 1)
        for mode in modes
    ]


class Progress:
    """One line on stderr: trials done, the last one, simulated seconds per wall second, ETA."""

    def __init__(self, total: int, stream=sys.stderr) -> None:
        self.total, self.done, self.simulated = total, 0, 0.0
        self.t0 = time.monotonic()
        self.stream = stream
        self.tty = stream.isatty()

    def update(self, result: dict) -> None:
        self.done += 1
        self.simulated += result["simulated_s"]
        wall = time.monotonic() - self.t0
        eta = wall / self.done * (self.total - self.done)
        width = 30
        bar = "#" * int(width * self.done / self.total)
        line = (
            f"study [{bar:<{width}}] {self.done}/{self.total} trials  last: {result['mode']} #{result['trial']} "
            f"max |Fs| {1e3 * result['max_fs_N']:.0f} mN  {self.simulated / max(wall, 1e-9):.1f} sim s/s  "
            f"eta {eta:.0f} s"
        )
        print(f"\r{line}" if self.tty else line, end="" if self.tty else "\n", file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=self.stream)


def run_study(
    trials: int, modes: Sequence[str], seed: int, overrides: Sequence[str], out: Path, jobs: int | None,
    progress: bool = True, scheduler: str | None = None,
) -> dict:  # fmt: skip
    """Run every trial, then write trials.csv, the tables and the figures.

    The trials run on ``jobs`` local processes, or, given the address of a Dask distributed
    scheduler (``tcp://host:8786``), on that cluster's workers (``study.cluster``); each trial is
    a pure function of its spec, so both give the same results, bit for bit."""
    from study.figures import write_figures
    from study.tables import write_csv, write_tables

    unknown = [m for m in modes if m not in STUDY_MODES]
    if unknown:
        raise SherTeleopError(f"unknown study mode(s) {', '.join(unknown)}; choose from {', '.join(STUDY_MODES)}.")
    if trials < 1:
        raise SherTeleopError("--trials must be at least 1.")
    load_config(overrides)  # a bad --set fails here, before any work starts
    single_threaded_math()  # (and in every worker): BLAS threads only spin against the other jobs
    cluster = connect(scheduler) if scheduler else None  # an unreachable or mismatched cluster fails here
    out.mkdir(parents=True, exist_ok=True)
    specs = plan(trials, modes, seed, overrides, out)
    jobs = cluster.workers if cluster else max(1, min(jobs or os.cpu_count() or 1, len(specs)))
    bar = Progress(len(specs)) if progress else None
    t0 = time.monotonic()
    results: list[dict] = []
    partial = open(out / "trials.csv", "w", newline="")  # each trial as it finishes: an interrupted study keeps them
    writer = csv.DictWriter(partial, fieldnames=TRIAL_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()

    def finished(result: dict) -> None:
        results.append(result)
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in result.items()})
        partial.flush()
        if bar:
            bar.update(result)

    def shipped(spec: TrialSpec, result: dict, blob: bytes) -> None:
        recording_path(spec.recordings, spec.mode, spec.trial).write_bytes(zlib.decompress(blob))
        finished(result)

    try:
        if cluster:
            with cluster:
                for spec, (result, blob) in cluster.map_as_completed(run_trial_shipped, specs):
                    shipped(spec, result, blob)
        elif jobs == 1:
            for spec in specs:
                finished(run_trial(spec))
        else:
            with ProcessPoolExecutor(max_workers=jobs, initializer=single_threaded_math) as pool:
                futures = [pool.submit(run_trial, spec) for spec in specs]
                for future in as_completed(futures):
                    finished(future.result())
    finally:
        partial.close()
    if bar:
        bar.close()
    wall = time.monotonic() - t0
    results.sort(key=lambda r: (list(modes).index(r["mode"]), r["trial"]))
    write_csv(out / "trials.csv", [{k: r[k] for k in TRIAL_COLUMNS} for r in results])  # now in order
    tables = write_tables(out, results, modes)
    figures = write_figures(out, results, modes)
    simulated = sum(r["simulated_s"] for r in results)
    return {
        "trials": len(results),
        "modes": list(modes),
        "seed": seed,
        "jobs": jobs,
        "scheduler": scheduler,
        "incomplete": sum(1 for r in results if not r["completed"]),
        "simulated_s": simulated,
        "wall_s": wall,
        "speedup": simulated / wall if wall > 0 else math.nan,
        "out": str(out),
        "tables": {k: str(v) for k, v in tables.items()},
        "figures": [str(f) for f in figures],
        "results": results,
    }


def format_summary(s: dict) -> str:
    from study.tables import table1, table1_markdown

    lines = [
        f"study: {s['trials']} trials ({', '.join(s['modes'])}), seed {s['seed']}, {s['jobs']} "
        + (f"workers of {s['scheduler']}" if s.get("scheduler") else "jobs"),
        f"simulated {s['simulated_s']:.0f} s in {s['wall_s']:.0f} s wall: {s['speedup']:.1f} simulated s per wall s",
    ]
    if s["incomplete"]:
        lines.append(f"WARNING: {s['incomplete']} trials did not finish within study.timeout_s (see trials.csv)")
    lines += ["", "Table I (mean ± std per mode)", "", table1_markdown(table1(s["results"], s["modes"]))]
    lines.append(f"written: {s['out']}/trials.csv, recordings/, table1.md|csv, table2.md|csv, figures/")
    return "\n".join(lines)
