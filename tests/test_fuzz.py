"""A small sample of ``sher-teleop bench fuzz`` (the bench draws 10,000 per key)."""

from __future__ import annotations

import pytest

from bench import fuzz

pytestmark = pytest.mark.slow


def test_no_payload_on_any_key_crashes_the_decoders_or_breaks_a_limit(capsys):
    result = fuzz.main(examples=300)
    assert result["crashes"] == 0, capsys.readouterr()
    assert all(k["examples"] == 300 for k in result["keys"].values())
    assert result["core_cycles"] > 0  # some fuzzed servo_cr samples were valid and reached the core
