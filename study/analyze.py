"""``sher-teleop analyze FILES... [--out DIR]``: recordings -> Table I and Table II.

Each recording is split into trials (contiguous runs of the same ``trial`` and ``mode``
columns); each trial gives one row of per-trial metrics (``study.metrics``); the tables
(``study.tables``) group the trials by mode.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from bridge.recording import load
from common.config import Config
from common.errors import SherTeleopError
from common.phantom import eye_and_vessels
from study.metrics import METRICS, split_trials, trial_metrics
from study.tables import table1, table1_markdown, table2, table2_markdown, write_csv, write_tables

TRIAL_COLUMNS = ("mode", "trial", "file", *METRICS)


def analyze_files(paths: Sequence[Path], config: Config) -> list[dict]:
    """Per-trial metrics of every trial in the recordings."""
    eye, vessels = eye_and_vessels(config.sim.eye, config.sim.start)
    trials = []
    for path in paths:
        cols = load(path)
        for mode, trial, part in split_trials(cols):
            m = trial_metrics(part, eye, vessels)
            trials.append({"mode": mode, "trial": trial, "file": str(path), **m})
    return trials


def run(paths: Sequence[Path], out: Path | None, config: Config) -> str:
    """Analyse, write the tables under ``out`` (if given) and return them as Markdown."""
    if not paths:
        raise SherTeleopError("give at least one recording (CSV written by `sher-teleop record` or the study).")
    trials = analyze_files(paths, config)
    if not trials:
        raise SherTeleopError("the recordings hold no samples.")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "trials.csv", trials)
        write_tables(out, trials)
    return (
        f"{len(trials)} trials from {len(paths)} recordings\n\nTable I (mean ± std per mode)\n\n"
        + table1_markdown(table1(trials))
        + "\nTable II (p-values, two-sample t-test, equal variance)\n\n"
        + table2_markdown(table2(trials))
    )
