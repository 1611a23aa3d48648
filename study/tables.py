"""The paper's Table I (mean and standard deviation per mode) and Table II (p-values of
two-sample t-tests between modes) from per-trial metrics, as CSV and Markdown.

Table II uses Student's equal-variance t-test, which is what MATLAB's ``ttest2`` does by
default (``scipy.stats.ttest_ind(equal_var=True)``). Standard deviations are the sample
ones (n - 1), as MATLAB's ``std``.
"""

from __future__ import annotations

import csv
import itertools
import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

from study.metrics import DISPLAY, METRICS


def by_mode(trials: Sequence[dict], modes: Sequence[str] | None = None) -> dict[str, list[dict]]:
    """Trials grouped by mode, in the order of ``modes`` (default: first appearance)."""
    order = list(modes) if modes is not None else list(dict.fromkeys(t["mode"] for t in trials))
    return {m: [t for t in trials if t["mode"] == m] for m in order if any(t["mode"] == m for t in trials)}


def table1(trials: Sequence[dict], modes: Sequence[str] | None = None) -> list[dict]:
    """One row per mode: ``n`` and ``<metric>_mean`` / ``<metric>_std`` (NaN-free trials only)."""
    rows = []
    for mode, group in by_mode(trials, modes).items():
        r: dict = {"mode": mode, "n": len(group)}
        for metric in METRICS:
            x = np.array([t[metric] for t in group], dtype=float)
            x = x[np.isfinite(x)]
            r[f"{metric}_mean"] = float(x.mean()) if x.size else math.nan
            r[f"{metric}_std"] = float(x.std(ddof=1)) if x.size > 1 else math.nan
        rows.append(r)
    return rows


def table2(trials: Sequence[dict], modes: Sequence[str] | None = None) -> list[dict]:
    """One row per metric and pair of modes: the two-sample equal-variance t-test p-value."""
    groups = by_mode(trials, modes)
    rows = []
    for metric in METRICS:
        for a, b in itertools.combinations(groups, 2):
            xa = np.array([t[metric] for t in groups[a]], dtype=float)
            xb = np.array([t[metric] for t in groups[b]], dtype=float)
            xa, xb = xa[np.isfinite(xa)], xb[np.isfinite(xb)]
            p = math.nan
            if xa.size > 1 and xb.size > 1:
                with warnings.catch_warnings():  # identical samples: NaN, said in the table as "-"
                    warnings.simplefilter("ignore", RuntimeWarning)
                    p = float(stats.ttest_ind(xa, xb, equal_var=True).pvalue)
            rows.append({"metric": metric, "mode_a": a, "mode_b": b, "p_value": p})
    return rows


def write_csv(path: Path, rows: Sequence[dict]) -> None:
    if not rows:
        path.write_text("")
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()} for r in rows)


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


def table1_markdown(rows: Sequence[dict]) -> str:
    head = ["Mode", "n"] + [f"{DISPLAY[m][0]} ({DISPLAY[m][1]})" for m in METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["mode"], str(r["n"])]
        for m in METRICS:
            f = DISPLAY[m][2]
            cells.append(f"{_fmt(f * r[f'{m}_mean'])} ± {_fmt(f * r[f'{m}_std'])}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table2_markdown(rows: Sequence[dict]) -> str:
    pairs = list(dict.fromkeys((r["mode_a"], r["mode_b"]) for r in rows))
    head = ["Metric"] + [f"{a} vs {b}" for a, b in pairs]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for metric in METRICS:
        p = {(r["mode_a"], r["mode_b"]): r["p_value"] for r in rows if r["metric"] == metric}
        cells = [DISPLAY[metric][0]] + [_p(p.get(pair, math.nan)) for pair in pairs]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _p(p: float) -> str:
    if not math.isfinite(p):
        return "-"
    return f"{p:.2e}" if p < 1e-3 else f"{p:.4f}"


def write_tables(out: Path, trials: Sequence[dict], modes: Sequence[str] | None = None) -> dict[str, Path]:
    """table1.csv|md and table2.csv|md under ``out``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    t1, t2 = table1(trials, modes), table2(trials, modes)
    paths = {name: out / name for name in ("table1.csv", "table1.md", "table2.csv", "table2.md")}
    write_csv(paths["table1.csv"], t1)
    paths["table1.md"].write_text(table1_markdown(t1))
    write_csv(paths["table2.csv"], t2)
    paths["table2.md"].write_text(table2_markdown(t2))
    return paths
