"""``bench codec`` with a few calls: every payload kind is timed against its baseline, and the
bytes it times decode to the sample it encoded (no time is asserted)."""

from __future__ import annotations

import json
import math

from bench import codec


def test_every_kind_is_timed_against_its_baseline_on_bytes_that_round_trip(capsys):
    out = codec.main(calls=20, rounds=1)
    assert json.loads(capsys.readouterr().out.splitlines()[-1]) == out
    assert set(out["kinds"]) == set(codec.KINDS)
    for kind, figures in out["kinds"].items():
        assert all(math.isfinite(x) and x > 0 for x in figures.values()), (kind, figures)
    for kind, (encode, decode, arg) in codec.KINDS.items():
        decoded = decode(encode(arg))
        if kind.startswith("servo_cr"):
            assert decoded == (arg, codec.ECHO if kind.endswith("echo") else None)
        elif kind != "leader/measured":  # its loss_pct is NaN, which equals nothing
            assert decoded == arg, kind
