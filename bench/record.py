"""``sher-teleop bench record``: a recorder's cost per follower sample, rosbag2 MCAP against CSV.

The same rows (a short adaptive-teleoperation run of the simulated rig, so the values are
realistic) go through ``bridge.rosbag.BagWriter`` and through the CSV ``RowWriter`` (the
baseline), each into a temporary directory. Prints us per row for both and their ratio, and the
share of a core each would take at the follower's 1 kHz; last line JSON.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bridge.recording import RowWriter, row
from bridge.rosbag import BagWriter
from common import jsonout
from common.config import load_config
from common.modes import Mode
from study.rigs import NodeRig


def rows_of_a_run(cycles: int) -> list[list]:
    """``cycles`` follower samples of the simulated rig (the live nodes on a virtual clock), as recorder rows."""
    rig = NodeRig(load_config(), Mode.ADAPTIVE_TELEOPERATION)
    out = []
    for _ in range(cycles):
        rig.step()
        out.append(row(rig.measured, rig.servo, rig.leader_measured, "1"))
    return out


def _per_row_us(make_writer, rows, directory: Path) -> float:
    with make_writer(directory) as writer:
        t0 = time.perf_counter()
        for cells in rows:
            writer.write(cells)
        elapsed = time.perf_counter() - t0
    return 1e6 * elapsed / len(rows)


def main(rows: int = 5000) -> dict:
    data = rows_of_a_run(rows)
    with tempfile.TemporaryDirectory(prefix="sher-bench-record-") as tmp:
        csv_us = _per_row_us(lambda d: RowWriter(d / "r.csv"), data, Path(tmp))
        mcap_us = _per_row_us(lambda d: BagWriter(d / "bag"), data, Path(tmp))
    result = {
        "rows": rows,
        "csv_us_per_row": csv_us,
        "mcap_us_per_row": mcap_us,
        "ratio": mcap_us / csv_us,
        "mcap_core_share_at_1kHz": mcap_us * 1e-3,
        "csv_core_share_at_1kHz": csv_us * 1e-3,
    }
    print(f"CSV (baseline) {csv_us:.1f} us per follower sample, {100 * csv_us * 1e-3:.1f} % of a core at 1 kHz")
    print(f"rosbag2 MCAP   {mcap_us:.1f} us per follower sample, {100 * mcap_us * 1e-3:.1f} % of a core at 1 kHz")
    print(f"ratio MCAP / CSV {result['ratio']:.1f}")
    print(jsonout.dumps(result))
    return result
