"""The study's modes: the paper's four, and haptic teleoperation (the paper's future work)."""

PAPER_MODES = ("cooperative", "adaptive-cooperative", "teleoperation", "adaptive-teleoperation")
HAPTIC = "haptic-teleoperation"
STUDY_MODES = (*PAPER_MODES, HAPTIC)
DEFAULT_SEED = 20240521
