"""The study's modes (the paper's four, and haptic teleoperation, the paper's future work)
and where its recordings go."""

from pathlib import Path

PAPER_MODES = ("cooperative", "adaptive-cooperative", "teleoperation", "adaptive-teleoperation")
HAPTIC = "haptic-teleoperation"
STUDY_MODES = (*PAPER_MODES, HAPTIC)
DEFAULT_SEED = 20240521


RECORDINGS = "recordings"  # the folder of the per-trial recordings, under the study's output


def recording_path(recordings: Path | str, mode: str, trial: int) -> Path:
    """``<recordings>/<mode>-<trial>.csv``: one trial's recording."""
    return Path(recordings) / f"{mode}-{trial:03d}.csv"
